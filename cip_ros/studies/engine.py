"""The sweep engine: a function mapped over items, on every local core or on a Dask cluster.

A :class:`RunSpec` is everything one run needs (base configuration, flat parameter
overrides, scenario, initial state, sensors, duration, labels); :func:`run_one` runs it
offline and returns its indices as a flat row. :class:`Engine` maps a picklable function
over items in order (``map``: :func:`run_one` over specs; ``run``: any function, such as a
recorded graph run of a layer above): in this process (one worker), on a process pool of
every core, or on a Dask distributed cluster (``scheduler``). The runs are deterministic,
so the three give the same results.

Each process of the pool runs one item at a time on one core: it starts as a fresh
interpreter (``spawn``) with :data:`WORKER_ENVIRON` in its environment, so that the
OpenBLAS libraries bundled with numpy and scipy keep to one thread there.

An Engine left by an exception (a tool's stop, cip_ros.tools.stopping, or an error) does
not wait for the runs under way: its pool's processes are asked to stop (SIGINT: a graph
run closes its bag) and killed after ``ABORT_GRACE_S``. Such a process ends at once on
SIGINT or SIGTERM outside a graph run (whose handlers, cip_ros.ros.spin, take them
meanwhile), without a traceback, in every phase: it starts with both signals blocked
until its handlers are in place.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import as_completed, Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
import contextlib
from dataclasses import dataclass, field
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from types import FrameType
from typing import Any, TypeVar

from cip_ros.core.config import ALL_SPECS, Config, from_flat, to_flat
from cip_ros.core.environ import set_for
from cip_ros.core.errors import CipError, ConfigError
from cip_ros.core.records import PlantState
from cip_ros.core.runner import run_closed_loop
from cip_ros.core.scenarios import Scenario

INITIAL_NAMES = ('initial.x_m', 'initial.x_dot_m_s', 'initial.theta_rad',
                 'initial.theta_dot_rad_s')
"""Sweepable entries of the initial state, in PlantState order."""
METRICS = ('iae_x', 'iae_theta', 'iac', 'iae_x_true', 'iae_theta_true', 'peak_cart_m',
           'window_peak_cart_m', 'balanced', 'fell_at_s', 'error')
"""The columns every row has after its parameters.

iae_x, iae_theta: on the encoder readings (what a rig records; the paper's indices);
*_true: on the true state; window_peak_cart_m: largest |x| within the spec's window (NaN
without one); balanced: 1.0 if the run neither fell nor failed; error: '' or why it failed.
"""
Row = dict[str, Any]
Progress = Callable[[int, int], None]
Item = TypeVar('Item')
Result = TypeVar('Result')
WORKER_ENVIRON = {'OPENBLAS_NUM_THREADS': '1', 'OMP_NUM_THREADS': '1', 'MKL_NUM_THREADS': '1'}
"""Environment the pool's processes start with: one BLAS (and OpenMP) thread each.

