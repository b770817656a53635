"""Bad command-line input to every executable: one line naming it, a non-zero exit.

Every executable of the package (cip_ros.tools.programs) is run as a subprocess with each
class of bad input that applies to it: a missing file, a folder where a file is wanted, a
file that is not UTF-8, YAML that is not YAML, not a mapping or of the wrong shape, an output path
that cannot be one, an unknown option, an option without its value, a number out of
range. Each must end with a non-zero exit status, without a traceback, in a few lines
that name what was wrong. The node executables get their bad input through ``--ros-args``
(``--params-file`` and ``-p``) and must refuse it before they spin.

The subprocesses run a few at a time in a thread pool, once for every case selected;
each case is then its own test. Below them, unit tests of the checks the tools make
before any work starts (a sweep's runs, output folders and files, numeric options).
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
import math
import os
from pathlib import Path
import subprocess
import sys
from typing import Any

from graph_tools import private_domain_id, ROOT
import pytest

from cip_ros.analysis.metadata import read_bag_info
from cip_ros.bags.errors import BagError
from cip_ros.bags.writer import BagWriter
from cip_ros.core import config as config_module
from cip_ros.core import paths
from cip_ros.core.config import ALL_SPECS, check_value, Config, node_specs, read_yaml
from cip_ros.core.errors import ConfigError
from cip_ros.core.scenarios import get_scenario, load_scenarios
from cip_ros.studies import engine as engine_module
from cip_ros.studies.engine import check_spec, RunSpec
from cip_ros.testing.synthetic import accel_stamped_cdr
from cip_ros.tools import arguments, calibrate, experiment, sweep
from cip_ros.tools.programs import PROGRAMS

BIN = Path(sys.executable).parent
MAX_ERROR_LINES = 3
"""Most lines the error of one bad input may take (argparse's usage block aside)."""
TIMEOUT_S = 60.0
"""A case still running after this long spins instead of refusing its input."""
POOL_SIZE = 3


def executables() -> dict[str, str]:
    """Every executable of the package (cip_ros.tools.programs, from which setup.py makes them)."""
    return dict(PROGRAMS)


NODE_EXECUTABLES = ('plant_sim', 'encoder_driver', 'state_estimator', 'controller',
                    'stepper_driver', 'sim_graph', 'recorder', 'rig_bridge', 'rig_graph')
"""The executables that spin ROS nodes (spin_nodes): bad input goes in by --ros-args."""
RIG = ('rig_bridge', 'rig_graph')
"""Executables whose nodes refuse lock-step mode: given mode:=realtime, so that a refusal
is the bad input's."""
SCENARIO_READERS = ('plant_sim', 'stepper_driver', 'sim_graph')
"""Node executables that read a scenarios file (scenario_file) as they start."""


# -- the bad files -------------------------------------------------------------------------

NOT_UTF8 = b'/**:\n  ros__parameters:\n    alpha: 0.5 # \xff\xfe\n'
FILES = {
    'not_utf8.yaml': NOT_UTF8,
    'not_yaml.yaml': b'alpha: [0.5\n',
    'a_list.yaml': b'- 1\n- 2\n',
    'no_ros_parameters.yaml': b'/**:\n  ros__parameters: 5\n',
    'alpha_high.yaml': b'/**:\n  ros__parameters:\n    alpha: 1.5\n',
    'scenario_not_mapping.yaml': b'stabilization: 5\n',
    'disturbance_not_list.yaml': (b'stabilization:\n  duration_s: 1.0\n  initial_state: '
                                  b'[0.0, 0.0, 0.1, 0.0]\n  disturbance: 5\n'),
    'a_file': b'not a folder\n',
}


def _bag(path: Path) -> Path:
    with BagWriter(path) as writer:
        writer.add_topic('/cip/command', 'geometry_msgs/msg/AccelStamped', 'reliable')
        writer.set_metadata({'label': 'bad input', 'mode': 'lockstep'})
        for i in range(5):
            writer.write('/cip/command', i * 1_000_000, accel_stamped_cdr(i * 1_000_000,
                                                                          (1.0, 0.0, 0.0)))
    return path


def _garbage(count: int = 64) -> bytes:
    """Bytes that are not UTF-8 (0xb8 cannot start a character)."""
    return bytes([0xb8]) + bytes((i * 151 + 7) % 256 for i in range(count - 1))


@pytest.fixture(scope='module')
def inputs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder holding every bad input file and bag, and a good bag."""
    root = tmp_path_factory.mktemp('bad_inputs')
    for name, data in FILES.items():
        (root / name).write_bytes(data)
    (root / 'a_folder.yaml').mkdir()
    good = _bag(root / 'good_bag')
    for name, meta, run in (('bag_meta_not_utf8', _garbage(), None),
                            ('bag_run_not_utf8', None, _garbage()),
                            ('bag_meta_list', b'- 1\n', None),
                            ('bag_meta_shape', b'rosbag2_bagfile_information:\n'
                                               b'  topics_with_message_count: 5\n', None),
                            ('bag_meta_not_yaml', b'rosbag2_bagfile_information: [1\n', None)):
        bag = _bag(root / name)
        if meta is not None:
            (bag / 'metadata.yaml').write_bytes(meta)
        if run is not None:
            (bag / 'run.yaml').write_bytes(run)
    (root / 'bag_without_metadata').mkdir()
    assert good.is_dir()
    return root


# -- the cases -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Case:
    """One executable, one bad input: its arguments and what the error must name.

    ``args`` may hold ``{in}`` for the inputs folder. ``words``: all must appear in the
    output. ``code``: the exit status wanted (None: any but 0).
    """

    executable: str
    name: str
    args: tuple[str, ...]
    words: tuple[str, ...] = ()
    code: int | None = None
    xfail: str | None = None

    @property
    def id(self) -> str:
        return f'{self.executable}-{self.name}'


def _node_args(executable: str, *ros: str) -> tuple[str, ...]:
    base = ('--ros-args', '-p', 'mode:=realtime') if executable in RIG else ()
    return (*base, '--ros-args', *ros)


def _out_of_range(executable: str) -> tuple[str, str]:
    """A parameter the executable's nodes declare, and a value above its limit."""
    if executable in ('sim_graph', 'rig_graph'):
        return 'alpha', '1.5'
    spec = next(s for s in node_specs(executable)
                if s.kind == 'double' and s.high is not None)
    assert spec.high is not None
    return spec.name, repr(float(spec.high) * 10.0 + 1.0)


def node_cases(executable: str) -> list[Case]:
    """The bad --ros-args input every node executable must refuse before spinning."""
    name, value = _out_of_range(executable)
    params = {
        'params_file_missing': ('missing.yaml', ('missing.yaml', 'No such file')),
        'params_file_folder': ('a_folder.yaml', ('a_folder.yaml', 'folder')),
        'params_file_not_utf8': ('not_utf8.yaml', ('not_utf8.yaml', 'not UTF-8', '0xff')),
        'params_file_not_mapping': ('a_list.yaml', ('a_list.yaml',)),
        'params_file_wrong_shape': ('no_ros_parameters.yaml', ('no_ros_parameters.yaml',
                                                               'ros__parameters')),
    }
    cases = [Case(executable, case, _node_args(executable, '--params-file', f'{{in}}/{file}'),
                  words) for case, (file, words) in params.items()]
    cases += [
        Case(executable, 'params_file_without_path', _node_args(executable, '--params-file'),
             ('--params-file',)),
        Case(executable, 'option_without_value', _node_args(executable, '-p'), ('-p',)),
        Case(executable, 'unknown_option', _node_args(executable, '--no-such-option'),
             ('--no-such-option',)),
        Case(executable, 'out_of_range', _node_args(executable, '-p', f'{name}:={value}'),
             (name,)),
    ]
    if executable == 'controller':
        cases += [
            Case(executable, 'params_file_out_of_range',
                 _node_args(executable, '--params-file', '{in}/alpha_high.yaml'),
                 ('alpha', '1.5')),
            Case(executable, 'empty_list', _node_args(executable, '-p', 'q_diag:=[]'),
                 ('q_diag', 'no value')),
        ]
    if executable == 'sim_graph':
        cases += [
            Case(executable, 'without_a_device', ('--without', 'plant_sim', '--ros-args'),
                 ('plant_sim', 'only loop nodes')),
            Case(executable, 'without_nothing', ('--without', '--ros-args'),
                 ('--without', 'e.g. --without controller')),
        ]
    if executable in SCENARIO_READERS:
        for case, file, words in (
                ('scenarios_file_not_utf8', 'not_utf8.yaml', ('not_utf8.yaml', 'not UTF-8')),
                ('scenarios_file_wrong_shape', 'scenario_not_mapping.yaml',
                 ('scenario_not_mapping.yaml', 'stabilization'))):
            cases.append(Case(executable, case, _node_args(
                executable, '-p', f'scenario_file:={{in}}/{file}'), words))
    return cases


FILE_KINDS = (('missing', 'missing.yaml', ('missing.yaml', 'No such file')),
              ('folder', 'a_folder.yaml', ('a_folder.yaml', 'folder')),
              ('not_utf8', 'not_utf8.yaml', ('not_utf8.yaml', 'not UTF-8', '0xff', 'offset')),
              ('not_mapping', 'a_list.yaml', ('a_list.yaml',)))
"""Bad files of every input-file option: (case, file, what the error must name)."""


def file_cases(executable: str, option: str, what: str,
               kinds: tuple[tuple[str, str, tuple[str, ...]], ...]) -> list[Case]:
    """An input-file option given each of ``kinds`` of bad file."""
    return [Case(executable, f'{what}_{kind}', (option, f'{{in}}/{file}'), words, 2)
            for kind, file, words in kinds]


WRONG_SHAPE = ('wrong_shape', 'no_ros_parameters.yaml', ('no_ros_parameters.yaml',
                                                        'ros__parameters'))
CONFIG_KINDS = (*FILE_KINDS, WRONG_SHAPE,
                ('out_of_range', 'alpha_high.yaml', ('alpha_high.yaml', 'alpha = 1.5', '< 1')))
PARAMS_KINDS = (*FILE_KINDS, WRONG_SHAPE)
SCENARIO_KINDS = (FILE_KINDS[2],
                  ('wrong_shape', 'scenario_not_mapping.yaml',
                   ('scenario_not_mapping.yaml', 'stabilization', 'mapping')),
                  ('bad_disturbance', 'disturbance_not_list.yaml',
                   ('disturbance_not_list.yaml', 'disturbance')))
"""A second input file of a tool: its own failures only (the reading is the same)."""


def tool_cases() -> list[Case]:
    """The bad input of the tools (argparse command lines)."""
    cases: list[Case] = []
    positional = {'analyze': ('{in}/good_bag',), 'repair': ('{in}/good_bag',)}
    for tool in ('simulate', 'experiment', 'analyze', 'sweep', 'calibrate', 'repair',
                 'reference', 'virtual_rig'):
        cases.append(Case(tool, 'unknown_option', (*positional.get(tool, ()),
                                                   '--no-such-option'), ('--no-such-option',),
                          2))

    cases += file_cases('simulate', '--config', 'config', CONFIG_KINDS)
    cases += file_cases('simulate', '--scenarios', 'scenarios', SCENARIO_KINDS)
    cases += [
        Case('simulate', 'option_without_value', ('--config',), ('--config',), 2),
        Case('simulate', 'alpha_out_of_range', ('--alpha', '1.5'), ('--alpha', '1.5', '< 1'),
             2),
        Case('simulate', 'duration_negative', ('--duration', '-1'), ('--duration', '-1'), 2),
        Case('simulate', 'unknown_scenario', ('nowhere',), ('nowhere',), 2),
    ]

    out = ('--out', '{in}/sweep_out')
    cases += [Case('sweep', c.name, (*c.args, *out), c.words, c.code)
              for c in (file_cases('sweep', '--params', 'params', PARAMS_KINDS)
                        + file_cases('sweep', '--scenarios', 'scenarios', SCENARIO_KINDS[:2]))]
    cases += [
        Case('sweep', 'out_is_a_file', ('--out', '{in}/a_file'), ('a_file', 'not a folder'), 2),
        Case('sweep', 'out_under_a_file', ('--out', '{in}/a_file/sub'),
             ('a_file', 'not a folder'), 2),
        Case('sweep', 'option_without_value', ('--out',), ('--out',), 2),
        Case('sweep', 'grid_out_of_range', ('--grid', 'alpha=0.5,1.5', *out),
             ('alpha = 1.5 must be < 1', 'run 2 of 2'), 2),
        Case('sweep', 'grid_not_a_number', ('--grid', 'alpha=abc', *out),
             ("alpha = 'abc' is not a number",), 2),
        Case('sweep', 'workers_zero', ('--workers', '0', *out), ('--workers', '0'), 2),
        Case('sweep', 'progress_negative', ('--progress', '-1', *out), ('--progress', '-1'),
             2),
        Case('sweep', 'samples_negative', ('--samples', '-1', *out), ('--samples', '-1'), 2),
        Case('sweep', 'seed_negative', ('--seed', '-1', *out), ('--seed', '-1'), 2),
    ]

    cal = ('--out', '{in}/cal_out', '--config-dir', '{in}/cal_cfg')
    cases += [Case('calibrate', c.name, (*c.args, *cal), c.words, c.code)
              for c in file_cases('calibrate', '--params', 'params', PARAMS_KINDS)]
    cases += [
        Case('calibrate', 'config_dir_is_a_file', ('--config-dir', '{in}/a_file', '--out',
                                                   '{in}/cal_out'), ('a_file', 'not a folder'),
             2),
        Case('calibrate', 'out_is_a_file', ('--out', '{in}/a_file', '--config-dir',
                                            '{in}/cal_cfg'), ('a_file', 'not a folder'), 2),
        Case('calibrate', 'option_without_value', ('--config-dir',), ('--config-dir',), 2),
        Case('calibrate', 'samples_zero', ('--samples', '0', *cal), ('--samples', '0'), 2),
        Case('calibrate', 'progress_negative', ('--progress', '-1', *cal),
             ('--progress', '-1'), 2),
        Case('calibrate', 'seed_negative', ('--seed', '-1', *cal), ('--seed', '-1'), 2),
    ]

    exp = ('--out', '{in}/exp_out')
    cases += [Case('experiment', c.name, (*c.args, *exp), c.words, c.code)
              for c in file_cases('experiment', '--params', 'params', PARAMS_KINDS)]
    cases += [
        Case('experiment', 'out_is_a_file', ('--out', '{in}/a_file'), ('a_file', 'not a folder'),
             2),
        Case('experiment', 'out_holds_no_report', ('--out', '{in}/good_bag'),
             ('good_bag', 'no experiment report'), 2),
        Case('experiment', 'option_without_value', ('--params',), ('--params',), 2),
        Case('experiment', 'progress_negative', ('--progress', '-1', *exp),
             ('--progress', '-1'), 2),
        Case('experiment', 'workers_zero', ('--workers', '0', *exp), ('--workers', '0'), 2),
    ]

    for name, bag, words in (
            ('bag_missing', 'missing_bag', ('missing_bag', 'does not exist')),
            ('bag_is_a_file', 'a_file', ('a_file', 'not a folder')),
            ('bag_without_metadata', 'bag_without_metadata', ('no metadata.yaml',)),
            ('metadata_not_utf8', 'bag_meta_not_utf8', ('metadata.yaml', 'not UTF-8',
                                                        '0xb8', 'offset 0')),
            ('run_yaml_not_utf8', 'bag_run_not_utf8', ('run.yaml', 'not UTF-8', '0xb8')),
            ('metadata_not_yaml', 'bag_meta_not_yaml', ('metadata.yaml', 'not valid YAML')),
            ('metadata_not_mapping', 'bag_meta_list', ('metadata.yaml',
                                                       'rosbag2_bagfile_information')),
            ('metadata_wrong_shape', 'bag_meta_shape', ('metadata.yaml',
                                                        'topics_with_message_count'))):
        cases.append(Case('analyze', name, (f'{{in}}/{bag}',), words, 2))
    good = '{in}/good_bag'
    cases += [
        Case('analyze', 'csv_is_a_folder', (good, '--csv', '{in}/a_folder.yaml'),
             ('a_folder.yaml', 'folder'), 2),
        Case('analyze', 'markdown_in_missing_folder', (good, '--markdown', '{in}/no/run.md'),
             ('--markdown', 'does not exist'), 2),
        Case('analyze', 'figures_is_a_file', (good, '--figures', '{in}/a_file'),
             ('a_file', 'not a folder'), 2),
        Case('analyze', 'window_not_finite', (good, '--window', 'nan', '1'), ('nan',), 2),
        Case('analyze', 'window_reversed', (good, '--window', '5', '1'), ('--window',), 2),
        Case('analyze', 'option_without_value', (good, '--csv'), ('--csv',), 2),
        Case('analyze', 'no_bag', (), ('BAG',), 2),
    ]

    cases += [
        Case('repair', 'source_missing', ('{in}/missing_bag',), ('missing_bag',), 2),
        Case('repair', 'source_without_storage', ('{in}/a_folder.yaml',),
             ('a_folder.yaml', 'no .mcap or .db3'), 2),
        Case('repair', 'source_is_a_yaml_file', ('{in}/not_utf8.yaml',),
             ('not_utf8.yaml', 'not a bag'), 2),
        Case('repair', 'destination_exists', (good, '{in}/a_folder.yaml'),
             ('a_folder.yaml', 'exists already'), 2),
        Case('repair', 'destination_under_a_file', (good, '{in}/a_file/bag'),
             ('a_file', 'not a folder'), 2),
        Case('repair', 'no_source', (), ('src',), 2),
        # repair completes what a bag's metadata lacks: an undecodable metadata.yaml or
        # run.yaml is named in its report, and the bag is rebuilt (exit 0).
        Case('repair', 'metadata_not_utf8', ('{in}/bag_meta_not_utf8',
                                             '{in}/repaired_meta'),
             ('metadata.yaml', 'not UTF-8', '0xb8'), 0),
        Case('repair', 'run_yaml_not_utf8', ('{in}/bag_run_not_utf8', '{in}/repaired_run'),
             ('run.yaml', 'not UTF-8', '0xb8'), 0),
    ]

    cases += [
        Case('reference', 'root_is_a_file', ('--root', '{in}/a_file'),
             ('a_file', 'not a folder'), 2),
        Case('reference', 'root_missing', ('--check', '--root', '{in}/missing_root'),
             ('missing_root', 'not a folder'), 2),
        Case('reference', 'option_without_value', ('--root',), ('--root',), 2),
    ]

    cases += file_cases('virtual_rig', '--config', 'config', CONFIG_KINDS)
    cases += [
        Case('virtual_rig', 'option_without_value', ('--config',), ('--config',), 2),
        Case('virtual_rig', 'unknown_scenario', ('--scenario', 'nowhere'), ('nowhere',), 2),
        Case('virtual_rig', 'protocol_version_out_of_range', ('--protocol-version', '300'),
             ('--protocol-version', '300'), 2),
        Case('virtual_rig', 'clock_drift_out_of_range', ('--clock-drift-ppm', '1e9'),
             ('--clock-drift-ppm',), 2),
        Case('virtual_rig', 'trace_is_a_folder', ('--trace', '{in}/a_folder.yaml'),
             ('a_folder.yaml',), 2),
    ]

    cases += [
        Case('rig_check', 'no_port', (), ('port',), 2),
        Case('rig_check', 'neither_travel_nor_no_motion', ('{in}/a_file',),
             ('--travel-mm', '--no-motion'), 2),
        Case('rig_check', 'travel_out_of_range', ('--travel-mm', '1e9', '{in}/a_file'),
             ('1e9', '[1, 1000]'), 2),
        Case('rig_check', 'wait_out_of_range', ('--no-motion', '--wait-s', '-1', '{in}/a_file'),
             ('--wait-s', '-1', '600'), 2),
        Case('rig_check', 'config_missing', ('--no-motion', '--config', '{in}/missing.yaml',
                                             '{in}/a_file'), ('missing.yaml', 'No such file'), 2),
        # A port that is not there is check 1's failure, reported as such (exit 1).
        Case('rig_check', 'port_missing', ('--no-motion', '{in}/no_such_tty'),
             ('no_such_tty', 'No such file'), 1),
        Case('rig_check', 'port_is_a_folder', ('--no-motion', '{in}/a_folder.yaml'),
             ('a_folder.yaml', 'Is a directory'), 1),
    ]
    return cases


CASES = [c for e in NODE_EXECUTABLES for c in node_cases(e)] + tool_cases()
XFAIL: dict[str, str] = {}
"""Cases that fail for code outside this suite's reach: case id -> the defect (strict: a
case that passes again must leave this list)."""


@dataclass
class Outcome:
    """How one case's process ended."""

    code: int | None
    output: str
    command: list[str] = field(default_factory=list)


def _run(case: Case, inputs: Path, workdir: Path) -> Outcome:
    args = [a.replace('{in}', str(inputs)) for a in case.args]
    command = [str(BIN / case.executable), *args]
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    if case.executable in NODE_EXECUTABLES or case.executable == 'experiment':
        env['ROS_DOMAIN_ID'] = str(private_domain_id())
    try:
        done = subprocess.run(command, cwd=workdir, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True,
                              errors='replace', timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired as err:
        output = err.output.decode(errors='replace') if isinstance(err.output, bytes) \
            else err.output or ''
        return Outcome(None, output, command)
    return Outcome(done.returncode, done.stdout, command)


@pytest.fixture(scope='module')
def outcomes(request: pytest.FixtureRequest, inputs: Path,
             tmp_path_factory: pytest.TempPathFactory) -> dict[str, Outcome]:
    """Every selected case's outcome, run POOL_SIZE at a time."""
    selected = {item.callspec.params['case'].id for item in request.session.items
                if item.module is sys.modules[__name__] and hasattr(item, 'callspec')
                and 'case' in item.callspec.params}
    chosen = [c for c in CASES if c.id in selected]
    workdir = tmp_path_factory.mktemp('cli_cwd')
    with ThreadPoolExecutor(POOL_SIZE) as pool:
        results = pool.map(lambda c: (c.id, _run(c, inputs, workdir)), chosen)
        return dict(results)


def error_lines(output: str) -> list[str]:
    """The output's lines, without argparse's usage block (it precedes ``prog: error:``)."""
    lines = [line for line in output.splitlines() if line.strip()]
    kept: list[str] = []
    in_usage = False
    for line in lines:
        if line.startswith('usage: '):
            in_usage = True
        elif in_usage and not line.startswith(' '):
            in_usage = False
        if not in_usage:
            kept.append(line)
    return kept


def _params() -> Iterator[Any]:
    for case in CASES:
        marks = [pytest.mark.xfail(strict=True, reason=XFAIL[case.id])] \
            if case.id in XFAIL else []
        yield pytest.param(case, id=case.id, marks=marks)


@pytest.mark.parametrize('case', list(_params()))
def test_bad_input_gives_one_line_and_a_failed_exit(case: Case,
                                                    outcomes: dict[str, Outcome]) -> None:
    outcome = outcomes[case.id]
    shown = f'{" ".join(outcome.command)}\n{outcome.output[-3000:]}'
    assert outcome.code is not None, f'still running after {TIMEOUT_S:g} s: {shown}'
    assert 'Traceback' not in outcome.output, shown
    if case.code is None:
        assert outcome.code != 0, shown
    else:
        assert outcome.code == case.code, shown
    if case.code != 0:
        assert len(error_lines(outcome.output)) <= MAX_ERROR_LINES, shown
    for word in case.words:
        assert word.replace('{in}', '') in outcome.output, f'{word!r} not named: {shown}'


def test_every_executable_gets_bad_input() -> None:
    assert set(NODE_EXECUTABLES) < set(executables())
    assert {c.executable for c in CASES} == set(executables())
    assert len({c.id for c in CASES}) == len(CASES)


# -- unit tests of the checks ---------------------------------------------------------------

SHORT = 0.1


class _NoEngine:
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        raise AssertionError('a run was started')


def test_a_sweep_checks_every_run_before_it_starts_one(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(sweep, 'Engine', _NoEngine)
    code = sweep.main(['--grid', 'alpha=0.3,1.5,0.7,2', '--grid', 'k_sw=1', '--out',
                       str(tmp_path / 'out')])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err.count('\n') == 0
    assert err.startswith('sweep: error: alpha = 1.5 must be < 1 in run 2 of 4 (alpha=1.5, '
                          'k_sw=1)')
    assert '2 of the 4 runs have invalid parameters' in err
    assert not (tmp_path / 'out').exists()  # nothing made either


@pytest.mark.parametrize(('grid', 'message'), [
    ('alpha=0', 'alpha = 0 must be > 0'),
    ('alpha=abc', "alpha = 'abc' is not a number"),
    ('q_diag[2]=-1', 'q_diag[2] = -1 must be >= 0'),
    ('safety.arm_angle_rad=0.6', 'must be < safety.fall_angle_rad'),
    ('initial.theta_rad=up', "initial.theta_rad = 'up' is not a finite number"),
    ('controller_type=pid', "controller_type = 'pid' is not one of ilqr, smc"),
])
def test_the_sweep_check_names_the_parameter_value_and_limit(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        grid: str, message: str) -> None:
    monkeypatch.setattr(sweep, 'Engine', _NoEngine)
    assert sweep.main(['--grid', grid, '--out', str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert message in err and 'the only run' in err, err


def test_check_spec_takes_what_run_one_takes(stabilization: Any) -> None:
    check_spec(RunSpec(Config(), stabilization, (('alpha', 0.5), ('q_diag[4]', 0.2),
                                                 ('initial.theta_rad', 0.1))))
    with pytest.raises(ConfigError, match='k_sw = 0 must be >= 0.001'):
        check_spec(RunSpec(Config(), stabilization, (('k_sw', 0),)))
    with pytest.raises(ConfigError, match=r'initial.x_m = nan is not a finite number'):
        check_spec(RunSpec(Config(), stabilization, (('initial.x_m', math.nan),)))
    row = engine_module.run_one(RunSpec(Config(), stabilization, (('initial.x_m', 'a'),),
                                        duration_s=SHORT))
    assert "initial.x_m = 'a' is not a finite number" in row['error']


def test_a_sweep_whose_runs_fail_exits_1_with_the_first_reason(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    zeros = [f'q_diag[{i}]=0' for i in range(5)]
    argv = [a for z in zeros for a in ('--grid', z)]
    code = sweep.main([*argv, '--controller', 'ilqr', '--duration', str(SHORT), '--workers',
                       '1', '--no-figures', '--out', str(tmp_path)])
    assert code == 1
    err = capsys.readouterr().err
    assert '1 of 1 runs failed; the first, run 1 (' in err and 'LQR design' in err
    assert (tmp_path / 'sweep.csv').is_file()


def test_output_folders_are_checked_before_the_work(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    a_file = tmp_path / 'a_file'
    a_file.write_text('x')
    with pytest.raises(ConfigError, match=r'^--out .*a_file is a file, not a folder$'):
        paths.check_output_folder(a_file, '--out')
    with pytest.raises(ConfigError, match=r'a_file/b/c: .*a_file is a file, not a folder$'):
        paths.check_output_folder(a_file / 'b' / 'c', '--out')
    paths.check_output_folder(tmp_path / 'new' / 'deeper', '--out')
    assert not (tmp_path / 'new').exists()
    made = paths.make_output_folder(tmp_path / 'new' / 'deeper', '--out')
    assert made.is_dir()
    monkeypatch.setattr(paths.os, 'access', lambda path, mode: False)
    with pytest.raises(ConfigError, match=r'cannot write in .* \(permission denied or a '
                                          r'read-only file system\)'):
        paths.check_output_folder(tmp_path / 'other', '--figures')


def test_output_files_are_checked_before_the_work(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match='--csv .* is a folder, not a file'):
        paths.check_output_file(tmp_path, '--csv')
    with pytest.raises(ConfigError, match=r'--csv .*: the folder .*missing does not exist'):
        paths.check_output_file(tmp_path / 'missing' / 'a.csv', '--csv')
    paths.check_output_file(tmp_path / 'a.csv', '--csv')


def test_calibrate_checks_both_folders_before_stage_1(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(calibrate, 'Engine', _NoEngine)
    (tmp_path / 'cfg').write_text('x')
    code = calibrate.main(['--out', str(tmp_path / 'out'), '--config-dir',
                           str(tmp_path / 'cfg')])
    assert code == 2
    assert '--config-dir' in capsys.readouterr().err
    assert not (tmp_path / 'out').exists()  # made only once both are known to be possible


def test_experiment_replaces_only_a_report_folder(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    report = tmp_path / 'report'
    (report / 'figures').mkdir(parents=True)
    (report / 'report.md').write_text('old')
    experiment.prepare_out(report)
    assert sorted(p.name for p in report.iterdir()) == ['bags']
    other = tmp_path / 'other'
    other.mkdir()
    (other / 'thesis.tex').write_text('keep me')
    with pytest.raises(ConfigError, match='holds files but no experiment report'):
        experiment.prepare_out(other)
    assert (other / 'thesis.tex').read_text() == 'keep me'
    (tmp_path / 'empty').mkdir()
    experiment.prepare_out(tmp_path / 'empty')
    monkeypatch.chdir(report / 'bags')
    with pytest.raises(ConfigError, match='holds the current folder'):
        experiment.prepare_out(report)
    assert (report / 'bags').is_dir()


def test_experiment_takes_only_a_ros_parameters_file(tmp_path: Path) -> None:
    plain = tmp_path / 'plain.yaml'
    plain.write_text('alpha: 0.5\n')
    with pytest.raises(ConfigError, match='must map node names to blocks with '
                                          'ros__parameters'):
        experiment.check_params(plain, False)
    experiment.check_params(ROOT / 'config' / 'cip_ros.yaml', True)


@pytest.mark.parametrize(('parse', 'text', 'message'), [
    (arguments.period, '-1', '-1 s must be finite, > 0 and at most 86400 s'),
    (arguments.period, '0', '0 s must be finite, > 0'),
    (arguments.period, 'nan', 'nan s must be finite'),
    (arguments.period, 'soon', "'soon' is not a number of seconds"),
    (arguments.seed, '-1', '-1 must be from 0 to 9223372036854775807'),
    (arguments.whole(1, 10), '11', '11 must be from 1 to 10'),
    (arguments.whole(1, 10), '1.5', "'1.5' is not a whole number"),
    (arguments.parameter('alpha'), '1.5', 'alpha = 1.5 must be < 1'),
    (arguments.parameter('alpha'), 'x', "'x' is not a number"),
    (arguments.finite, 'inf', 'inf is not a finite number'),
])
def test_numeric_options_are_refused_with_the_value_and_the_limit(
        parse: Any, text: str, message: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError) as caught:
        parse(text)
    assert message in str(caught.value)


@pytest.mark.parametrize(('data', 'message'), [
    (NOT_UTF8, r'is not UTF-8 text \(byte 0xff at offset 41\)$'),
    (b'a: 2020-13-45\n', 'is not valid YAML: month must be in 1..12$'),
    (b'[' * 5000, 'is not valid YAML'),
    (b'a: [1\n', 'is not valid YAML: .*line 2'),
    (b'a: \x00\n', 'is not valid YAML: unacceptable character'),
])
def test_read_yaml_names_the_file_and_the_problem(tmp_path: Path, data: bytes,
                                                  message: str) -> None:
    path = tmp_path / 'input.yaml'
    path.write_bytes(data)
    with pytest.raises(ConfigError, match=f'^parameters file {path} {message}'
                       if 'UTF-8' in message else message) as caught:
        read_yaml(path, 'parameters file')
    assert '\n' not in str(caught.value)


def test_read_yaml_refuses_folders_and_files_too_large(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ConfigError, match=f'^scenarios file {tmp_path} is a folder, not a '
                                          f'file$'):
        read_yaml(tmp_path, 'scenarios file')
    path = tmp_path / 'big.yaml'
    path.write_text('a: 1\n' * 100)
    monkeypatch.setattr(config_module, 'MAX_YAML_BYTES', 64)
    with pytest.raises(ConfigError, match='is larger than 0 MB'):
        read_yaml(path, 'configuration file')
    with pytest.raises(ConfigError, match='cannot read configuration file .*: No such file'):
        read_yaml(tmp_path / 'missing.yaml', 'configuration file')


def test_load_config_names_the_file_of_a_block_without_parameters(tmp_path: Path) -> None:
    path = tmp_path / 'p.yaml'
    path.write_text('/**:\n  ros__parameters: 5\n')
    with pytest.raises(ConfigError, match=f"^{path}: block '/\\*\\*' has no ros__parameters"):
        config_module.load_config(path)


@pytest.mark.parametrize(('text', 'message'), [
    ('stabilization: 5\n', 'stabilization must be a mapping with duration_s'),
    ('s:\n  duration_s: 1\n  initial_state: [0, 0, 0, 0]\n  disturbance: 5\n',
     's.disturbance must be a list of segments, not int'),
    ('s:\n  duration_s: -1\n  initial_state: [0, 0, 0, 0]\n', 's.duration_s = -1.0 must be'),
])
def test_scenario_files_of_the_wrong_shape_are_named(tmp_path: Path, text: str,
                                                     message: str) -> None:
    path = tmp_path / 'scenarios.yaml'
    path.write_text(text)
    with pytest.raises(ConfigError, match=f'^scenarios file {path}: {message}'):
        load_scenarios(path)
    assert get_scenario('stabilization').duration_s > 0


def test_check_value_says_what_an_empty_value_needs() -> None:
    with pytest.raises(ConfigError, match=r'^q_diag has no value \(empty, null or \[\]\); it '
                                          r'must be a list of 5 numbers$'):
        check_value(ALL_SPECS['q_diag'], None)
    with pytest.raises(ConfigError, match='^alpha has no value .*; it must be a number$'):
        check_value(ALL_SPECS['alpha'], None)


@pytest.mark.parametrize(('text', 'message'), [
    (b'rosbag2_bagfile_information:\n  relative_file_paths: a.mcap\n',
     'relative_file_paths must be a list, not str'),
    (b'rosbag2_bagfile_information:\n  topics_with_message_count: 5\n',
     'topics_with_message_count must be a list, not int'),
    (b'rosbag2_bagfile_information:\n  custom_data: [1]\n', 'custom_data must be a mapping'),
    (b'- 1\n', 'has no rosbag2_bagfile_information mapping'),
    (_garbage(), r'bag metadata .*metadata.yaml is not UTF-8 text \(byte 0xb8 at offset 0\)'),
])
def test_bag_metadata_of_the_wrong_shape_is_named(tmp_path: Path, text: bytes,
                                                  message: str) -> None:
    (tmp_path / 'metadata.yaml').write_bytes(text)
    with pytest.raises(BagError, match=message):
        read_bag_info(tmp_path)
