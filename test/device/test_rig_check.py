"""``rig_check`` against ``virtual_rig``: each rule checked, each fault named by its check.

Every check passes on a device that keeps every rule, and each fault the virtual device
can inject fails the check of the rule it breaks. Each case starts ``virtual_rig
--control`` as a process of its own (its ticks on time) and runs the kit in this process
with a hand that answers its instructions through the device's control lines (``press
neg``, ``driver-fault on``, ...). One case runs the executable itself, as a lab would.
Waits are seconds long: the machine is shared.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
import contextlib
import json
from pathlib import Path
import subprocess
import sys

import pytest

from cip_ros.core.config import Config
from cip_ros.device.conformance import Check, FAIL, PASS, Plan, run_checks, SKIP

TRAVEL_M = 0.02
HAND = {'press and hold the negative': 'press neg', 'release the negative': 'release neg',
        'press and hold the positive': 'press pos', 'release the positive': 'release pos',
        'make the stepper driver report a fault': 'driver-fault on',
        'clear the driver fault': 'driver-fault off'}
"""The kit's instructions to the operator, as control lines of the virtual device."""


class Device:
    """``virtual_rig --control`` as a process; its stdin is the hand."""

    def __init__(self, log: Path, args: Sequence[str]) -> None:
        self._log = log.open('w')
        self.proc = subprocess.Popen(
            [sys.executable, '-m', 'cip_ros.tools.virtual_rig', '--control', *args],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log, text=True)
        assert self.proc.stdout is not None
        self.path = self.proc.stdout.readline().strip()
        assert self.path, log.read_text()

    def confirm(self, question: str) -> bool:
        return True

    def tell(self, instruction: str) -> None:
        line = next(v for k, v in HAND.items() if instruction.startswith(k))
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + '\n')
        self.proc.stdin.flush()

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for stream in (self.proc.stdin, self.proc.stdout):
            if stream is not None:
                with contextlib.suppress(OSError):
                    stream.close()
        self._log.close()


@contextlib.contextmanager
def device(tmp_path: Path, *args: str) -> Iterator[Device]:
    made = Device(tmp_path / 'virtual_rig.log', args)
    try:
        yield made
    finally:
        made.close()


def check(tmp_path: Path, *args: str, interactive: bool = False) -> list[Check]:
    with device(tmp_path, *args) as rig:
        results, _ = run_checks(rig.path, Plan(Config(), TRAVEL_M, interactive, 5.0), rig)
    return results


def failing(results: list[Check]) -> list[tuple[str, str]]:
    return [(c.section, c.title) for c in results if c.verdict == FAIL]


def test_every_check_passes_on_a_device_that_keeps_every_rule(tmp_path: Path) -> None:
    # Device time and the cart counts wrap within the run.
    results = check(tmp_path, '--start-time-us', str(2**32 - 1_500_000), '--cart-count-offset',
                    str(2**31 - 100), interactive=True)
    report = '\n'.join(c.line() for c in results)
    assert all(c.verdict == PASS for c in results), report
    sections = {c.section for c in results}
    assert {'2', '3', '4', '5.1', '5.2', '6.1', '6.2', '6.3', '6.4', '6.5', '6.6', '6.8',
            '7.2', '7.3', '7.5', '7.6', '8'} <= sections, report
    assert len(results) >= 30
    keys = [tuple(int(n) for n in c.section.split('.')) for c in results]
    assert keys == sorted(keys)  # the report walks the specification in order


