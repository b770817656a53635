"""Offline analysis of recorded runs: bag loading, the paper's indices, tables, figures.

``load_run`` opens a bag (metadata, topic index, time base), ``analyze_run`` computes
the indices of eqs. (22)-(24) and the loop's health in one streaming pass over it,
``markdown_table``/``to_csv``/``to_json`` put runs side by side and ``plot_runs`` draws
the paper's Figs. 3-8. Module map: ``records`` (TopicInfo, TopicSeries, decoded parts
into series), ``model`` (RunData), ``metadata`` (run metadata and time base; the readers
of metadata.yaml and run.yaml are :mod:`cip_ros.bags.metadata`'s), ``loading`` (routes,
``load_run``), ``mcap_index`` and ``sqlite_route`` (the fast routes), ``decoding`` and
``cdr`` (message bytes to arrays), ``stamp_order`` (storage order to stamp order),
``streaming`` (the accumulators), ``indices`` (``analyze_run``), ``tables``, ``figures``.
Bags with known signals for tests and benchmarks are :mod:`cip_ros.testing.synthetic`.
"""

from __future__ import annotations

from cip_ros.analysis.figures import disturbance_windows, plot_runs
from cip_ros.analysis.indices import (
    analyze_run,
    LatencyStats,
    paper_row,
    RunAnalysis,
    TopicCompleteness,
)
from cip_ros.analysis.loading import load_run
from cip_ros.analysis.metadata import TimeBase
from cip_ros.analysis.model import RunData
from cip_ros.analysis.records import TopicInfo, TopicSeries
from cip_ros.analysis.tables import markdown_table, to_csv, to_json

__all__ = ['analyze_run', 'disturbance_windows', 'LatencyStats', 'load_run',
           'markdown_table', 'paper_row', 'plot_runs', 'RunAnalysis', 'RunData', 'TimeBase',
           'to_csv', 'to_json', 'TopicCompleteness', 'TopicInfo', 'TopicSeries']
