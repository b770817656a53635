"""The firmware on a processor: the board image, and the QEMU image with rig_graph on it.

- The NUCLEO-F446RE image builds warning-free with Debian's arm-none-eabi-gcc under the
  project's flags and fits the STM32F446RE (512 KB flash, 128 KB RAM with its stack).
- The QEMU image (``firmware/qemu``: the core cross-compiled for an STM32F405, its USART,
  timers and SysTick as QEMU's netduinoplus2 emulates them, a simulated rig in the
  image) runs in qemu-system-arm behind ``firmware/qemu/run-qemu-rig``; one instance
  serves the module. Its monitor (the second USART) reports every 10 ticks what the
  device did and the rig's true state; the tests judge from it, on the device's clock.
- The watchdog: the monitor's debug command ``stall`` hangs the main loop; the chip
  resets and the host sees STATE frames with POWER_ON again.
- ``rig_check --no-motion`` (the conformance kit of docs/device_protocol.md) passes
  against it: no check fails, those that enable the outputs or need an operator skip.
- ``rig_graph`` (unchanged, the parameters of test_rig_graph.py) configures, arms and
  balances for 60 s against the emulated chip.

Needs qemu-system-arm and arm-none-eabi-gcc (skipped without them). Timing: the machine
is shared; QEMU runs on one CPU at a real-time priority when allowed (run-qemu-rig), the
graph at a real-time priority below it. A balance run that failed while the host starved
(fewer than half of the ticks applied a command in some second) is tried once more after
a watchdog reset, which also puts the simulated rig back at its start. The balance test
prints its figures (``-s``): the share of ticks that applied a COMMAND, the longest run of
ticks without one, the latency of spec 7.6 on the device's clock, late ticks and QEMU's
CPU time (firmware/BENCHMARKS.md).
"""

from __future__ import annotations

from collections.abc import Iterator
import dataclasses
import os
from pathlib import Path
import re
import shutil
import signal
import subprocess
import time

from graph_tools import LOCAL_DISCOVERY, note_retry, private_domain_id, ros_env
import pytest
from rig_tools import command_line

from cip_ros.core.environ import set_for
from cip_ros.device import protocol as p
from cip_ros.device.link import LinkEvent, SerialLink
from cip_ros.device.protocol import DeviceMode, Fault, Status

ROOT = Path(__file__).resolve().parents[2]
FIRMWARE = ROOT / 'firmware'
PARAMS = str(ROOT / 'config' / 'cip_ros.yaml')
APT = 'apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm'
BALANCE_S = 60.0
START_S = 90.0
TIMEOUT_S = 0.1
COMMON = ['-p', f'rig.command_timeout_s:={TIMEOUT_S}',
          '-p', f'safety.command_timeout_s:={TIMEOUT_S}', '-p', 'diagnostics_period_s:=0.25']
F446_FLASH, F446_RAM = 512 * 1024, 128 * 1024

pytestmark = pytest.mark.skipif(
    shutil.which('qemu-system-arm') is None or shutil.which('arm-none-eabi-gcc') is None,
    reason=f'needs qemu-system-arm and arm-none-eabi-gcc: {APT}')