FAULTS = [
    ('corrupt', ['--corrupt', '1e-3', '--seed', '1'], ('2', 'framing and CRC')),
    ('protocol_version', ['--protocol-version', '2'], ('3', 'header')),
    ('drop', ['--drop', '0.01', '--seed', '2'], ('3', 'sequence numbers')),
    ('report_cart', ['--report-cart-counts-per-m', '40000'], ('4', 'IDENTITY')),
    ('report_pendulum', ['--report-pendulum-counts-per-rev', '2048'], ('4', 'IDENTITY')),
    ('report_steps', ['--report-steps-per-m', '160000'], ('4', 'IDENTITY')),
    ('report_tick', ['--report-tick-us', '500'], ('4', 'IDENTITY')),
    ('driver_fault', ['--driver-fault-at', '0', '--driver-fault-clear-at', '60'],
     ('5.1', 'the device at rest')),
    ('reset', ['--reset-at', '1.5'], ('6.1', 'no reset during the run')),
    ('stall', ['--stall', '1.0,300'], ('6.2', 'the STATE stream')),
    ('reverse_time', ['--reverse-time-at', '1.0'], ('6.2', 'the STATE stream')),
    ('lose_steps', ['--lose-steps', '0.2'], ('6.3', 'steps follow the rate')),
    ('no_command_stale', ['--no-command-stale'], ('6.4', 'an expired COMMAND')),
    ('late_commands', ['--late-commands'], ('6.4', 'a COMMAND takes effect at the next tick')),
    ('no_command_timeout', ['--no-command-timeout'], ('6.5', 'an ARM without COMMANDs')),
    ('no_timeout_ramp', ['--no-timeout-ramp'], ('6.5', 'the command timeout ramps')),
    ('accept_any_config', ['--accept-any-config'], ('6.6', 'CONFIG out of range refused')),
    ('arm_unchecked', ['--arm-unchecked'], ('6.6', 'ARM refused on a stale')),
    ('ignore_disarm', ['--ignore-disarm'], ('6.6', 'DISARM ramps to rest')),
    ('uncounted_rx_errors', ['--uncounted-rx-errors'], ('6.8', 'frames broken at steps 1-3')),
    ('corrupt_rx', ['--corrupt-rx', '2e-3', '--seed', '3'], ('6.8', 'every frame of this host')),
    ('drop_rx', ['--drop-rx', '0.3', '--seed', '4'], ('7.3', 'each request answered once')),
    ('delay', ['--delay-ms', '5'], ('7.6', 'sample -> COMMAND arrival')),
    ('clock_drift', ['--clock-drift-ppm', '30000'], ('8', 't_us in step with the host')),
]
"""Each fault of virtual_rig and the check that must fail on it."""


@pytest.mark.parametrize(('args', 'line'), [f[1:] for f in FAULTS], ids=[f[0] for f in FAULTS])
def test_each_fault_fails_the_check_of_its_rule(tmp_path: Path, args: list[str],
                                                line: tuple[str, str]) -> None:
    results = check(tmp_path, *args)
    report = '\n'.join(c.line() for c in results)
    assert any(section == line[0] and title.startswith(line[1])
               for section, title in failing(results)), report


def test_swapped_end_stops_fail_the_operators_check(tmp_path: Path) -> None:
    results = check(tmp_path, '--swap-end-stops', interactive=True)
    assert failing(results) == [('5.2', 'the end-stop switches (the operator presses them)')]


def test_a_device_that_goes_away_fails_with_the_reason(tmp_path: Path) -> None:
    results = check(tmp_path, '--disconnect-after', '1.5')
    report = '\n'.join(c.line() for c in results)
    lost = [c for c in results if c.verdict == FAIL and 'the device was lost' in c.seen]
    assert len(lost) == 1, report
    assert any(c.verdict == SKIP and c.seen == 'the device was lost' for c in results), report


def _rig_check(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, '-m', 'cip_ros.tools.rig_check', *args],
                          capture_output=True, text=True, timeout=120)


def test_the_executable_reports_text_and_json_and_its_exit_code(tmp_path: Path) -> None:
    with device(tmp_path) as rig:
        text = _rig_check(rig.path, '--no-motion')
        document = _rig_check(rig.path, '--travel-mm', '20', '--yes', '--json')
    assert text.returncode == 3, text.stdout + text.stderr  # none failed, motion skipped
    lines = text.stdout.splitlines()
    assert lines[-1].startswith(f'rig_check {rig.path}: ') and ' 0 failed' in lines[-1]
    assert any(line.startswith('SKIP  6.4 ') and '--travel-mm' in line for line in lines)
    assert all(line[:4] in (PASS, FAIL, SKIP) for line in lines[:-1])
    assert document.returncode == 3, document.stdout + document.stderr  # operator's skipped
    report = json.loads(document.stdout)
    assert report['ok'] and report['fail'] == 0 and report['device']['firmware_id'] == \
        'cip-virtual-rig'
    # The operator's two, and ARM before any CONFIG: the first run configured the device.
    skipped = sorted(c['section'] for c in report['checks'] if c['verdict'] == SKIP)
    assert report['complete'] is False and skipped == ['5.2', '6.1', '6.6'], skipped
    assert {c['verdict'] for c in report['checks']} <= {PASS, SKIP}
    with device(tmp_path, '--late-commands') as rig:
        bad = _rig_check(rig.path, '--travel-mm', '20', '--yes')
    assert bad.returncode == 1
    assert any(line.startswith('FAIL  6.4   a COMMAND takes effect at the next tick')
               for line in bad.stdout.splitlines()), bad.stdout


@pytest.mark.parametrize(('args', 'words'), [
    ((), '--travel-mm MM'), (('--travel-mm', '0'), 'within [1, 1000]'),
    (('--travel-mm', '20', '--no-motion'), 'not allowed with')])
def test_bad_options_exit_2(args: tuple[str, ...], words: str) -> None:
    done = _rig_check('/dev/null', *args)
    assert done.returncode == 2 and words in done.stderr, done.stderr
