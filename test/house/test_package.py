"""The package as a ROS 2 workspace sees it: package.xml, licence, installed files.

``rosdep install --from-paths src`` installs what package.xml names, so every module the
package imports needs a rosdep key there that installs it on Ubuntu 24.04 (noble, the
platform of Kilted). ``MODULE_KEYS`` records which key that is and where rosdistro defines
it; the keys were read from ros/rosdistro at commit 8468e88 (2026-08-22).
"""

from __future__ import annotations

import ast
from glob import glob
import hashlib
import importlib.metadata
import math
from pathlib import Path
import re
import subprocess
import sys
import xml.etree.ElementTree as ET

from catkin_pkg.changelog import get_changelog_from_path
from catkin_pkg.package import parse_package
import pytest
import yaml

from cip_ros.core.config import Config
from cip_ros.graph.topics import CART_JOINT, NAMESPACE, PENDULUM_JOINT

ROOT = Path(__file__).resolve().parents[2]
PACKAGE_XML = ET.parse(ROOT / 'package.xml').getroot()

KILTED = 'kilted/distribution.yaml'
PYTHON_YAML = 'rosdep/python.yaml'
ROS_PACKAGES = (
    'rclpy', 'builtin_interfaces', 'std_msgs', 'sensor_msgs', 'geometry_msgs',
    'diagnostic_msgs', 'std_srvs', 'rosgraph_msgs', 'rcl_interfaces', 'lifecycle_msgs',
    'ament_index_python', 'launch', 'launch_ros')
"""Modules that are ROS packages of Kilted: each is its own key (kilted/distribution.yaml)."""

MODULE_KEYS: dict[str, tuple[str, str]] = {
    **{name: (name, KILTED) for name in ROS_PACKAGES},
    # module: (rosdep key, file of rosdistro); on noble the key installs
    'numpy': ('python3-numpy', PYTHON_YAML),  # apt python3-numpy
    'scipy': ('python3-scipy', PYTHON_YAML),  # apt python3-scipy
    'yaml': ('python3-yaml', PYTHON_YAML),  # apt python3-yaml
    'matplotlib': ('python3-matplotlib', PYTHON_YAML),  # apt python3-matplotlib
    'serial': ('python3-serial', PYTHON_YAML),  # apt python3-serial (pyserial)
    'control': ('python-control-pip', PYTHON_YAML),  # pip control
    'rosbags': ('python3-rosbags-pip', PYTHON_YAML),  # pip rosbags
    'mcap_ros2': ('mcap-ros2-support', PYTHON_YAML),  # pip mcap-ros2-support
    'cobs': ('python-cobs-pip', PYTHON_YAML),  # pip cobs
    'crcmod': ('python3-crcmod', PYTHON_YAML),  # apt python3-crcmod (the tests' CRC)
    'pytest': ('python3-pytest', PYTHON_YAML),  # apt python3-pytest (cip_ros.testing's plugin)
    # No key of their own; installed as requirements of the distribution named in REQUIRED_BY.
    'mcap': ('mcap-ros2-support', PYTHON_YAML),
    'zstandard': ('mcap-ros2-support', PYTHON_YAML),  # through mcap
    'backports': ('python3-rosbags-pip', PYTHON_YAML),  # backports.zstd, below Python 3.14
}

REQUIRED_BY = {'mcap': ('mcap-ros2-support', 'mcap'),
               'zstandard': ('mcap', 'zstandard'),
               'backports': ('rosbags', 'backports.zstd')}
"""Module: (distribution with a key, its requirement that provides the module)."""

WITHOUT_KEY = {
    'dask': 'PyPI dask has no rosdep key (Ubuntu has python3-dask, unkeyed); keyed: '
            'python3-joblib, python-pathos-pip, or concurrent.futures',
    'distributed': 'PyPI distributed has no rosdep key (Ubuntu has python3-distributed, '
                   'unkeyed)',
}
"""Imported modules that no rosdep key installs: rosdep cannot bring them."""

LATER_STDLIB = {'compression': (3, 14)}
"""Standard-library modules newer than this interpreter, imported behind a version check."""

FILE_KEYS = {
    'robot_state_publisher': 'urdf/cip_ros.urdf',
    'rviz2': 'rviz/cip_ros.rviz',
    'diagnostic_aggregator': 'config/diagnostic_analyzers.yaml',
}
"""Exec dependencies that read an installed file rather than being imported."""

