"""``experiment``: the paper's experiments through the node graph, recorded and analysed.

Each run starts plant_sim, the four loop nodes and the recorder in this process (the
composed layout), lock-step by default or in real time on request, records a bag,
and is analysed from that bag alone. Everything lands in one report directory:
report.md (tables beside the paper's), figures, the bags, results.json and .csv.

    experiment table2            # ILQR vs SMC, stabilisation (Table II, Figs. 3-5)
    experiment table3            # alpha = 0.3 / 0.5 / 0.7 / 0.9 (Table III)
    experiment disturbance       # matched step and sine disturbances (Figs. 6-8)
    experiment all --mode realtime --out reports/rt
    experiment table3 --rig-like # a rig-like column beside (config/rig_like.yaml)

Independent runs go in parallel, one per CPU core (``--workers``), on the studies Engine:
each in its own process and on a ROS domain of its own, the first free ones from
ROS_DOMAIN_ID on, held with a lock file while the runs go; a lock-step run's results do
not depend on it. Every output line of a run starts with ``[k/n] label``.

A run is a studies RunSpec: the parameters file as its base, the scenario, the controller
(and, on the rig-like plant, the parameters of config/rig_like.yaml) as overrides, and
its label and plant as labels.

SIGINT or SIGTERM (Ctrl-C) ends it within a second, exit code 130 or 143
(cip_ros.tools.stopping): the runs under way stop and close their bags, the report and its
files are not written, and one line says what the folder holds.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterator, Mapping, Sequence
import contextlib
import dataclasses
from dataclasses import dataclass
import json
import math
import os
from pathlib import Path
import shutil
import sys
import time
from typing import Any

from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.node import Node
from rclpy.task import Future

from cip_ros.analysis import analyze_run, load_run, plot_runs, RunAnalysis, RunData, to_csv
from cip_ros.analysis.tables import format_number
from cip_ros.core.config import Config, load_config, read_yaml, ros_parameters, to_flat
from cip_ros.core.errors import CipError, ConfigError
from cip_ros.core.paper import paper_row
from cip_ros.core.paths import check_output_folder
from cip_ros.core.runner import run_closed_loop
from cip_ros.core.scenarios import config_dir, get_scenario
from cip_ros.graph.description import GraphArguments
from cip_ros.graph.topics import JOINT_POSITIONS
from cip_ros.nodes.plant_sim import PlantSim
from cip_ros.nodes.sim_graph import compose, plant_finished
from cip_ros.ros.domains import lock_domain, LOCKS, MAX_DOMAIN_ID
from cip_ros.ros.spin import spin_nodes
from cip_ros.studies.engine import (
    build_config,
    check_spec,
    Engine,
    INITIAL_NAMES,
    Progress,
    RunSpec,
    split_index,
)
from cip_ros.tools import stopping
from cip_ros.tools.arguments import (
    duration,
    MAX_GRAPH_DURATION_S,
    period,
    workers,
)
from cip_ros.tools.stopping import Outputs

RIG_LIKE_FILE = config_dir() / 'rig_like.yaml'
"""The plant effects calibrate fitted to the paper's tables (docs/rig_like.md)."""

EXPERIMENTS: dict[str, tuple[tuple[str, str, float, str], ...]] = {
    'table2': (('ilqr', 'ilqr', 0.7, 'stabilization'),
               ('smc_alpha0.7', 'smc', 0.7, 'stabilization')),
    'table3': tuple((f'smc_alpha{a}', 'smc', a, 'stabilization') for a in (0.3, 0.5, 0.7, 0.9)),
    'disturbance': (('ilqr_disturbance', 'ilqr', 0.7, 'disturbance'),
                    ('smc_disturbance', 'smc', 0.7, 'disturbance')),
}
"""Each experiment's runs: label, controller_type, alpha, scenario."""
ORDER = ('table2', 'table3', 'disturbance')


def experiment_specs(name: str, base: Config, duration_s: float | None) -> tuple[RunSpec, ...]:
    """The runs of experiment ``name`` on the model plant, over ``base``."""
    return tuple(RunSpec(base, get_scenario(scenario, base.scenario_file or None),
                         (('controller_type', controller), ('alpha', alpha)),
                         duration_s=duration_s, labels=(('label', label), ('plant', 'model')))
                 for label, controller, alpha, scenario in EXPERIMENTS[name])


