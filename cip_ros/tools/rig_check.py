"""``rig_check``: a lab's own device checked against docs/device_protocol.md, before a pendulum.

It opens the device's serial port, walks the specification section by section
(``cip_ros.device.conformance``) and prints one line per check, PASS, FAIL or SKIP with
the section and what was seen, then a summary. The exit code is 0 only when every check
passed; 3 when none failed but some were skipped (the summary says why each was: the
device is not checked in full); 1 when one failed; 2 for a bad option.

The checks that need the outputs enabled (ARM accepted, COMMAND timing, the command
timeout's ramp, DISARM, a silent host at speed) move the cart by positive steps and back
to where it started, within the travel ``--travel-mm`` allows, at up to 0.05 m/s; the
operator confirms first (``--yes`` answers for them). ``--no-motion`` skips those and
sends no ARM a correct device would accept. ``--interactive`` asks the operator to press
each end-stop switch and to trigger the driver's fault input. ``--json`` prints the
report as one JSON object instead.

Examples
--------
    rig_check /dev/ttyACM0 --no-motion
    rig_check /dev/ttyACM0 --travel-mm 20 --interactive
    virtual_rig --link /tmp/rig & rig_check /tmp/rig --travel-mm 20 --yes
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from cip_ros.core.config import Config, load_config
from cip_ros.core.errors import CipError
from cip_ros.core.scenarios import config_dir
from cip_ros.device.checks import firmware_text
from cip_ros.device.conformance import Plan, report_lines, run_checks, summary
from cip_ros.tools import stopping

EXIT_INCOMPLETE = 3
"""No check failed, but some were skipped: the device is not checked in full."""


class Console:
    """The operator at the terminal: questions and instructions on stderr, answers on stdin."""

    def __init__(self, yes: bool) -> None:
        self.yes = yes

    def confirm(self, question: str) -> bool:
        """``question [y/N]``; ``--yes`` answers yes."""
        if self.yes:
            return True
        print(f'{question} [y/N] ', end='', file=sys.stderr, flush=True)
        return sys.stdin.readline().strip().lower() in ('y', 'yes')

    def tell(self, instruction: str) -> None:
        """An instruction; the kit watches the STATEs for it to happen."""
        print(f'rig_check: now {instruction}', file=sys.stderr, flush=True)


def _travel(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and 1.0 <= value <= 1000.0):
        raise argparse.ArgumentTypeError(f'{text} must be a number of millimetres within '
                                         f'[1, 1000]')
    return value


def build_parser() -> argparse.ArgumentParser:
    """Command line of ``rig_check``."""
    p = argparse.ArgumentParser(prog='rig_check', description=__doc__.splitlines()[0])
    p.add_argument('port', help='serial port of the device (/dev/ttyACM0, a pty)')
    motion = p.add_mutually_exclusive_group()
    motion.add_argument('--travel-mm', type=_travel, metavar='MM',
                        help='cart travel the motion checks may use towards END_STOP_POS '
                        '(they come back to the start)')
    motion.add_argument('--no-motion', action='store_true',
                        help='skip every check that enables the outputs')
    p.add_argument('--yes', action='store_true', help='answer yes to the confirmation')
    p.add_argument('--interactive', action='store_true',
                   help='ask for each end-stop switch and the driver fault by hand')
    p.add_argument('--wait-s', type=float, default=30.0,
                   help='how long each action of --interactive is waited for (s)')
    p.add_argument('--config', help='ROS parameters file whose encoder.* and stepper.* the '
                   'IDENTITY must match (default: config/cip_ros.yaml)')
    p.add_argument('--json', action='store_true', help='the report as one JSON object')
    return p


def main(argv: list[str] | None = None) -> int:
    """Check the device on the port; 0 only when every check passed."""
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.travel_mm is None and not args.no_motion:
        parser.error('give --travel-mm MM (the cart travel the checks may use) or --no-motion')
    if not (math.isfinite(args.wait_s) and 0.0 < args.wait_s <= 600.0):
        parser.error(f'--wait-s {args.wait_s} must be within (0, 600]')
    try:
        config: Config = load_config(args.config or config_dir() / 'cip_ros.yaml')
    except CipError as err:
        print(f'rig_check: error: {err}', file=sys.stderr)
        return 2
    console = Console(args.yes)
    travel_m = None if args.no_motion else args.travel_mm * 1e-3
    if travel_m is not None and not console.confirm(
            f'rig_check enables the outputs of the device on {args.port} and moves the cart '
            f'up to {args.travel_mm:g} mm towards END_STOP_POS and back. No pendulum, the '
            f'cart free to move, a hand on the power switch?'):
        travel_m = None
        print('rig_check: not confirmed: the checks that move the cart are skipped',
              file=sys.stderr)
    plan = Plan(config, travel_m, args.interactive, args.wait_s)
    stopping.leaves(f'no report; the device on {args.port} disarmed, the port closed')
    results, identity = run_checks(args.port, plan, console)
    counts = summary(results)
    if args.json:
        print(json.dumps({
            'port': args.port,
            'device': None if identity is None else {
                **identity._asdict(), 'firmware': firmware_text(identity)},
            'checks': [c._asdict() for c in results], **counts,
            'ok': counts['fail'] == 0, 'complete': counts['skip'] == 0}, indent=1))
    else:
        print('\n'.join(report_lines(results, args.port)))
    if counts['fail']:
        return 1
    return EXIT_INCOMPLETE if counts['skip'] else 0


if __name__ == '__main__':
    sys.exit(main())