KEY_USERS_BY_IMPORT = {'lifecycle_msgs': ('lifecycle_msgs', 'rclpy.lifecycle')}
"""Keys that an import of any of these (dotted) modules uses."""

AWAITING_USER: dict[str, str] = {}
"""Exec dependencies declared for a node that is not in the tree yet (key: what for)."""

TEST_KEYS = {
    'launch_testing': ('test/examples/test_launch_own_controller.py',
                       "'launch_testing', reason="),
    'python3-pytest-timeout': ('pytest.ini', 'timeout ='),
    'python3-crcmod': ('test/device/test_codec.py', 'import crcmod'),
    'python3-ruff-pip': ('test/house/test_lint.py', "'ruff'"),
    'python3-mypy': ('test/house/test_lint.py', "'mypy'"),
    'python3-types-pyyaml': ('mypy.ini', 'strict = True'),
    'python3-colcon-common-extensions': ('test/nodes/test_processes.py', "'colcon', 'build'"),
    'ament_package': ('package.xml', '<build_type>ament_python</build_type>'),
    'python3-catkin-pkg-modules': ('test/house/test_package.py', 'from catkin_pkg'),
}
"""Test dependencies (rosdep/python.yaml; ament_package and launch_testing in
kilted/distribution.yaml) and the file and text that show the suite uses each: mypy
--strict needs the yaml stubs, colcon-ros builds ament_python packages with ament_package.
pytest is an exec dependency: the plugin of cip_ros.testing imports it."""

ANALYZED_NODES = {
    'encoder_driver': 'Loop', 'state_estimator': 'Loop', 'controller': 'Loop',
    'stepper_driver': 'Loop', 'rig_bridge': 'Hardware', 'plant_sim': 'Hardware',
    'recorder': 'Recording'}


def _depends(tag: str) -> list[str]:
    return [e.text.strip() for e in PACKAGE_XML.findall(tag) if e.text]


def _imports(paths: list[Path]) -> dict[str, set[str]]:
    """Absolute imports (dotted names, every level) of the files: name -> files."""
    found: dict[str, set[str]] = {}
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                parts = name.split('.')
                for i in range(1, len(parts) + 1):
                    found.setdefault('.'.join(parts[:i]), set()).add(
                        str(path.relative_to(ROOT)))
    return found


def _third_party(imports: dict[str, set[str]], local: set[str]) -> dict[str, set[str]]:
    def is_stdlib(name: str) -> bool:
        return (name in sys.stdlib_module_names or
                (name in LATER_STDLIB and sys.version_info < LATER_STDLIB[name]))
    return {name: files for name, files in imports.items()
            if '.' not in name and not is_stdlib(name) and name not in local}


PACKAGE_FILES = sorted((ROOT / 'cip_ros').rglob('*.py')) + sorted(
    (ROOT / 'launch').glob('*.launch.py'))
PACKAGE_IMPORTS = _imports(PACKAGE_FILES)
THIRD_PARTY = _third_party(PACKAGE_IMPORTS, {'cip_ros'})
TEST_FILES = sorted((ROOT / 'test').rglob('*.py'))
TEST_THIRD_PARTY = _third_party(_imports(TEST_FILES),
                                {'cip_ros', *(p.stem for p in TEST_FILES)})


def _setup_call() -> ast.Call:
    tree = ast.parse((ROOT / 'setup.py').read_text())
    return next(n for n in ast.walk(tree) if isinstance(n, ast.Call)
                and isinstance(n.func, ast.Name) and n.func.id == 'setup')


def _setup_keyword(name: str) -> ast.expr:
    return next(k.value for k in _setup_call().keywords if k.arg == name)


def _setup_constant(name: str) -> str:
    tree = ast.parse((ROOT / 'setup.py').read_text())
    value = _setup_keyword(name)
    if isinstance(value, ast.Name):  # a module-level constant such as PACKAGE
        value = next(n.value for n in tree.body if isinstance(n, ast.Assign)
                     and any(isinstance(t, ast.Name) and t.id == value.id for t in n.targets))
    assert isinstance(value, ast.Constant), f'setup({name}=...) is not a constant'
    return str(value.value)