def rig_like_overrides() -> tuple[tuple[str, Any], ...]:
    """The parameters of RIG_LIKE_FILE (its ``/**`` blocks), as flat overrides."""
    document = read_yaml(RIG_LIKE_FILE, 'parameters file')
    return tuple(ros_parameters(document).items()) if document else ()


def rig_like(spec: RunSpec, plant: Sequence[tuple[str, Any]]) -> RunSpec:
    """The same run on the rig-like plant: ``plant`` (:func:`rig_like_overrides`) over it."""
    return dataclasses.replace(spec, overrides=(*spec.overrides, *plant),
                               labels=(('label', rig_like_label(spec)), ('plant', 'rig_like')))


def run_label(spec: RunSpec) -> str:
    """The run's name: its bag's, and its row's in the report."""
    return str(spec.get('label'))


def rig_like_label(spec: RunSpec) -> str:
    """The label of the run's rig-like twin."""
    return f'{run_label(spec)}_rig_like'


def _plant(spec: RunSpec) -> str:
    return str(spec.get('plant', 'model'))


class _Progress(Node):
    """Prints the plant's progress every few seconds of wall time, one labelled line each."""

    def __init__(self, plant: Callable[[], PlantSim | None], label: str,
                 period_s: float) -> None:
        super().__init__('experiment_progress')
        self._plant = plant
        self._label = label
        self._start = time.monotonic()
        self.create_timer(period_s, self._report, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _report(self) -> None:
        plant = self._plant()
        if plant is None or plant.session.samples < 0:
            return
        done = plant.rig.plant.time_s
        total = (plant.session.samples - 1) * plant.rig.plant.dt_s
        wall = time.monotonic() - self._start
        print(f'  {self._label}: {done:6.1f} / {total:.1f} s simulated, '
              f'{done / wall if wall > 0 else 0.0:.1f}x real time', flush=True)


@dataclass(frozen=True)
class RunJob:
    """One graph run for the Engine: the run and how the graph makes it (picklable)."""

    spec: RunSpec
    bag: Path
    params_file: Path
    """The parameters file the nodes read (``spec.base`` holds its values)."""
    mode: str
    storage: str
    progress_s: float
    tag: str
    """Prefix of the run's output lines: ``[k/n] label``."""
    domain_id: int | None = None
    """ROS_DOMAIN_ID of the run's graph; None: this process's."""


@dataclass(frozen=True)
class RunResult:
    """What a run found: its wall time, the analysis of its bag, the ideal-sensor indices."""

    wall_s: float
    analysis: RunAnalysis
    ideal: dict[str, float]


def run_job(job: RunJob) -> RunResult:
    """Run, record and analyse one run (in this process or a worker)."""
    if job.domain_id is not None:
        os.environ['ROS_DOMAIN_ID'] = str(job.domain_id)
    spec, plant = job.spec, _plant(job.spec)
    print(f'{job.tag}: {spec.get("controller_type")}, alpha {spec.get("alpha")}, '
          f'{spec.scenario.name}, {plant} plant, {job.mode}', flush=True)
    wall = run_graph(job)
    # The rig-like runs are measured as the rig measures: from the encoder reading.
    analysis = analyze_run(load_run(job.bag),
                           state=JOINT_POSITIONS.name if plant == 'rig_like' else None)
    ideal = _ideal(spec) if plant == 'model' else {}
    m = analysis.metrics
    print(f'{job.tag}: done in {wall:.1f} s: IAE_x {m.iae_x:.4f} m s, IAE_theta '
          f'{m.iae_theta:.4f} rad s, IAC {m.iac:.4f} m/s', flush=True)
    return RunResult(wall, analysis, ideal)


def run_jobs(jobs: Sequence[RunJob], workers: int,
             progress: Progress | None = None) -> list[RunResult]:
    """The runs, ``workers`` at a time on the studies Engine, in their order.

    In parallel every run has a ROS domain of its own (:func:`reserved_domains`); a
    lock-step run is deterministic, so its results do not depend on what runs beside it.
    With one worker the runs go one after the other in this process, on its domain.
    """
    with contextlib.ExitStack() as stack:
        if workers > 1 and len(jobs) > 1:
            domains = stack.enter_context(reserved_domains(len(jobs), _domain_id()))
            jobs = [dataclasses.replace(job, domain_id=domain)
                    for job, domain in zip(jobs, domains, strict=True)]
        # Closed first: its runs over, or, left by a stop or an error, ended (their bags
        # closed as far as they got).
        engine = stack.enter_context(Engine(workers))
        return engine.run(run_job, jobs, progress)


def _domain_id() -> int:
    text = os.environ.get('ROS_DOMAIN_ID', '')
    try:
        return int(text or 0)
    except ValueError as err:
        raise ConfigError(f'ROS_DOMAIN_ID = {text!r} is not a whole number') from err


@contextlib.contextmanager
def reserved_domains(count: int, first: int) -> Iterator[list[int]]:
    """``count`` ROS_DOMAIN_IDs no other process holds, from ``first`` on, held for the block.

    Each is held with an advisory lock on a file of its own in LOCKS, where the
    graph tests hold theirs: two lock-step graphs on one domain take each other's samples,
    and their loop nodes stop.

    Raises
    ------
    ConfigError
        If fewer than ``count`` of 0 .. MAX_DOMAIN_ID are free, or no lock can be made.
    """
    with contextlib.ExitStack() as held:
        domains: list[int] = []
        try:
            for k in range(MAX_DOMAIN_ID + 1):
                if len(domains) == count:
                    break
                domain = (first + k) % (MAX_DOMAIN_ID + 1)
                handle = lock_domain(domain)
                if handle is not None:
                    held.callback(handle.close)
                    domains.append(domain)
        except OSError as err:
            raise ConfigError(f'cannot hold ROS domains in {LOCKS}: '
                              f'{err.strerror or err} (--workers 1 needs none)') from err
        if len(domains) < count:
            raise ConfigError(f'{count} runs in parallel need as many free ROS domains; '
                              f'{len(domains)} of 0..{MAX_DOMAIN_ID} are (locks in '
                              f'{LOCKS}; --workers 1 needs none)')
        yield domains


def default_workers() -> int:
    """One run per CPU core this process may use."""
    return max(1, len(os.sched_getaffinity(0)))


def graph_parameters(spec: RunSpec) -> tuple[dict[str, Any], dict[str, Any]]:
    """The run's flat configuration, and its overrides as whole parameters for every node.

    An entry such as ``q_diag[2]`` becomes its whole array; the graph takes no ``initial.*``
    (the plant starts from its scenario's initial state).
    """
    initial = [name for name, _ in spec.overrides if name in INITIAL_NAMES]
    if initial:
        raise ConfigError(f'{initial[0]}: a graph run starts from the initial state of '
                          f'its scenario')
    flat = to_flat(build_config(spec.base, spec.overrides))
    names = dict.fromkeys(split_index(name)[0] for name, _ in spec.overrides)
    return flat, {name: flat[name] for name in names}


def run_graph(job: RunJob) -> float:
    """One recorded run of the composed graph; returns its wall time (s).

    The nodes read ``job.params_file``, then the spec's overrides, as from a parameters
    file after it; the bag's metadata keeps them (``overrides``).
    """
    spec = job.spec
    flat, parameters = graph_parameters(spec)
    metadata = {'label': run_label(spec), 'controller_type': flat['controller_type'],
                'alpha': flat['alpha'], 'scenario': spec.scenario.name, 'mode': job.mode,
                'plant': _plant(spec), 'sensors': 'encoders',
                'sample_rate_hz': flat['sample_rate_hz'], 'overrides': json.dumps(parameters)}
    extra: dict[str, Any] = {**parameters, 'recorder.storage': job.storage,
                             'recorder.metadata_json': json.dumps(metadata)}
    if spec.duration_s is not None:
        extra['sim.duration_s'] = spec.duration_s
    graph = GraphArguments(params_file=str(job.params_file), record=True, bag_path=str(job.bag),
                           mode=job.mode, scenario=spec.scenario.name, extra=extra)
    created: list[Node] = []

    def plant() -> PlantSim | None:
        node = created[0] if created else None
        return node if isinstance(node, PlantSim) else None

    factories = compose(graph, [lambda: _Progress(plant, job.tag, job.progress_s)], created)
    finished: list[Future[bool]] = []

    def until(nodes: Sequence[Node]) -> Future[bool]:
        finished.append(plant_finished(nodes))
        return finished[0]
    start = time.monotonic()
    code = spin_nodes(factories, ['experiment', '--ros-args', '--params-file',
                                  str(job.params_file)], until=until)
    if code != 0:
        raise CipError(f'run {run_label(spec)} failed (exit code {code})')
    if not (finished and finished[0].done()):
        stopping.run_stopped()  # a signal stopped it (its bag closed): the tool stops
        raise CipError(f'run {run_label(spec)} ended before its plant finished')
    return time.monotonic() - start


def _cell(value: float | None, digits: int = 4) -> str:
    return format_number(value, digits, missing='-')


def _paper(spec: RunSpec) -> dict[str, float]:
    return paper_row(spec.get('controller_type'), spec.get('alpha'), spec.scenario.name) or {}


def _ideal(spec: RunSpec) -> dict[str, float]:
    """The indices of the run offline, with the true state fed back."""
    run = run_closed_loop(build_config(spec.base, spec.overrides), spec.scenario,
                          sensors='ideal', duration_s=spec.duration_s)
    return run.metrics().as_dict()


def index_table(specs: Sequence[RunSpec], analyses: dict[str, RunAnalysis],
                ideal: dict[str, dict[str, float]]) -> str:
    """Graph (quantised encoders + estimator), offline ideal-sensor, and paper values.

    With rig-like runs among the analyses, each index gets their column too.
    """
    rig = {run_label(spec): analyses.get(rig_like_label(spec)) for spec in specs}
    with_rig = any(a is not None for a in rig.values())
    sources = ('graph', *(('rig-like',) if with_rig else ()), 'ideal', 'paper')
    head = '| run | ' + ' | '.join(
        f'{name} {source}' if k == 0 else source
        for name in ('IAE_x (m s)', 'IAE_theta (rad s)', 'IAC (m/s)')
        for k, source in enumerate(sources)) + \
        ' | peak abs(x) (m) graph | paper | settling x (s) graph |'
    lines = [head, '|---|' + '---:|' * (3 * len(sources) + 3)]
    for spec in specs:
        m = analyses[run_label(spec)].metrics
        i = ideal[run_label(spec)]
        p = _paper(spec)
        r = rig[run_label(spec)]
        cells = []
        for key in ('iae_x', 'iae_theta', 'iac'):
            cells.append(_cell(getattr(m, key)))
            if with_rig:
                cells.append(_cell(getattr(r.metrics, key)) if r is not None else '-')
            cells += [_cell(i[key]), _cell(p.get(key))]
        cells += [_cell(m.peak_cart_m, 3), _cell(p.get('peak_cart_m'), 2),
                  _cell(m.settling_time_x_s, 2)]
        lines.append(f'| {run_label(spec)} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def disturbance_table(specs: Sequence[RunSpec], runs: dict[str, RunData]) -> str:
    """Cart excursions in and after the paper's disturbance windows (Figs. 6-8)."""
    windows = (('step on, 30-50 s', 30.0, 50.0), ('step off, 50-70 s', 50.0, 70.0),
               ('sine, 70-90 s', 70.0, 90.0), ('after, 90-100 s', 90.0, 100.0))
    head = '| run | ' + ' | '.join(f'{w[0]}: peak abs(x) (m) / IAE_x (m s)' for w in windows)
    lines = [head + ' |', '|---|' + '---:|' * len(windows)]
    for name, plant in _with_rig_like(specs, runs):
        run = runs[name]
        end = float(run.time_s('ground_truth/state')[-1])
        state = JOINT_POSITIONS.name if plant == 'rig_like' else None
        cells = []
        for _, lo, hi in windows:
            if end < hi - 1e-6:
                cells.append('-')
                continue
            m = analyze_run(run, window=(lo, hi), state=state).metrics
            cells.append(f'{m.peak_cart_m:.3f} / {m.iae_x:.4f}')
        lines.append(f'| {name} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def _with_rig_like(specs: Sequence[RunSpec],
                   done: Mapping[str, object]) -> list[tuple[str, str]]:
    """Label and plant of ``specs``, each followed by its rig-like run's when that was made."""
    pairs = (((run_label(s), _plant(s)), (rig_like_label(s), 'rig_like')) for s in specs)
    return [(name, plant) for pair in pairs for name, plant in pair if name in done]


def _loop_health(analyses: dict[str, RunAnalysis], walls: dict[str, float]) -> list[str]:
    """The loop-health table: samples, drops, missing commands, rates, wall time, speed."""
    lines = ['| run | samples | dropped | commands missing | command rate (1/s, stamp time) '
             '| run wall time (s) | simulated / wall time |',
             '|---|---:|---:|---:|---:|---:|---:|']
    for label, a in analyses.items():
        missing = sum(c.missing for c in a.completeness)
        # In lock-step the bag's log time is simulated time: the speed comes from the
        # run's wall time, measured by this process.
        rate = a.command_rate_median_hz
        speed = a.encoder_samples / rate / walls[label] if rate > 0 and walls[label] > 0 \
            else math.nan
        lines.append(f'| {label} | {a.encoder_samples} | {a.dropped_samples} | {missing} | '
                     f'{rate:.1f} | {walls[label]:.1f} | {_cell(speed, 1)} |')
    return lines


def report_text(experiments: Sequence[str], specs: dict[str, tuple[RunSpec, ...]],
                analyses: dict[str, RunAnalysis], runs: dict[str, RunData],
                ideal: dict[str, dict[str, float]], walls: dict[str, float], mode: str,
                params_file: Path) -> str:
    """report.md: the tables beside the paper's and links to the figures."""
    lines = ['# cip_ros experiment report', '',
             f'Generated {time.strftime("%Y-%m-%d %H:%M:%S")} by `experiment '
             f'{" ".join(experiments)} --mode {mode}` with `{params_file}`.', '',
             'Every graph figure comes from the recorded bag alone (`analyze BAG`): plant_sim '
             '-> encoder_driver -> state_estimator -> controller -> stepper_driver at 1 kHz, '
             'quantised encoders (80000 counts/m, 1024 counts/rev) and the Kalman '
             'estimator. "ideal" is the offline runner with the true state fed back (no '
             'quantisation, no estimator). "paper" is the paper\'s rig.', '']
    if any(label.endswith('_rig_like') for label in analyses):
        lines += ['"rig-like" is the same graph with the plant effects of '
                  f"`{RIG_LIKE_FILE.name}` (fitted by `calibrate` to the paper's tables, "
                  'docs/rig_like.md), measured as the rig measures: from the encoder reading '
                  '(`joint_states`), not the true state.', '']
    titles = {'table2': 'Table II: ILQR vs integral SMC, stabilisation (Figs. 3-5)',
              'table3': 'Table III: influence of alpha (integral SMC, stabilisation)',
              'disturbance': 'Disturbance rejection (Figs. 6-8)'}
    for name in experiments:
        lines += [f'## {titles[name]}', '', index_table(specs[name], analyses, ideal), '']
        if name == 'disturbance':
            lines += ['Cart excursion per window (graph):', '',
                      disturbance_table(specs[name], runs), '',
                      'Paper (text of Section IV): ILQR overshoots by 0.07 m after the step '
                      'at 30 s and undershoots by -0.06 m when it is removed at 50 s; the '
                      'SMC keeps both small.', '']
        lines += [f'![cart position](figures/{name}/cart_position.png)', '',
                  f'![pendulum angle](figures/{name}/pendulum_angle.png)', '',
                  f'![control input](figures/{name}/control_input.png)', '']
    lines += ['## Loop health (from the bags)', '', *_loop_health(analyses, walls)]
    lines += ['', '## Where the simulation differs from the paper', '',
              "- The paper's rig carries nuts on the pendulum tip as an unknown disturbance "
              'and has friction, belt compliance, encoder noise and stepper resonances. The '
              "simulated plant here equals the controller's model (set `plant.*` to study "
              'mismatch), so the simulated IAE_theta and especially IAC are lower: the '
              "rig's control input chatters far more than the simulation's (paper IAC 7.9 "
              'and 16.1 against a few m/s here).',
              '- The paper gives neither the pendulum inertia I nor the damping k_d; the '
              "defaults assume a uniform rod and a light bearing. The ILQR's peak cart "
              'excursion (0.34 m simulated, 0.26 m on the rig) depends on them.',
              "- The shape of the result is the paper's: the SMC has a much smaller IAE_x "
              'and peak cart excursion than the ILQR with a similar IAE_theta, and alpha '
              'trades tracking against control effort.', '',
              '## Bags', '']
    lines += [f'- `{a.path}`' for a in analyses.values()]
    return '\n'.join(lines) + '\n'


REPORT_FILES = ('report.md', 'results.json', 'bags')
"""What an experiment report folder holds: one of them marks a folder ``--out`` may replace."""


def prepare_out(out: Path) -> None:
    """Replace the report folder ``out`` by an empty one with ``bags/``.

    Raises
    ------
    ConfigError
        If ``out`` cannot be written, or is a folder that is not a report (holds other
        files, or the current folder): such a folder is not deleted.
    """
    check_output_folder(out, '--out')
    try:
        if out.is_dir():
            here = Path.cwd().resolve()
            if out.resolve() == here or out.resolve() in here.parents:
                raise ConfigError(f'--out {out} holds the current folder; name a report '
                                  f'folder')
            if any(out.iterdir()) and not any((out / f).exists() for f in REPORT_FILES):
                raise ConfigError(f'--out {out} holds files but no experiment report '
                                  f'({", ".join(REPORT_FILES)}); name a new folder')
            _remove_report(out)
        (out / 'bags').mkdir(parents=True)
    except OSError as err:
        raise ConfigError(f'cannot make --out {out}: {err.strerror or err}') from err


def _remove_report(out: Path) -> None:
    """Remove the old report ``out``, renamed out of the way first.

    A stop while it goes then never leaves a report that lacks part of its files.
    """
    old = out.with_name(f'.{out.name}.old-{os.getpid()}')
    try:
        os.replace(out, old)
    except OSError:  # a mount point, say: removed where it is
        old = out
    stopping.leaves(f'nothing written; the old report {out} removed, what is left of it in '
                    f'{old}')
    shutil.rmtree(old)
    stopping.leaves(f'nothing written; the old report {out} removed')


def write_results(out: Path, names: Sequence[str], specs: dict[str, tuple[RunSpec, ...]],
                  results: Mapping[str, RunResult], mode: str, params_file: Path) -> Path:
    """The figures, results.csv, results.json and report.md of the runs; report.md's path.

    Put in place together once all are written (cip_ros.tools.stopping): a stop or an
    error before leaves ``out`` with its bags alone.
    """
    analyses = {name: r.analysis for name, r in results.items()}
    ideal = {name: r.ideal for name, r in results.items()}
    walls = {name: r.wall_s for name, r in results.items()}
    runs = {name: load_run(out / 'bags' / name) for name in results}
    stopping.leaves(f'no report; {out / "bags"}: the bags of the {len(results)} runs')
    with Outputs(written=f'{out / "report.md"} written') as outputs:
        figures = outputs.folder(out / 'figures')
        for name in names:
            plot_runs([runs[label] for label, _ in _with_rig_like(specs[name], runs)],
                      figures / name)
        to_csv(list(analyses.values()), outputs.file(out / 'results.csv'))
        outputs.file(out / 'results.json').write_text(json.dumps(
            {label: {'graph': a.as_dict(), 'ideal': ideal[label]}
             for label, a in analyses.items()}, indent=2, default=str))
        text = report_text(names, specs, analyses, runs, ideal, walls, mode, params_file)
        outputs.file(out / 'report.md').write_text(text)
    return out / 'report.md'


def check_params(params_file: Path, rig_like: bool) -> None:
    """Raise ConfigError unless the parameters file (and the rig-like one) can run.

    Checked before any run starts, as the nodes take it (a ROS 2 parameters file: node
    names mapped to ``ros__parameters`` blocks) and as the ideal-sensor runs read it.
    """
    config: Config | None = None
    for path in [params_file, *([RIG_LIKE_FILE] if rig_like else [])]:
        document = read_yaml(path, 'parameters file')
        if document is not None and not (isinstance(document, Mapping) and all(
                isinstance(block, Mapping) and isinstance(block.get('ros__parameters'), Mapping)
                for block in document.values())):
            raise ConfigError(f'parameters file {path} must map node names to blocks with '
                              f'ros__parameters (a ROS 2 parameters file)')
        config = load_config(path, config)


def build_parser() -> argparse.ArgumentParser:
    """Command line of ``experiment``."""
    parser = argparse.ArgumentParser(prog='experiment', description=__doc__.splitlines()[0])
    # The choices are checked below: argparse of Python < 3.12 refuses a '*' positional
    # with choices when it is left out (python/cpython#92445, #53834).
    parser.add_argument('experiments', nargs='*', metavar='{' + ','.join([*ORDER, 'all']) + '}',
                        help='which (default: table2)')
    parser.add_argument('--mode', choices=('lockstep', 'realtime'), default='lockstep')
    parser.add_argument('--out', default='reports/latest', help='report directory')
    parser.add_argument('--params', help='ROS parameters file (default: config/cip_ros.yaml)')
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap')
    parser.add_argument('--duration', type=duration(MAX_GRAPH_DURATION_S),
                        help='shorten (or lengthen) every run (s)')
    parser.add_argument('--progress', type=period, default=5.0,
                        help='seconds between progress lines')
    parser.add_argument('--rig-like', action='store_true',
                        help=f'also run every experiment on the rig-like plant (config/'
                             f'{RIG_LIKE_FILE.name} over the parameters file): one more column')
    parser.add_argument('--workers', type=workers,
                        help='runs at once, each in its own process and ROS domain (default: '
                             'one per CPU core; 1: one after the other in this process)')
    return parser


def run_experiments(specs: Mapping[str, Sequence[RunSpec]], args: argparse.Namespace,
                    params_file: Path, out: Path) -> dict[str, RunResult]:
    """Every run of the experiments once (then its rig-like run with ``--rig-like``), by label.

    Every run's parameters are checked before the first starts.
    """
    unique = list({run_label(s): s for runs in specs.values() for s in runs}.values())
    if args.rig_like:
        plant = rig_like_overrides()
        unique = [s for spec in unique for s in (spec, rig_like(spec, plant))]
    for spec in unique:
        check_spec(spec)
    jobs = [RunJob(spec, out / 'bags' / run_label(spec), params_file, args.mode, args.storage,
                   args.progress, f'[{k}/{len(unique)}] {run_label(spec)}')
            for k, spec in enumerate(unique, 1)]
    count = min(args.workers or default_workers(), len(jobs))
    if count > 1:
        print(f'{len(jobs)} runs, {count} at a time', flush=True)
    done = 0

    def counted(runs: int, total: int) -> None:
        nonlocal done
        done = runs
    stopping.leaves(lambda: f'no report; {out / "bags"}: the bags of {done} of {len(jobs)} '
                            f'runs finished, and of any the stop cut short')
    return {run_label(spec): result
            for spec, result in zip(unique, run_jobs(jobs, count, counted), strict=True)}


def main(argv: list[str] | None = None) -> int:
    """Run, record, analyse, report."""
    parser = build_parser()
    args = parser.parse_args(argv)
    unknown = [e for e in args.experiments if e not in (*ORDER, 'all')]
    if unknown:
        parser.error(f'argument experiments: invalid choice: {unknown[0]!r} (choose from '
                     f'{", ".join(repr(c) for c in (*ORDER, "all"))})')
    chosen = args.experiments or ['table2']
    names = list(ORDER) if 'all' in chosen else list(dict.fromkeys(chosen))
    params_file = Path(args.params) if args.params else config_dir() / 'cip_ros.yaml'
    out = Path(args.out)
    try:
        check_params(params_file, args.rig_like)
        base = load_config(params_file)
        specs = {n: experiment_specs(n, base, args.duration) for n in names}
        stopping.leaves(f'nothing written ({out} as it was)')
        prepare_out(out)
        stopping.leaves(f'no report; {out / "bags"} empty')
        results = run_experiments(specs, args, params_file, out)
        report = write_results(out, names, specs, results, args.mode, params_file)
    except CipError as err:
        print(f'experiment: error: {err}', file=sys.stderr)
        return 2
    print(f'report: {report}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
