"""``analyze``: the paper's indices and loop health of recorded bags, side by side.

Examples
--------
    analyze runs/ilqr runs/smc                      # Markdown table on stdout
    analyze runs/smc --window 0 50 --json
    analyze runs/* --csv runs.csv --figures figs/ --markdown runs.md
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
import sys

from cip_ros.analysis import (
    analyze_run,
    load_run,
    markdown_table,
    plot_runs,
    RunAnalysis,
    RunData,
    to_csv,
    to_json,
)
from cip_ros.analysis.indices import STATE_TOPICS
from cip_ros.core.errors import CipError
from cip_ros.core.paths import check_output_file, check_output_folder
from cip_ros.tools import stopping
from cip_ros.tools.arguments import finite
from cip_ros.tools.stopping import Outputs


def build_parser() -> argparse.ArgumentParser:
    """Command line of ``analyze``."""
    parser = argparse.ArgumentParser(prog='analyze', description=__doc__.splitlines()[0])
    parser.add_argument('bags', nargs='+', metavar='BAG', help='rosbag2 bag folders')
    parser.add_argument('--window', nargs=2, type=finite, metavar=('START', 'END'),
                        help='time window of the indices (s on the run time axis)')
    parser.add_argument('--state', choices=tuple(STATE_TOPICS),
                        help='topic the indices are computed from (default: the ground truth '
                             'when recorded, else state_estimate; joint_states: the encoder '
                             'reading, as on a rig)')
    parser.add_argument('--json', action='store_true',
                        help='print JSON instead of the Markdown table')
    parser.add_argument('--csv', metavar='FILE', help='write one CSV row per run')
    parser.add_argument('--figures', metavar='DIR',
                        help='write cart position, pendulum angle and control input PNGs')
    parser.add_argument('--markdown', metavar='FILE', help='write the Markdown table')
    parser.add_argument('--no-paper', action='store_true',
                        help="leave out the paper's Table II/III columns")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Analyse and print; exit 2 on a missing or broken bag or a bad window."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format='%(levelname)s %(name)s: %(message)s')
    window = tuple(args.window) if args.window else None
    runs: list[RunData] = []
    analyses: list[RunAnalysis] = []
    try:
        if window is not None and not window[1] > window[0]:
            msg = f'--window END ({window[1]}) must be greater than START ({window[0]})'
            raise CipError(msg)
        # Checked before the bags are read: a long analysis should not end in a write error.
        for option, path in (('--csv', args.csv), ('--markdown', args.markdown)):
            if path:
                check_output_file(Path(path), option)
        if args.figures:
            check_output_folder(Path(args.figures), '--figures')
        stopping.leaves('nothing written')
        for bag in args.bags:
            run = load_run(bag)
            runs.append(run)
            analyses.append(analyze_run(run, window=(window[0], window[1]) if window else None,
                                        state=args.state))
        table = markdown_table(analyses, paper=not args.no_paper)
        for path in write_outputs(args, analyses, runs, table, window):
            print(f'wrote {path}', file=sys.stderr)
    except CipError as err:
        print(f'analyze: error: {err}', file=sys.stderr)
        return 2
    print(to_json(analyses) if args.json else table, end='' if not args.json else '\n')
    return 0


def write_outputs(args: argparse.Namespace, analyses: list[RunAnalysis], runs: list[RunData],
                  table: str, window: tuple[float, ...] | None) -> list[Path]:
    """The files of --markdown, --csv and --figures; the figures' paths.

    Put in place together (cip_ros.tools.stopping): a stop or an error leaves the old
    files as they were.
    """
    with Outputs(written='its files written') as outputs:
        if args.markdown:
            _write(outputs.file(Path(args.markdown)), table)
        if args.csv:
            to_csv(analyses, outputs.file(Path(args.csv)))
        paths = []
        if args.figures:
            paths = plot_runs(runs, outputs.folder(Path(args.figures)),
                              window=(window[0], window[1]) if window else None)
    return [outputs.target(path) for path in paths]


def _write(path: Path, text: str) -> None:
    try:
        path.write_text(text, encoding='utf-8')
    except OSError as err:
        msg = f'cannot write {path}: {err}'
        raise CipError(msg) from err


if __name__ == '__main__':
    sys.exit(main())