def _data_files() -> list[tuple[str, list[str]]]:
    """setup.py's data_files, its globs evaluated in the source tree."""
    expr = ast.Expression(_setup_keyword('data_files'))

    def in_root(pattern: str) -> list[str]:
        return sorted(str(Path(p).relative_to(ROOT)) for p in glob(str(ROOT / pattern)))
    code = compile(expr, 'setup.py', 'eval')
    value = eval(code, {'__builtins__': {}, 'glob': in_root,
                        'PACKAGE': _setup_constant('name')})
    return [(target, list(files)) for target, files in value]


def _installed(path: str) -> str | None:
    """The install prefix-relative folder setup.py puts a source file into."""
    for target, files in _data_files():
        if path in files:
            return target
    return None


# Dependencies: package.xml against the imports.

@pytest.mark.parametrize('module', sorted(THIRD_PARTY))
def test_every_import_of_the_package_has_its_key_in_package_xml(module: str) -> None:
    if module in WITHOUT_KEY:
        pytest.xfail(f'{module} ({", ".join(sorted(THIRD_PARTY[module]))}): '
                     f'{WITHOUT_KEY[module]}')
    assert module in MODULE_KEYS, (
        f'{module}, imported by {sorted(THIRD_PARTY[module])}, is not in MODULE_KEYS: '
        'find the rosdep key that installs it in rosdistro (rosdep/python.yaml, '
        'rosdep/base.yaml, kilted/distribution.yaml)')
    key, _ = MODULE_KEYS[module]
    assert key in _depends('exec_depend'), f'{module} needs <exec_depend>{key}</exec_depend>'


@pytest.mark.parametrize('module', sorted(REQUIRED_BY))
def test_a_module_without_its_own_key_comes_with_a_keyed_distribution(module: str) -> None:
    distribution, requirement = REQUIRED_BY[module]
    try:
        importlib.metadata.distribution(requirement)
    except importlib.metadata.PackageNotFoundError:
        pytest.skip(f'{requirement} is not installed here')
    names = {re.split(r'[\s;<>=!~\[(]', r, maxsplit=1)[0].lower().replace('_', '-')
             for r in importlib.metadata.requires(distribution) or []}
    assert requirement.lower().replace('_', '-') in names, (
        f'{distribution} no longer requires {requirement}: {module} needs a key of its own')


def test_every_import_of_the_tests_has_a_key_in_package_xml() -> None:
    declared = set(_depends('exec_depend')) | set(_depends('test_depend'))
    test_keys = {'catkin_pkg': 'python3-catkin-pkg-modules', 'launch_testing': 'launch_testing'}
    missing = {}
    for module, files in TEST_THIRD_PARTY.items():
        key = test_keys.get(module) or MODULE_KEYS.get(module, ('', ''))[0]
        if key not in declared:
            missing[module] = sorted(files)
    assert not set(missing) - set(WITHOUT_KEY), missing
    if missing:
        pytest.xfail(f'without a rosdep key: {missing}')


def test_every_exec_depend_is_used() -> None:
    unused = []
    for key in _depends('exec_depend'):
        modules = {m for m, (k, _) in MODULE_KEYS.items() if k == key}
        users = set(KEY_USERS_BY_IMPORT.get(key, ())) | modules
        if users & set(PACKAGE_IMPORTS):
            assert key not in AWAITING_USER, f'{key} is used now: drop it from AWAITING_USER'
            continue
        if key in FILE_KEYS:
            path = FILE_KEYS[key]
            assert (ROOT / path).is_file(), path
            assert _installed(path) is not None, f'setup.py does not install {path}'
            continue
        if key not in AWAITING_USER:
            unused.append(key)
    assert not unused, f'exec_depends that nothing uses: {unused}'


def test_the_keys_awaiting_a_user_are_declared() -> None:
    assert set(AWAITING_USER) <= set(_depends('exec_depend'))


def test_every_test_depend_is_known_and_used() -> None:
    assert sorted(_depends('test_depend')) == sorted(TEST_KEYS)
    for key, (path, text) in TEST_KEYS.items():
        assert text in (ROOT / path).read_text(), f'{key}: {path} no longer has {text!r}'


def test_package_xml_declares_nothing_outside_the_tables() -> None:
    known = {k for k, _ in MODULE_KEYS.values()} | set(FILE_KEYS)
    assert set(_depends('exec_depend')) <= known
    assert not _depends('depend') and not _depends('build_depend')