@pytest.fixture(scope='module')
def images(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """Both images, built out of tree; the build's output."""
    out = tmp_path_factory.mktemp('firmware-images')
    done = subprocess.run(['make', '-C', str(FIRMWARE), f'BUILD={out}', 'board', 'qemu'],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    return out, done.stdout + done.stderr


def test_the_board_image_builds_warning_free_and_fits_the_f446re(
        images: tuple[Path, str]) -> None:
    out, log = images
    assert 'warning' not in log.lower(), log
    board = out / 'board'
    for name in ('cip_board.elf', 'cip_board.bin', 'cip_board.map'):
        assert (board / name).stat().st_size > 0, name
    assert list((board / 'obj').rglob('*.su'))
    # The vector table leads the image: the initial stack pointer at the end of RAM,
    # the reset vector (Thumb bit set) inside the flash.
    words = (board / 'cip_board.bin').read_bytes()[:8]
    sp, reset = int.from_bytes(words[:4], 'little'), int.from_bytes(words[4:], 'little')
    assert sp == 0x2000_0000 + F446_RAM and 0x0800_0000 < reset < 0x0808_0000 and reset & 1
    report = log[log.index('cip_board.elf'):]
    flash = int(re.search(r'flash (\d+) bytes of 524288', report).group(1))  # type: ignore[union-attr]
    ram = int(re.search(r'RAM (\d+) bytes of 131072', report).group(1))  # type: ignore[union-attr]
    stack = int(re.search(r'stack: worst (\d+) bytes', report).group(1))  # type: ignore[union-attr]
    assert 0 < flash < F446_FLASH and ram + stack < F446_RAM, (flash, ram, stack)
    assert 'not counted (no call graph): memcpy, memset' in report  # all else is ours


# -- the QEMU image ---------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Window:
    """A monitor line: the last 10 ticks of the device (firmware/qemu/qemu_main.c)."""

    tick: int
    t_us: int
    mode: int
    faults: int
    ticks: int
    armed: int
    applied: int
    late: int
    theta_urad: int
    theta_max_urad: int
    x_um: int
    x_max_um: int
    work_max_ns: int
    work_sum_ns: int
    rx_lost: int
    gap_max: int
    latency_max_us: int
    latency_sum_us: int


class Emulator:
    """``run-qemu-rig`` with its monitor copied to a file that the tests follow."""

    def __init__(self, image: Path, folder: Path) -> None:
        self.log = folder / 'monitor.txt'
        self.stderr_path = folder / 'run-qemu-rig.log'
        self.stderr = self.stderr_path.open('w')
        self.proc = subprocess.Popen(
            [str(FIRMWARE / 'qemu' / 'run-qemu-rig'), '--image', str(image),
             '--monitor-log', str(self.log)], stdout=subprocess.PIPE, stderr=self.stderr,
            text=True)
        assert self.proc.stdout is not None
        self.link = self.proc.stdout.readline().strip()
        self.monitor = self.proc.stdout.readline().strip()
        assert self.link and self.monitor, (folder / 'run-qemu-rig.log').read_text()
        # qemu-system-arm: a child of run-qemu-rig (chrt and taskset exec it), beside the
        # link's holder
        children = Path(f'/proc/{self.proc.pid}/task/{self.proc.pid}/children').read_text()
        self.qemu_pid = next(int(pid) for pid in children.split() if Path(
            f'/proc/{pid}/comm').read_text().strip() == 'qemu-system-arm')
        self.position = 0
        self.boots = 0
        self.windows: list[Window] = []

    def cpu_s(self) -> float:
        """QEMU's CPU time so far (user + system, all threads, s)."""
        fields = Path(f'/proc/{self.qemu_pid}/stat').read_text().rsplit(')', 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')

    def read(self) -> list[Window]:
        """The monitor lines written since the last call (boots counted)."""
        try:
            text = self.log.read_text()[self.position:]
        except FileNotFoundError:
            return []
        cut = text.rfind('\n') + 1
        self.position += cut
        new = []
        for line in text[:cut].splitlines():
            if line.startswith('#'):
                self.boots += 'boot' in line
            elif line:
                new.append(Window(*(int(v) for v in line.split())))
        self.windows.extend(new)
        return new

    def wait(self, condition: object, timeout_s: float, what: str,
             host: subprocess.Popen[bytes] | None = None) -> Window:
        """The first new monitor line that meets ``condition``, within ``timeout_s``.

        With ``host``, the wait also ends, failed, when that process exits first.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            for w in self.read():
                if condition(w):  # type: ignore[operator]
                    return w
            assert host is None or host.poll() is None, \
                f'{what}: the host exited first, code {host.returncode}'
            assert time.monotonic() < deadline, f'{what}: not within {timeout_s} s ' \
                                                f'(last {self.windows[-1:]})'
            time.sleep(0.02)

    def stall(self) -> None:
        """The debug command: the main loop hangs, the watchdog resets the chip."""
        fd = os.open(self.monitor, os.O_WRONLY | os.O_NOCTTY)
        try:
            os.write(fd, b'stall\n')
        finally:
            os.close(fd)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.stderr.close()


@pytest.fixture(scope='module')
def emulator(images: tuple[Path, str],
             tmp_path_factory: pytest.TempPathFactory) -> Iterator[Emulator]:
    out, _ = images
    emu = Emulator(out / 'qemu' / 'cip_qemu.elf', tmp_path_factory.mktemp('qemu-rig'))
    try:
        emu.wait(lambda w: True, 30.0, 'the first monitor line')
        yield emu
    finally:
        emu.close()


def _reset(emu: Emulator) -> None:
    """Stall the loop and wait for the chip to boot again (the rig back at its start)."""
    boots = emu.boots
    emu.stall()
    emu.wait(lambda w: emu.boots > boots, 10.0, 'a boot after the stall')


def test_the_watchdog_resets_a_stalled_loop_and_the_host_sees_power_on(
        emulator: Emulator) -> None:
    states: list[tuple[int, p.State]] = []
    replies: list[p.Message] = []

    def on_item(rx_ns: int, item: object) -> None:
        if isinstance(item, p.State):
            states.append((rx_ns, item))
        elif not isinstance(item, LinkEvent):
            replies.append(item)  # type: ignore[arg-type]

    def request(link: SerialLink, message: p.Message) -> p.Message:
        seq = link.send(message).seq
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            for r in replies:
                if getattr(r, 'request_seq', None) == seq:
                    return r
            time.sleep(0.005)
        raise AssertionError(f'no reply to {message!r}')

    def wait_state(check: object, after: int, timeout_s: float = 10.0) -> int:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for i in range(after, len(states)):
                if check(states[i][1]):  # type: ignore[operator]
                    return i
            time.sleep(0.005)
        raise AssertionError(f'no such STATE; last {states[-1:]}')

    with SerialLink(emulator.link, on_item=on_item) as link:
        identity = request(link, p.Identify(0))
        assert isinstance(identity, p.Identity) and identity.firmware_id == 'cip-fw-qemu-f405'
        assert (identity.tick_us, identity.cart_counts_per_m, identity.pendulum_counts_per_rev,
                identity.steps_per_m) == (1000, 80_000, 1024, 80_000)
        ack = request(link, p.Configure(0, 84_000_000, 1_600_000, 1_600_000, 1_000_000, 0))
        assert isinstance(ack, p.Ack), ack
        armed = None
        for _ in range(10):  # a STATE older than 50 ms is refused (STALE_STATE)
            armed = request(link, p.Arm(0, states[-1][1].t_us))
            if isinstance(armed, p.Ack):
                break
        assert isinstance(armed, p.Ack), armed
        before = wait_state(lambda s: s.mode == DeviceMode.ARMED and s.faults == 0 and
                            s.status & Status.CONFIGURED, 0)
        boots = emulator.boots
        emulator.stall()
        after = wait_state(lambda s: s.faults & Fault.POWER_ON, before)
        last_before = states[after - 1]
        first_after = states[after]
    emulator.wait(lambda w: emulator.boots > boots, 10.0, 'the boot line on the monitor')
    reset = first_after[1]
    # A fresh boot: DISARMED, not configured, POWER_ON, its clock and sequence from 0.
    assert reset.mode == DeviceMode.DISARMED and not reset.status & Status.CONFIGURED
    assert reset.t_us < 100_000 and reset.seq < 100, reset
    assert last_before[1].mode == DeviceMode.ARMED, last_before
    # The stream stopped for the watchdog's 100 ms (and the reboot), not longer than 2 s.
    silent_s = (first_after[0] - last_before[0]) * 1e-9
    assert 0.09 < silent_s < 2.0, silent_s


HOST_RT_PRIORITY = 10
"""The host's SCHED_FIFO priority, below QEMU's: the emulator takes more than a core, and
at a normal priority the host would wait for the CPU for tens of milliseconds."""


def _host_priority() -> list[str]:
    return ['chrt', '-f', str(HOST_RT_PRIORITY)] if os.geteuid() == 0 and shutil.which(
        'chrt') else []


def test_rig_check_passes_against_the_emulated_chip(emulator: Emulator) -> None:
    """The conformance kit without motion: every check that runs passes.

    Skipped: those that enable the outputs (--no-motion) and those that need an operator.
    """
    _reset(emulator)  # a fresh chip: at rest, POWER_ON, not configured (5.1, 6.6)
    done = subprocess.run([*_host_priority(), *command_line('rig_check'), emulator.link,
                           '--no-motion', '--yes'], capture_output=True, text=True,
                          timeout=120)
    report = done.stdout + done.stderr
    assert done.returncode == 3, report  # 3: none failed, some skipped
    lines = done.stdout.splitlines()
    assert not [line for line in lines if line.startswith('FAIL')], report
    assert lines[-1].startswith(f'rig_check {emulator.link}: ') and ' 0 failed' in lines[-1]
    assert "'cip-fw-qemu-f405'" in report


def _graph(emu: Emulator, domain: int, log: Path) -> subprocess.Popen[bytes]:
    handle = log.open('wb')
    return subprocess.Popen([*_host_priority(), *command_line('rig_graph'), '--ros-args',
                             '--params-file', PARAMS, '-p', f'rig.port:={emu.link}', *COMMON],
                            env=ros_env(domain), stdout=handle, stderr=subprocess.STDOUT)


def _stop(graph: subprocess.Popen[bytes]) -> int:
    """End the graph (SIGINT, as a user would) and return its exit code."""
    if graph.poll() is None:
        graph.send_signal(signal.SIGINT)
    return graph.wait(timeout=30)


def _logs(emu: Emulator, folder: Path, chars: int = 3000) -> str:
    """The tails of the graph's and run-qemu-rig's logs, for a failure's message."""
    emu.stderr.flush()
    return '\n'.join(f'--- {path.name} (tail)\n{path.read_text(errors="replace")[-chars:]}'
                     for path in (folder / 'rig_graph.log', emu.stderr_path))


def _starved(windows: list[Window]) -> str | None:
    """Why the machine could not keep up (None if it did).

    The host: a second in which fewer than half the ticks applied a command. The emulator
    itself: a second in which more than a tenth of its ticks ran late.
    """
    seconds = range(0, max(1, len(windows) - 99), 25)

    def share(field: str, k: int) -> float:
        part = windows[k:k + 100]
        return sum(getattr(w, field) for w in part) / max(1, sum(w.ticks for w in part))
    applied = min((share('applied', k) for k in seconds), default=1.0)
    late = max((share('late', k) for k in seconds), default=0.0)
    if applied < 0.5:
        return f'{applied:.0%} of the ticks applied in the worst second'
    if late > 0.1:
        return f'{late:.0%} of the emulated ticks late in the worst second'
    return None


def _figures(windows: list[Window]) -> str:
    """The run in one line: applied share, worst gap, latency, late ticks, the rig."""
    ticks = sum(w.ticks for w in windows)
    applied = sum(w.applied for w in windows)
    late = sum(w.late for w in windows)

    def most(field: str, part: list[Window]) -> int:
        return max((getattr(w, field) for w in part), default=0)
    return (f'applied {applied / max(1, ticks):.1%} of {ticks} ticks, worst gap '
            f'{most("gap_max", windows)} ticks, latency mean '
            f'{sum(w.latency_sum_us for w in windows) / max(1, applied):.0f} us max '
            f'{most("latency_max_us", windows)} us, late ticks {late}, |theta| max '
            f'{most("theta_max_urad", windows) * 1e-6:.4f} rad (last second '
            f'{most("theta_max_urad", windows[-100:]) * 1e-6:.4f}), |x| max '
            f'{most("x_max_um", windows) * 1e-6:.3f} m')


def test_rig_graph_balances_for_60_s_on_the_emulated_chip(
        emulator: Emulator, tmp_path: Path) -> None:
    for attempt in (1, 2):
        _reset(emulator)  # the rig at the paper's start, held until the outputs are on
        folder = tmp_path / f'run{attempt}'
        folder.mkdir()
        with set_for(LOCAL_DISCOVERY):
            graph = _graph(emulator, private_domain_id(), folder / 'rig_graph.log')
        try:
            start = emulator.wait(lambda w: w.mode == DeviceMode.ARMED and w.applied > 0,
                                  START_S, 'the first applied COMMAND', graph)
            cpu0_s, wall0_s = emulator.cpu_s(), time.monotonic()
            # to the end, or to the graph's exit (judged below: a starved host tries again)
            end = emulator.wait(
                lambda w, t0=start.t_us, g=graph: w.t_us - t0 >= BALANCE_S * 1e6 or
                g.poll() is not None, BALANCE_S + 60.0, f'{BALANCE_S:g} s of balance')
            cores = (emulator.cpu_s() - cpu0_s) / (time.monotonic() - wall0_s)
        except AssertionError as err:
            _stop(graph)
            raise AssertionError(f'{err}\n{_logs(emulator, folder)}') from err
        finally:
            code = _stop(graph)
        # by identity: the tick numbers of an earlier boot repeat
        first = next(i for i, w in enumerate(emulator.windows) if w is start)
        last = next(i for i, w in enumerate(emulator.windows) if w is end)
        window = emulator.windows[first + 1:last + 1]
        try:
            assert code == 0, _logs(emulator, folder)
            # Never out of ARMED (no timeout, no fault), every tick of the window.
            assert all(w.armed == w.ticks and w.faults == 0 for w in window), \
                next(w for w in window if w.armed != w.ticks or w.faults)
            theta_max = max(w.theta_max_urad for w in window) * 1e-6
            assert theta_max < 0.3, theta_max
            assert max(w.theta_max_urad for w in window[-100:]) * 1e-6 < 0.03
            assert max(w.x_max_um for w in window) * 1e-6 < 0.45
            applied = sum(w.applied for w in window) / sum(w.ticks for w in window)
            assert applied > 0.5, f'commands applied at {applied:.1%} of the ticks'
            assert window[-1].rx_lost == 0  # the receive ring never overflowed
            print(f'\n{_figures(window)}, QEMU {cores:.2f} cores')
            return
        except AssertionError as err:
            reason = _starved(window)
            if reason is None or attempt == 2:
                raise AssertionError(f'{err} ({_figures(window)})') from err
            note_retry(f'{reason} ({" ".join(str(err).split())[:120]}; {_figures(window)})')