numpy's and scipy's wheels each bundle an OpenBLAS that starts a thread per core and keeps
those threads spinning for a while after a call; every run makes such calls (the LQR and
Kalman designs), so without a limit each process of the pool keeps two cores busy and N
processes contend for N cores. OpenBLAS reads the limit once, when it is loaded: it has to
be in a process's environment before numpy is imported, which is why the pool starts its
processes with ``spawn`` (a forked process would inherit the parent's OpenBLAS threads).
Dask's nanny sets the same variables for its workers (``distributed.nanny.pre-spawn-environ``).
"""
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
ABORT_GRACE_S = 0.5
"""How long an aborted pool's processes have to end once asked (s): a graph run stops and
closes its bag in 0.1-0.3 s; the processes still running then are killed."""


@dataclass(frozen=True)
class RunSpec:
    """One run: offline (:func:`run_one`), or through the node graph by a layer above.

    ``overrides`` maps flat parameter names (``alpha``, ``effects.drive_lag_s``,
    ``q_diag[2]`` for one entry of an array) or ``initial.*`` names to values, applied
    over ``base`` in order.
    """

    base: Config
    scenario: Scenario
    overrides: tuple[tuple[str, Any], ...] = ()
    sensors: str = 'encoders'
    duration_s: float | None = None
    window_s: tuple[float, float] | None = None
    labels: tuple[tuple[str, Any], ...] = field(default=())
    """Extra columns copied into the row (e.g. which perturbation this run is)."""

    def get(self, name: str, default: Any = None) -> Any:
        """The label ``name``, else the last override of ``name``, else ``default``."""
        for key, value in reversed((*self.overrides, *self.labels)):
            if key == name:
                return value
        return default


def check_name(name: str) -> None:
    """Raise ConfigError unless ``name`` is a sweepable parameter."""
    if name in INITIAL_NAMES:
        return
    flat, index = split_index(name)
    if flat not in ALL_SPECS:
        raise ConfigError(f'unknown parameter {name!r}; sweepable: any parameter of '
                          f'docs/parameters.md, an entry such as q_diag[2], or '
                          f'{", ".join(INITIAL_NAMES)}')
    spec = ALL_SPECS[flat]
    if index is not None and not (spec.kind == 'double_array' and spec.length is not None
                                  and 0 <= index < spec.length):
        raise ConfigError(f'{name!r}: {flat} has no entry {index}'
                          + (f' (it has {spec.length})' if spec.length else ''))


def split_index(name: str) -> tuple[str, int | None]:
    """``q_diag[2]`` -> (``q_diag``, 2); ``alpha`` -> (``alpha``, None)."""
    if name.endswith(']') and '[' in name:
        flat, _, rest = name.partition('[')
        try:
            return flat, int(rest[:-1])
        except ValueError as err:
            raise ConfigError(f'{name!r}: the index must be a whole number') from err
    return name, None


def build_config(base: Config, overrides: Sequence[tuple[str, Any]]) -> Config:
    """``base`` with the flat overrides applied (entries of arrays too), validated."""
    flat: dict[str, Any] = {}
    entries: dict[str, dict[int, Any]] = {}
    for name, value in overrides:
        if name in INITIAL_NAMES:
            continue
        key, index = split_index(name)
        if index is None:
            flat[key] = value
        else:
            entries.setdefault(key, {})[index] = value
    for key, changes in entries.items():
        values = list(flat.get(key, to_flat(base)[key]))
        for index, value in changes.items():
            values[index] = value
        flat[key] = tuple(values)
    return from_flat(flat, base)


def initial_state(scenario: Scenario, overrides: Sequence[tuple[str, Any]]) -> PlantState:
    """The scenario's initial state with the ``initial.*`` overrides (finite numbers)."""
    state = list(scenario.initial_state)
    for name, value in overrides:
        if name in INITIAL_NAMES:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                    not math.isfinite(value):
                raise ConfigError(f'{name} = {value!r} is not a finite number')
            state[INITIAL_NAMES.index(name)] = float(value)
    return PlantState(*state)


def check_spec(spec: RunSpec) -> None:
    """Raise ConfigError (parameter, value, limit) if the spec's overrides are invalid.

    The checks :func:`run_one` makes first, without the run: a sweep makes them for every
    run before it starts any.
    """
    build_config(spec.base, spec.overrides)
    initial_state(spec.scenario, spec.overrides)


def run_one(spec: RunSpec) -> Row:
    """Run one spec; its parameters, labels and the METRICS columns as a flat row."""
    row: Row = {name: value for name, value in spec.overrides}
    row.update(spec.labels)
    empty: Row = {m: math.nan for m in METRICS}
    empty.update(balanced=0.0, fell_at_s=math.nan, error='')
    try:
        config = build_config(spec.base, spec.overrides)
        scenario = spec.scenario
        start = initial_state(scenario, spec.overrides)
        if start != scenario.initial_state:
            scenario = Scenario(scenario.name, scenario.description, scenario.duration_s, start,
                                scenario.disturbance)
        run = run_closed_loop(config, scenario, sensors=spec.sensors,
                              duration_s=spec.duration_s)
        measured, true = run.measured_metrics(), run.metrics()
    except CipError as err:
        return {**row, **empty, 'error': str(err)}
    except (ArithmeticError, ValueError) as err:  # parameters the simulation cannot take
        return {**row, **empty, 'error': f'the simulation failed: {type(err).__name__}: {err}'}
    window = math.nan
    if spec.window_s is not None:
        inside = (run.time_s >= spec.window_s[0]) & (run.time_s <= spec.window_s[1])
        if inside.any():
            window = float(abs(run.true_state[inside, 0]).max())
    return {**row, 'iae_x': measured.iae_x, 'iae_theta': measured.iae_theta,
            'iac': measured.iac, 'iae_x_true': true.iae_x, 'iae_theta_true': true.iae_theta,
            'peak_cart_m': true.peak_cart_m, 'window_peak_cart_m': window,
            'balanced': 1.0 if run.fell_at_s is None else 0.0,
            'fell_at_s': math.nan if run.fell_at_s is None else run.fell_at_s, 'error': ''}


class Engine:
    """Maps a function over items, in order, locally or on a Dask cluster.

    Parameters
    ----------
    workers : int, optional
        Local processes (default: every core; 1 runs in this process).
    scheduler : str, optional
        Address of a Dask distributed scheduler (``tcp://host:8786``); dask is imported
        only then.
    """

    def __init__(self, workers: int | None = None, scheduler: str | None = None) -> None:
        if workers is not None and workers < 1:
            raise ConfigError(f'workers = {workers} must be at least 1')
        self.scheduler = scheduler
        self.workers = workers or os.cpu_count() or 1
        self._pool: ProcessPoolExecutor | None = None
        self._client: Any = None
        if scheduler is not None:
            self._client = _dask_client(scheduler)

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, kind: type[BaseException] | None, *exc: object) -> None:
        self.close(abort=kind is not None)

    def close(self, abort: bool = False) -> None:
        """Stop the local pool (``abort``: now, see the module); disconnect from the cluster."""
        if self._pool is not None:
            if abort:
                _abort(self._pool)
            else:
                self._pool.shutdown()
            self._pool = None
        if self._client is not None:
            self._client.close()
            self._client = None

    def map(self, specs: Sequence[RunSpec], progress: Progress | None = None) -> list[Row]:
        """The rows of ``specs`` (:func:`run_one`), in their order."""
        return self.run(run_one, specs, progress)

    def run(self, function: Callable[[Item], Result], items: Sequence[Item],
            progress: Progress | None = None) -> list[Result]:
        """``function`` of every item, in the items' order; ``progress(done, total)``.

        ``progress`` is called as each item finishes. Elsewhere than in this process,
        ``function`` and the items are pickled: a function of a module's top level, items of
        plain data.
        """
        total = len(items)
        results: dict[int, Result] = {}
        for done, (index, result) in enumerate(self._completed(function, items), start=1):
            results[index] = result
            if progress is not None:
                progress(done, total)
        return [results[index] for index in range(total)]

    def _completed(self, function: Callable[[Item], Result],
                   items: Sequence[Item]) -> Iterator[tuple[int, Result]]:
        if self._client is not None:
            yield from _dask_completed(self._client, function, items)
        elif self.workers == 1 or len(items) == 1:
            for index, item in enumerate(items):
                yield index, function(item)
        else:
            futures: dict[Future[Result], int] = {}
            # A spawning pool starts a process in each of the first submit()s, with this
            # environment and signal mask; a signal meanwhile comes once they are started.
            with set_for(WORKER_ENVIRON), _signals_held():
                if self._pool is None:
                    # Its first semaphore starts multiprocessing's resource tracker, which
                    # unblocks SIGINT and SIGTERM in this thread after: blocked below.
                    self._pool = ProcessPoolExecutor(
                        self.workers, mp_context=multiprocessing.get_context('spawn'),
                        initializer=_pool_process_start)
                with _blocked(STOP_SIGNALS):
                    for index, item in enumerate(items[:self.workers]):
                        futures[self._pool.submit(function, item)] = index
            for index, item in enumerate(items[self.workers:], start=self.workers):
                futures[self._pool.submit(function, item)] = index
            try:
                for future in as_completed(futures):
                    yield futures[future], future.result()
            except BrokenProcessPool as err:
                raise CipError(f'a process of the pool ended before its run: {err}') from err


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM that come in the block are delivered (the first) as it ends."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came: list[int] = []
    previous = {s: signal.signal(s, lambda signum, frame: came.append(signum))
                for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
        for signum in came[:1]:
            signal.raise_signal(signum)


@contextlib.contextmanager
def _blocked(signals: Sequence[int]) -> Iterator[None]:
    """``signals`` blocked in this thread: a process it starts meanwhile starts so."""
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, signals)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def _pool_process_start() -> None:
    """A pool process's first step: SIGINT or SIGTERM end it at once (see the module)."""
    for s in STOP_SIGNALS:
        signal.signal(s, _end_pool_process)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)