def test_a_ros_install_needs_no_ros_wheels_from_requirements_ros() -> None:
    """requirements-ros.txt: only non-ROS packages, each pinned as in requirements.txt."""
    def pins(name: str) -> dict[str, str]:
        lines = (ROOT / name).read_text().splitlines()
        return dict(line.split('==', 1) for line in (s.split('#')[0].strip() for s in lines)
                    if line)
    ros_only = pins('requirements-ros.txt')
    venv = pins('requirements.txt')
    assert ros_only, 'requirements-ros.txt lists nothing'
    for name, version in ros_only.items():
        assert not name.startswith('ros-'), name
        assert venv.get(name) == version, f'{name}=={version} differs from requirements.txt'


# Metadata: package.xml, setup.py, LICENSE, CHANGELOG.rst.

def test_package_xml_is_format_3_with_the_setup_py_metadata() -> None:
    assert PACKAGE_XML.tag == 'package' and PACKAGE_XML.get('format') == '3'
    assert PACKAGE_XML.findtext('name') == _setup_constant('name') == 'cip_ros'
    version = PACKAGE_XML.findtext('version')
    assert version == _setup_constant('version')
    assert re.fullmatch(r'\d+\.\d+\.\d+', version or ''), version
    assert (PACKAGE_XML.findtext('description') or '').strip()
    maintainer = PACKAGE_XML.find('maintainer')
    assert maintainer is not None and maintainer.get('email') and maintainer.text
    assert maintainer.get('email') == _setup_constant('maintainer_email')
    assert PACKAGE_XML.findtext('export/build_type') == 'ament_python'
    assert (ROOT / 'resource' / 'cip_ros').is_file()
    assert _installed('resource/cip_ros') == 'share/ament_index/resource_index/packages'
    assert _installed('package.xml') == 'share/cip_ros'


def test_catkin_pkg_parses_package_xml_without_warnings() -> None:
    """catkin_pkg is the parser rosdep, bloom and colcon-ros read package.xml with."""
    warnings: list[str] = []
    package = parse_package(str(ROOT), warnings=warnings)
    assert not warnings
    assert package.package_format == 3
    assert [str(lic) for lic in package.licenses] == ['Apache-2.0']


APACHE_2_MD5 = '3b83ef96387f14655fc854ddc3c6bd57'
"""MD5 of the Apache License 2.0 text as the Apache Software Foundation publishes it."""


def test_the_licence_agrees_in_package_xml_setup_py_and_license() -> None:
    assert _depends('license') == ['Apache-2.0']
    assert _setup_constant('license') == 'Apache-2.0'
    text = (ROOT / 'LICENSE').read_bytes()
    assert hashlib.md5(text).hexdigest() == APACHE_2_MD5


def test_the_changelog_has_the_package_version() -> None:
    changelog = get_changelog_from_path(str(ROOT / 'CHANGELOG.rst'), 'cip_ros')
    assert changelog is not None
    versions = [version for version, _, _ in changelog.foreach_version()]
    assert versions[0] == PACKAGE_XML.findtext('version')


# Installed files.

@pytest.mark.parametrize('path, folder', [
    ('urdf/cip_ros.urdf', 'share/cip_ros/urdf'),
    ('rviz/cip_ros.rviz', 'share/cip_ros/rviz'),
    ('config/diagnostic_analyzers.yaml', 'share/cip_ros/config'),
    ('launch/cip_ros.launch.py', 'share/cip_ros/launch')])
def test_setup_py_installs_the_file(path: str, folder: str) -> None:
    assert (ROOT / path).is_file()
    assert _installed(path) == folder


# URDF.

URDF = ET.parse(ROOT / 'urdf' / 'cip_ros.urdf').getroot()


def _element(parent: ET.Element, path: str) -> ET.Element:
    found = parent.find(path)
    assert found is not None, f'no {path} in <{parent.tag} name="{parent.get("name")}">'
    return found


def _get(parent: ET.Element, path: str, attribute: str) -> str:
    value = _element(parent, path).get(attribute)
    assert value is not None, f'{path} has no {attribute}'
    return value


def _floats(parent: ET.Element, path: str, attribute: str) -> list[float]:
    return [float(v) for v in _get(parent, path, attribute).split()]


def _named(tag: str, name: str) -> ET.Element:
    found = [e for e in URDF.findall(tag) if e.get('name') == name]
    assert len(found) == 1, f'{len(found)} <{tag} name="{name}">'
    return found[0]


