"""The shape of the package: seams, layering and size, checked so they stay.

- the top level of the package holds packages only;
- nothing under core/, sim/, device/, graph/, bags/, analysis/, studies/ imports rclpy
  (imported in a fresh interpreter: no module of them may pull it in), and none of them
  imports cip_ros.ros, cip_ros.nodes or cip_ros.tools: the layers above import them;
- ros/ (what adapts rclpy) never imports nodes/ or tools/;
- testing/ (the pytest plugin for other packages' tests) is the top layer: no other part
  of the package imports it, and loading the plugin (pytest does in every test run of an
  environment cip_ros is installed in) imports neither rclpy nor the analysis;
- nodes/ holds one file per node and the two composed graphs, nothing else;
- every executable's ``main`` is in tools/ or in its node's file;
- a node file adapts messages and timers to core objects: at most 300 lines;
- no function over about 60 lines, unless its docstring says why it is long.
"""

from __future__ import annotations

import ast
from pathlib import Path
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / 'cip_ros'
ROS_FREE = ('core', 'sim', 'device', 'graph', 'bags', 'analysis', 'studies')
MAX_NODE_LINES = 300
"""Logic that makes a node longer belongs in the ROS-free core."""
GRAPHS = ('sim_graph.py', 'rig_graph.py', '__init__.py')
MAX_FUNCTION_LINES = 60
LONG_REASON = 'Long because'
"""How a function's docstring says why it is longer than MAX_FUNCTION_LINES."""


def _modules(package: str) -> list[str]:
    names = ('.'.join(('cip_ros', *p.relative_to(PACKAGE).with_suffix('').parts))
             for p in (PACKAGE / package).rglob('*.py'))
    return sorted(n.removesuffix('.__init__') for n in names)


OFFLINE_TOOLS = ('cip_ros.tools.simulate', 'cip_ros.tools.reference')
"""Command-line programs that run without ROS."""


@pytest.mark.parametrize('package', [*ROS_FREE, 'tools'])
def test_ros_free_packages_import_no_rclpy(package: str) -> None:
    modules = list(OFFLINE_TOOLS) if package == 'tools' else _modules(package)
    code = ('import importlib, sys\n'
            f'for name in {modules!r}:\n'
            '    importlib.import_module(name)\n'
            'assert "rclpy" not in sys.modules, "rclpy imported"\n'
            'print(len(sys.modules))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert modules


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def _offenders(packages: tuple[str, ...], above: tuple[str, ...]) -> list[str]:
    return [f'{p.relative_to(ROOT)} imports {name}'
            for package in packages for p in (PACKAGE / package).rglob('*.py')
            for name in _imports(p) if name.startswith(above)]


def test_the_ros_free_packages_import_nothing_above_them() -> None:
    assert not _offenders(ROS_FREE, ('cip_ros.ros', 'cip_ros.nodes', 'cip_ros.tools',
                                     'rclpy')), 'a ROS-free package imports a layer above it'


def test_the_ros_adapters_import_no_node_and_no_tool() -> None:
    assert not _offenders(('ros',), ('cip_ros.nodes', 'cip_ros.tools'))


def test_nothing_in_the_package_imports_its_testing_helpers() -> None:
    others = tuple(p.name for p in PACKAGE.iterdir() if p.is_dir() and p.name != 'testing'
                   and (p / '__init__.py').is_file())
    assert not _offenders(others, ('cip_ros.testing',))


def test_the_pytest_plugin_loads_without_ros_and_analysis() -> None:
    code = ('import sys, cip_ros.testing.plugin\n'
            'heavy = sorted(n for n in sys.modules if n.split(".")[0] in ("rclpy", "numpy")\n'
            '               or n.startswith(("cip_ros.analysis", "cip_ros.testing.graph_run")))\n'
            'assert not heavy, heavy')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


def test_the_top_level_holds_packages_only() -> None:
    modules = sorted(p.name for p in PACKAGE.glob('*.py') if p.name != '__init__.py')
    assert modules == [], modules


def test_nodes_holds_the_nodes_and_the_composed_graphs_only() -> None:
    others = [p.name for p in (PACKAGE / 'nodes').glob('*.py')
              if p.name not in GRAPHS and not _defines_a_node(p)]
    assert others == [], others


def test_every_main_is_in_tools_or_in_its_nodes_file() -> None:
    from cip_ros.tools.programs import PROGRAMS
    places = {target.split(':')[0].rsplit('.', 1)[0] for target in PROGRAMS.values()}
    assert places == {'cip_ros.tools', 'cip_ros.nodes'}, places


def _defines_a_node(path: Path) -> bool:
    """Whether the file holds a node class (one with its ``NAME``)."""
    return any(isinstance(node, ast.ClassDef) and any(
        isinstance(item, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == 'NAME' for t in item.targets)
        for item in node.body) for node in ast.parse(path.read_text(encoding='utf-8')).body)


def test_node_files_stay_small() -> None:
    sizes = {p.name: len(p.read_text(encoding='utf-8').splitlines())
             for p in (PACKAGE / 'nodes').glob('*.py') if _defines_a_node(p)}
    assert len(sizes) >= 7, sizes
    assert not {n: s for n, s in sizes.items() if s > MAX_NODE_LINES}, sizes


def test_functions_are_short_or_say_why_not() -> None:
    long: list[str] = []
    for path in sorted(PACKAGE.rglob('*.py')):
        for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            length = (node.end_lineno or node.lineno) - node.lineno + 1
            if length > MAX_FUNCTION_LINES and LONG_REASON not in (ast.get_docstring(node) or ''):
                long.append(f'{path.relative_to(ROOT)}:{node.lineno} {node.name} ({length} lines)')
    assert not long, long


def test_every_test_module_has_its_tier() -> None:
    sys.path.insert(0, str(ROOT / 'test'))
    try:
        from conftest import tier_of
    finally:
        sys.path.pop(0)
    untiered = [p.relative_to(ROOT).as_posix() for p in sorted((ROOT / 'test').rglob('test_*.py'))
                if tier_of(p) is None]
    assert untiered == [], untiered