def _end_pool_process(signum: int, frame: FrameType | None) -> None:
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(128 + signum)


def _abort(pool: ProcessPoolExecutor) -> None:
    """End the pool now: no new runs, its processes asked to stop, then killed."""
    # No public API names a pool's processes before Python 3.14 (terminate_workers).
    processes = list((getattr(pool, '_processes', None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive() and process.pid is not None:
            with contextlib.suppress(OSError):
                os.kill(process.pid, signal.SIGINT)
    deadline = time.monotonic() + ABORT_GRACE_S
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
    for process in processes:
        if process.is_alive():
            process.kill()
            process.join(0.1)


def _dask_client(address: str) -> Any:
    try:
        from distributed import Client
    except ImportError as err:
        raise ConfigError(f'--scheduler {address} needs the dask distributed package '
                          f'(pip install "dask[distributed]"): {err}') from err
    try:
        return Client(address, timeout=10)  # type: ignore[no-untyped-call]
    except (OSError, TimeoutError, ValueError) as err:
        raise ConfigError(f'cannot reach the Dask scheduler at {address}: {err}') from err


def _dask_completed(client: Any, function: Callable[[Item], Result],
                    items: Sequence[Item]) -> Iterator[tuple[int, Result]]:
    from distributed import as_completed as dask_completed
    futures = client.map(function, list(items), pure=False)
    index = {f.key: i for i, f in enumerate(futures)}
    for future in dask_completed(futures):  # type: ignore[no-untyped-call]
        yield index[future.key], future.result()


class ProgressLine:
    """Prints ``done/total runs, elapsed, left`` to stderr at most every ``period_s``."""

    def __init__(self, what: str, period_s: float = 5.0, stream: Any = None) -> None:
        self.what = what
        self.period_s = period_s
        self.stream = stream or sys.stderr
        self.start = time.monotonic()
        self._last = -math.inf

    def __call__(self, done: int, total: int) -> None:
        """Report progress (always at the last run)."""
        now = time.monotonic()
        if now - self._last < self.period_s and done < total:
            return
        self._last = now
        elapsed = now - self.start
        left = elapsed / done * (total - done) if done else math.inf
        print(f'{self.what}: {done}/{total} runs, {elapsed:.0f} s, about {left:.0f} s left',
              file=self.stream, flush=True)


def rows_table(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """The union of the rows' keys, parameters first, METRICS last, in first-seen order."""
    names: list[str] = []
    for row in rows:
        for key in row:
            if key not in names and key not in METRICS:
                names.append(key)
    return names + list(METRICS)