def test_urdf_joints_are_the_joint_state_names() -> None:
    assert {j.get('name') for j in URDF.findall('joint')} == {CART_JOINT, PENDULUM_JOINT}
    assert {k.get('name') for k in URDF.findall('link')} == {'rail', 'cart', 'pendulum'}
    cart, pendulum = _named('joint', CART_JOINT), _named('joint', PENDULUM_JOINT)
    assert cart.get('type') == 'prismatic'
    assert (_get(cart, 'parent', 'link'), _get(cart, 'child', 'link')) == ('rail', 'cart')
    assert _floats(cart, 'axis', 'xyz') == [1.0, 0.0, 0.0]
    limits = (float(_get(cart, 'limit', 'lower')), float(_get(cart, 'limit', 'upper')))
    end_stop = Config().safety.end_stop_m
    assert limits == (-end_stop, end_stop)
    assert pendulum.get('type') == 'revolute'
    assert (_get(pendulum, 'parent', 'link'), _get(pendulum, 'child', 'link')) == (
        'cart', 'pendulum')
    for joint in (cart, pendulum):  # URDF requires both on a prismatic or revolute joint
        _get(joint, 'limit', 'effort')
        _get(joint, 'limit', 'velocity')


def _rotate(axis: list[float], angle: float, v: list[float]) -> list[float]:
    """Rodrigues' rotation of v about a unit axis."""
    k = axis
    c, s = math.cos(angle), math.sin(angle)
    cross = [k[1] * v[2] - k[2] * v[1], k[2] * v[0] - k[0] * v[2], k[0] * v[1] - k[1] * v[0]]
    dot = sum(a * b for a, b in zip(k, v, strict=True))
    return [v[i] * c + cross[i] * s + k[i] * dot * (1 - c) for i in range(3)]


def test_a_positive_pendulum_angle_tilts_the_tip_towards_plus_x() -> None:
    axis = _floats(_named('joint', PENDULUM_JOINT), 'axis', 'xyz')
    pendulum = _named('link', 'pendulum')
    length = float(_get(pendulum, 'visual/geometry/cylinder', 'length'))
    centre = _floats(pendulum, 'visual/origin', 'xyz')
    tip = [centre[0], centre[1], centre[2] + length / 2]
    assert tip == pytest.approx([0.0, 0.0, 2 * Config().model.half_length_m])  # upright at 0
    theta = 0.1
    moved = _rotate(axis, theta, tip)
    assert moved == pytest.approx([tip[2] * math.sin(theta), 0.0, tip[2] * math.cos(theta)])


def test_urdf_masses_and_inertias_are_the_model_s() -> None:
    model = Config().model
    pendulum = _named('link', 'pendulum')
    assert float(_get(pendulum, 'inertial/mass', 'value')) == model.pendulum_mass_kg
    assert _floats(pendulum, 'inertial/origin', 'xyz') == [0.0, 0.0, model.half_length_m]
    rod = model.pendulum_mass_kg * (2 * model.half_length_m)**2 / 12  # uniform rod, centre
    iyy = float(_get(pendulum, 'inertial/inertia', 'iyy'))
    assert iyy == pytest.approx(rod, rel=1e-5)
    assert iyy == pytest.approx(model.inertia_kg_m2, rel=1e-5)
    cart = _named('link', 'cart')
    mass = float(_get(cart, 'inertial/mass', 'value'))
    assert mass == model.cart_mass_kg
    a, b, c = _floats(cart, 'collision/geometry/box', 'size')
    box = {'ixx': mass * (b * b + c * c) / 12, 'iyy': mass * (a * a + c * c) / 12,
           'izz': mass * (a * a + b * b) / 12}
    for axis, value in box.items():
        assert float(_get(cart, 'inertial/inertia', axis)) == pytest.approx(value, rel=1e-5)
    # KDL (robot_state_publisher) ignores, with a warning, an inertia on the root link.
    assert _named('link', 'rail').find('inertial') is None


# RViz.

