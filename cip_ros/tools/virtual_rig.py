"""``virtual_rig``: the device of ``docs/device_protocol.md``, simulated, on a pseudo-terminal.

It opens a pseudo-terminal, prints the path a host should open (the slave, or the
symlink of ``--link``) on one flushed line of stdout, and then is the device: a 1 kHz
loop on its own clock that samples the encoders of a simulated rig
(``CartPendulumPlant`` with the quantisation of ``Encoders``), streams STATE, applies
COMMANDs within its limits, and keeps the device's safety: the command timeout with its
ramp to rest, the end stops, ARM/DISARM, IDENTIFY, CONFIG and PING, all as the
specification says. It is written from the specification and shares only the codec
with the host side, so that a host tested against it is tested against the spec.

Faults are injected on request (``--seed`` makes them reproducible): frames dropped
or bytes corrupted in either direction, an added delay, a stall of the transmitter, a
disconnect, a driver fault, a reset, a motor that loses steps; the IDENTITY it reports
(resolutions, tick) and the protocol version of its frames can be set wrong on purpose,
and so can each rule ``rig_check`` checks (``--late-commands``, ``--no-timeout-ramp``,
...: the device then breaks that rule of the specification). The loop sleeps to
absolute deadlines of ``time.monotonic_ns`` and counts its late ticks. SIGINT and
SIGTERM end it cleanly (exit code 0); SIGUSR2 resets the device (it boots again,
disarmed and unconfigured, as on a watchdog reset); a bad option exits with code 2.
With ``--control`` a hand acts on the rig through lines on stdin: ``press neg|pos``,
``release neg|pos`` (the end-stop switches), ``driver-fault on|off``, ``reset``.

A hand sets the initial conditions, as on the paper's rig: ``--hold`` keeps the
pendulum still at its initial state until the host's first COMMAND is applied (a host
that takes seconds to start finds it where the scenario puts it); ``--hang`` lets it
hang at rest until SIGUSR1, when the hand lifts it to the initial state and holds it
there the same way (the calibration of an encoder zeroed hanging, docs/rig.md); a
SIGUSR1 while the pendulum balances tilts it back to its initial angle, a disturbance.
``--trace`` writes what the device did at every tick, with the true state, to a CSV
file that a test reads to check stops and excursions on the device's own clock.

Examples
--------
    virtual_rig                                   # prints /dev/pts/N
    virtual_rig --link /tmp/cip_rig --scenario stabilization
    virtual_rig --corrupt 1e-3 --drop 0.01 --seed 7 --stall 2.0,30
    virtual_rig --hold --trace /tmp/rig_trace.csv
    virtual_rig --hang --pendulum-zeroed-hanging      # kill -USR1 <pid> lifts it
    virtual_rig --late-commands                   # rig_check must name 6.2
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
import signal
import sys
from types import FrameType

from cip_ros.core.config import Config, load_config
from cip_ros.core.errors import CipError
from cip_ros.core.records import PlantState
from cip_ros.core.scenarios import config_dir, get_scenario
from cip_ros.device.protocol import (
    PROTOCOL_VERSION,
)
from cip_ros.device.trace import HEADER as TRACE_HEADER
from cip_ros.device.virtual.faults import Deviations, Faults
from cip_ros.device.virtual.model import DeviceCore, Reported
from cip_ros.device.virtual.pty import VirtualRig


def _probability(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f'{text} is not a probability in [0, 1]')
    return value


def _non_negative(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f'{text} must be a finite number >= 0')
    return value


def _stall(text: str) -> tuple[float, float]:
    parts = text.split(',')
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f'--stall {text!r} must be AT_S,FOR_MS')
    at, ms = (_non_negative(p) for p in parts)
    return at, ms


def _state(text: str) -> PlantState:
    parts = text.split(',')
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != 4 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f'--initial {text!r} must be 4 finite numbers '
                                         f'x,x_dot,theta,theta_dot (m, m/s, rad, rad/s)')
    return PlantState(*values)


def _fault_options(p: argparse.ArgumentParser) -> None:
    """The options that inject faults."""
    p.add_argument('--seed', type=int, help='seed of the injected faults')
    p.add_argument('--drop', type=_probability, default=0.0,
                   help='probability that a frame it sends is dropped')
    p.add_argument('--drop-rx', type=_probability, default=0.0,
                   help='probability that a frame it receives is dropped')
    p.add_argument('--corrupt', type=_probability, default=0.0,
                   help='probability that a byte it sends is corrupted')
    p.add_argument('--corrupt-rx', type=_probability, default=0.0,
                   help='probability that a byte it receives is corrupted')
    p.add_argument('--delay-ms', type=_non_negative, default=0.0,
                   help='hold every frame it sends for this long (ms)')
    p.add_argument('--stall', type=_stall, metavar='AT_S,FOR_MS',
                   help='send nothing for FOR_MS ms from AT_S s on (its loop keeps running)')
    p.add_argument('--disconnect-after', type=_non_negative, metavar='S',
                   help='close the pty and exit after S seconds')
    p.add_argument('--driver-fault-at', type=_non_negative, metavar='S',
                   help='the driver reports a fault from S seconds on (0: from the start)')
    p.add_argument('--driver-fault-clear-at', type=_non_negative, metavar='S',
                   help='the driver fault clears at S seconds')
    p.add_argument('--clock-drift-ppm', type=float, default=0.0,
                   help='the device crystal runs this much fast (ppm, within +-50000)')
    p.add_argument('--reset-at', type=_non_negative, metavar='S',
                   help='the device resets at S seconds (it boots again: disarmed, '
                   'unconfigured, POWER_ON, its sequence and counts from 0)')
    p.add_argument('--lose-steps', type=_probability, default=0.0, metavar='SHARE',
                   help='the motor loses this share of the steps issued (the cart falls '
                   "behind the device's steps_total)")


def _deviation_options(p: argparse.ArgumentParser) -> None:
    """The options that make the device break a rule of the specification."""
    g = p.add_argument_group('rules broken on purpose (for rig_check)')
    g.add_argument('--report-tick-us', type=int, default=1000, metavar='N',
                   help='IDENTITY reports this tick_us (it still ticks every 1000 us)')
    for flag, text in (
            ('--accept-any-config', 'CONFIG is accepted without its range checks (6.6)'),
            ('--arm-unchecked', 'ARM is accepted on a stale STATE (6.6)'),
            ('--late-commands', 'a COMMAND takes effect a tick late (6.2)'),
            ('--no-command-stale', 'an expired COMMAND is applied, no COMMAND_STALE (6.4)'),
            ('--no-timeout-ramp', 'the command timeout stops at once, without its ramp (6.5)'),
            ('--no-command-timeout', 'no command timeout: the rate is held for ever (6.5)'),
            ('--ignore-disarm', 'DISARM is ACKed and ignored (6.6)'),
            ('--uncounted-rx-errors', 'frames it drops are not counted in rx_errors (6.8)'),
            ('--swap-end-stops', 'each end-stop switch is reported as the other (5.2)')):
        g.add_argument(flag, action='store_true', help=text)
    g.add_argument('--reverse-time-at', type=_non_negative, metavar='S',
                   help='the STATE of the tick at S seconds carries a t_us 5 ms early (3)')


def build_parser() -> argparse.ArgumentParser:
    """Command line of ``virtual_rig``."""
    p = argparse.ArgumentParser(prog='virtual_rig', description=__doc__.splitlines()[0])
    p.add_argument('--link', help='create a symlink to the pty slave at this path')
    p.add_argument('--config', help='ROS parameters file of the simulated rig (default: '
                   'config/cip_ros.yaml)')
    start = p.add_mutually_exclusive_group()
    start.add_argument('--scenario', default='stabilization',
                       help='initial state from this scenario (default: stabilization)')
    start.add_argument('--initial', type=_state, help='initial state x,x_dot,theta,theta_dot '
                       '(the cart starts at rest whatever x_dot says)')
    p.add_argument('--end-stop-m', type=_non_negative,
                   help='|x| of the end-stop switches (m, default: safety.end_stop_m)')
    p.add_argument('--start-time-us', type=int, default=0,
                   help='device time of the first tick (us), e.g. 4294000000 to wrap soon')
    p.add_argument('--cart-count-offset', type=int, default=0,
                   help='added to the cart counts (power-on position of the encoder)')
    p.add_argument('--pendulum-count-offset', type=int, default=0,
                   help='added to the pendulum counts')
    p.add_argument('--report-cart-counts-per-m', type=int,
                   help='cart resolution IDENTITY reports (default: the simulated one)')
    p.add_argument('--report-pendulum-counts-per-rev', type=int,
                   help='pendulum resolution IDENTITY reports (default: the simulated one)')
    p.add_argument('--report-steps-per-m', type=int,
                   help='steps per metre IDENTITY reports (default: the simulated one)')
    p.add_argument('--protocol-version', type=int, default=PROTOCOL_VERSION,
                   help=f'version byte of its frames; frames of another are NAKed '
                   f'(default {PROTOCOL_VERSION})')
    _fault_options(p)
    _deviation_options(p)
    p.add_argument('--hold', action='store_true',
                   help='a hand holds the pendulum still at its initial state until the first '
                   'COMMAND after an ARM is applied (the cart at rest meanwhile)')
    p.add_argument('--hang', action='store_true',
                   help='the pendulum hangs at rest until SIGUSR1 (which, in any case, sets it '
                   'to its initial angle by hand and holds it there until the next COMMAND '
                   'is applied)')
    p.add_argument('--pendulum-zeroed-hanging', action='store_true',
                   help='the pendulum encoder was zeroed while the pendulum hung: it reads 0 '
                   'hanging, half a revolution upright (added to --pendulum-count-offset)')
    p.add_argument('--trace', metavar='PATH',
                   help='write one CSV line per tick: the true state, rate, mode, faults')
    p.add_argument('--control', action='store_true',
                   help='a hand acts on the rig through lines on stdin: press|release '
                   'neg|pos, driver-fault on|off, reset')
    p.add_argument('--stats', action='store_true', help='print counters to stderr at exit')
    return p


def _resolution(name: str, value: float) -> int:
    rounded = round(value)
    if rounded <= 0 or rounded > 0xFFFF_FFFF:
        raise CipError(f'{name} = {value:g} does not fit a u32 of the IDENTITY')
    return int(rounded)


def _reported(args: argparse.Namespace, config: Config) -> Reported:
    """The resolutions IDENTITY reports: the simulated ones unless an option says else."""
    def reported_or(value: int | None, name: str, simulated: float) -> int:
        return _resolution(name, simulated) if value is None else value

    reported = Reported(
        reported_or(args.report_cart_counts_per_m, 'encoder.cart_counts_per_m',
                    config.encoder.cart_counts_per_m),
        reported_or(args.report_pendulum_counts_per_rev, 'encoder.pendulum_counts_per_rev',
                    config.encoder.pendulum_counts_per_rev),
        reported_or(args.report_steps_per_m, 'stepper.microsteps_per_m',
                    config.stepper.microsteps_per_m))
    for name, value in (('--report-cart-counts-per-m', reported.cart_counts_per_m),
                        ('--report-pendulum-counts-per-rev', reported.pendulum_counts_per_rev),
                        ('--report-steps-per-m', reported.steps_per_m)):
        if not 0 < value <= 0xFFFF_FFFF:
            raise CipError(f'{name} = {value} must be within [1, 4294967295]')
    return reported


def build_core(args: argparse.Namespace) -> tuple[DeviceCore, PlantState]:
    """The device of the parsed options, and where a lift puts the pendulum.

    Raises
    ------
    CipError
        An option or the configuration file is invalid (the message names it).
    """
    config = load_config(args.config or config_dir() / 'cip_ros.yaml')
    initial = args.initial if args.initial is not None else \
        get_scenario(args.scenario).initial_state
    reported = _reported(args, config)
    if not (math.isfinite(args.clock_drift_ppm) and abs(args.clock_drift_ppm) <= 5e4):
        raise CipError(f'--clock-drift-ppm = {args.clock_drift_ppm} must be finite and '
                       f'within +-50000')
    if not 1 <= args.report_tick_us <= 0xFFFF_FFFF:
        raise CipError(f'--report-tick-us = {args.report_tick_us} must be within '
                       f'[1, 4294967295]')
    if not 0 <= args.protocol_version <= 255:
        raise CipError(f'--protocol-version = {args.protocol_version} must be within '
                       f'[0, 255]')
    if args.hold and args.hang:
        raise CipError('--hold and --hang exclude each other (--hang holds the pendulum '
                       'once it is lifted)')
    offset = args.pendulum_count_offset
    if args.pendulum_zeroed_hanging:
        # Hanging is half a revolution from upright: an encoder zeroed there reads 0.
        offset -= round(config.encoder.pendulum_counts_per_rev / 2.0)
    start = initial._replace(pendulum_angle_rad=math.pi, pendulum_rate_rad_s=0.0) \
        if args.hang else initial
    core = DeviceCore(config, start, reported, start_us=args.start_time_us,
                      cart_count_offset=args.cart_count_offset,
                      pendulum_count_offset=offset, end_stop_m=args.end_stop_m,
                      version=args.protocol_version, deviations=_deviations(args),
                      lost_step_share=args.lose_steps)
    if args.hold:
        core.hold()
    return core, initial


def _deviations(args: argparse.Namespace) -> Deviations:
    return Deviations(
        report_tick_us=args.report_tick_us, accept_any_config=args.accept_any_config,
        arm_unchecked=args.arm_unchecked, late_commands=args.late_commands,
        no_command_stale=args.no_command_stale, no_timeout_ramp=args.no_timeout_ramp,
        no_command_timeout=args.no_command_timeout, ignore_disarm=args.ignore_disarm,
        uncounted_rx_errors=args.uncounted_rx_errors, swap_end_stops=args.swap_end_stops,
        reverse_time_at_tick=-1 if args.reverse_time_at is None
        else round(args.reverse_time_at * 1000))


def _faults(args: argparse.Namespace) -> Faults:
    stall_at, stall_ms = args.stall if args.stall else (-1.0, 0.0)
    return Faults(
        drop_tx=args.drop, drop_rx=args.drop_rx, corrupt_tx=args.corrupt,
        corrupt_rx=args.corrupt_rx, delay_ms=args.delay_ms, stall_at_s=stall_at,
        stall_ms=stall_ms,
        disconnect_after_s=-1.0 if args.disconnect_after is None else args.disconnect_after,
        driver_fault_at_s=-1.0 if args.driver_fault_at is None else args.driver_fault_at,
        driver_fault_clear_at_s=-1.0 if args.driver_fault_clear_at is None
        else args.driver_fault_clear_at,
        clock_drift_ppm=args.clock_drift_ppm,
        reset_at_s=-1.0 if args.reset_at is None else args.reset_at)


def _serve(rig: VirtualRig, link: Path | None) -> None:
    """Print the path, run until stopped; SIGUSR1 lifts a hanging pendulum, SIGUSR2 resets."""
    def stop(signum: int, frame: FrameType | None) -> None:
        rig.stop_requested = True

    def lift(signum: int, frame: FrameType | None) -> None:
        rig.lift_requested = rig.lift_to is not None

    def reset(signum: int, frame: FrameType | None) -> None:
        rig.reset_requested = True

    handlers = {signal.SIGINT: stop, signal.SIGTERM: stop, signal.SIGUSR1: lift,
                signal.SIGUSR2: reset}
    previous = {s: signal.signal(s, h) for s, h in handlers.items()}
    try:
        print(link if link is not None else rig.slave_path, flush=True)
        rig.run()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        rig.close()
        if rig.trace is not None:
            rig.trace.close()
        if link is not None:
            try:
                link.unlink()
            except OSError:
                pass


def main(argv: list[str] | None = None) -> int:
    """Run the virtual device until SIGINT/SIGTERM or the disconnect time."""
    args = build_parser().parse_args(argv)
    try:
        core, initial = build_core(args)
    except CipError as err:
        print(f'virtual_rig: error: {err}', file=sys.stderr)
        return 2
    link = Path(args.link) if args.link else None
    try:
        trace = open(args.trace, 'w', encoding='ascii') if args.trace else None
    except OSError as err:
        print(f'virtual_rig: error: cannot write --trace {args.trace}: {err}', file=sys.stderr)
        return 2
    if trace is not None:
        trace.write(TRACE_HEADER)
    control = sys.stdin.fileno() if args.control else None
    if control is not None:
        os.set_blocking(control, False)
    rig = VirtualRig(core, _faults(args), args.seed, trace=trace, lift_to=initial,
                     control=control)
    try:
        if link is not None:
            if link.is_symlink():
                link.unlink()
            link.symlink_to(rig.slave_path)
    except OSError as err:
        rig.close()
        print(f'virtual_rig: error: cannot create --link {link}: {err}', file=sys.stderr)
        return 2
    _serve(rig, link)
    if args.stats:
        print(f'virtual_rig: ticks {core.tick_index} late {rig.late_ticks} frames_tx '
              f'{rig.frames_tx} dropped {rig.frames_dropped} tx_overflow {rig.tx_overflow} '
              f'corrupted {rig.corrupt_tx.corrupted} frames_rx {rig.frames_rx} rx_errors '
              f'{core.rx_errors} commands_dropped {core.commands_dropped} resets '
              f'{core.resets}', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
