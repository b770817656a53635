"""Offline analysis of recorded runs: bag loading, the paper's indices, tables, figures.

``load_run`` reads a bag into numpy arrays per topic, ``analyze_run`` computes the
indices of eqs. (22)-(24) and the loop's health, ``markdown_table``/``to_csv``/
``to_json`` put runs side by side and ``plot_runs`` draws the paper's Figs. 3-8.
"""

from __future__ import annotations

from cip_ros.analysis.bagdata import load_run, RunData, TopicSeries
from cip_ros.analysis.report import (
    analyze_run,
    markdown_table,
    plot_runs,
    RunAnalysis,
    to_csv,
    to_json,
)

__all__ = ['analyze_run', 'load_run', 'markdown_table', 'plot_runs', 'RunAnalysis', 'RunData',
           'to_csv', 'to_json', 'TopicSeries']