def test_rviz_config_shows_the_robot_model_in_the_rail_frame() -> None:
    config = yaml.safe_load((ROOT / 'rviz' / 'cip_ros.rviz').read_text())
    manager = config['Visualization Manager']
    assert manager['Global Options']['Fixed Frame'] == 'rail'
    assert 'rail' in {k.get('name') for k in URDF.findall('link')}
    displays = {d['Class']: d for d in manager['Displays']}
    model = displays['rviz_default_plugins/RobotModel']
    assert model['Description Source'] == 'Topic'
    assert model['Description Topic']['Value'] == f'{NAMESPACE}/robot_description'
    # robot_state_publisher publishes the description transient local, once.
    assert model['Description Topic']['Durability Policy'] == 'Transient Local'
    assert 'rviz_default_plugins/TF' in displays
    classes = [d['Class'] for d in manager['Displays']] + [p['Class'] for p in config['Panels']]
    assert all(c.startswith(('rviz_default_plugins/', 'rviz_common/')) for c in classes)


# Diagnostics.

def _analyzers() -> dict[str, dict[str, object]]:
    config = yaml.safe_load((ROOT / 'config' / 'diagnostic_analyzers.yaml').read_text())
    params = config['analyzers']['ros__parameters']
    return {name: value for name, value in params.items() if isinstance(value, dict)}


def _matches(analyzer: dict[str, object], status: str) -> bool:
    """diagnostic_aggregator's GenericAnalyzer::match for the keys it supports."""
    def strings(key: str) -> list[str]:
        value = analyzer.get(key, [])
        return [value] if isinstance(value, str) else list(value)
    return (any(re.fullmatch(r, status) for r in strings('regex'))
            or status in strings('expected') or status in strings('name')
            or any(status.startswith(s) for s in strings('startswith'))
            or any(s in status for s in strings('contains')))


def test_analyzers_are_generic_analyzers_with_a_path() -> None:
    analyzers = _analyzers()
    assert analyzers
    for name, analyzer in analyzers.items():
        assert analyzer['type'] == 'diagnostic_aggregator/GenericAnalyzer', name
        assert analyzer.get('path'), name


@pytest.mark.parametrize('node', sorted(ANALYZED_NODES))
def test_each_node_s_status_is_matched_by_exactly_one_analyzer(node: str) -> None:
    status = f'{node}: task'  # diagnostic_updater's "<node>: <task>"
    matched = [a['path'] for a in _analyzers().values() if _matches(a, status)]
    assert matched == [ANALYZED_NODES[node]]


def test_a_node_name_that_only_begins_like_an_analyzed_one_is_not_matched() -> None:
    assert not any(_matches(a, 'controller_monitor: task') for a in _analyzers().values())


def test_analyzer_file_is_a_parameter_file_of_the_aggregator_node() -> None:
    config = yaml.safe_load((ROOT / 'config' / 'diagnostic_analyzers.yaml').read_text())
    # aggregator_node is a node named "analyzers" in the root namespace.
    assert list(config) == ['analyzers']
    assert list(config['analyzers']) == ['ros__parameters']


# The release path: what the loop nodes need, and a missing dependency's message.

LOOP_NODE_MODULES = ('cip_ros.nodes.plant_sim', 'cip_ros.nodes.encoder_driver',
                     'cip_ros.nodes.state_estimator', 'cip_ros.nodes.controller',
                     'cip_ros.nodes.stepper_driver', 'cip_ros.nodes.rig_bridge',
                     'cip_ros.nodes.sim_graph', 'cip_ros.nodes.rig_graph')
ANALYSIS_ONLY = ('rosbags', 'mcap', 'mcap_ros2', 'dask', 'distributed', 'crcmod')
"""Packages the loop nodes never import (recording, analysis, studies, tests). matplotlib
is not one: python-control imports it (control/timeplot.py), so the controller does."""


def test_the_loop_nodes_import_no_analysis_package() -> None:
    code = ('import importlib, sys\n'
            f'for name in {LOOP_NODE_MODULES!r}:\n'
            '    importlib.import_module(name)\n'
            f'print(sorted(m for m in {ANALYSIS_ONLY!r} if m in sys.modules))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == '[]', out.stdout


def test_a_missing_dependency_is_one_line_naming_the_package_and_its_key() -> None:
    code = ("import sys\nsys.modules['rosbags'] = None\n"
            "from cip_ros.tools.programs import program\nsys.exit(program('analyze')())")
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 1 and 'Traceback' not in out.stderr, out.stderr
    assert out.stderr.strip().splitlines() == [
        '[FATAL] analyze needs the Python package rosbags, which is not installed: rosdep '
        'install --from-paths src (key python3-rosbags-pip), or pip install rosbags']
