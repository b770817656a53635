"""``repair``: a complete rosbag2 bag from the remains of a killed or failed recording.

    repair SRC [DST]          # DST defaults to SRC_repaired

The work is :func:`cip_ros.bags.repair.repair_bag`; this prints what it recovered per
topic, or the reason it could not, in one line (exit 2).
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys

from cip_ros.bags.errors import BagError
from cip_ros.bags.repair import default_destination, repair_bag
from cip_ros.tools import stopping
from cip_ros.tools.stopping import removed_if_stopped


def main(argv: list[str] | None = None) -> int:
    """``repair SRC [DST]``: print the messages recovered per topic; exit 2 on an error."""
    parser = argparse.ArgumentParser(
        prog='repair',
        description='Rebuild a complete rosbag2 bag from a killed or failed recording.')
    parser.add_argument('src', help='bag folder (or .mcap/.db3 file) left by the recorder')
    parser.add_argument('dst', nargs='?', help='new bag folder (default: SRC_repaired)')
    args = parser.parse_args(argv)
    dst = Path(args.dst) if args.dst else default_destination(Path(args.src))
    stopping.leaves(f'no repaired bag ({dst} not made)')
    try:
        # Stopped, its writer still closes the bag, which would look complete: removed.
        with removed_if_stopped(dst):
            report = repair_bag(args.src, dst)
    except BagError as err:
        print(f'repair: error: {err}', file=sys.stderr)
        return 2
    print(report.summary())
    return 0


if __name__ == '__main__':
    sys.exit(main())
