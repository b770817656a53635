"""The shape of the package: seams, layering and size, checked so they stay.

- nothing under core/, sim/, device/, bags/, analysis/, graph/ imports rclpy (imported in
  a fresh interpreter: no module of them may pull it in);
- those packages never import cip_ros.nodes (the nodes import them, not the other way);
- a node file adapts messages and timers to core objects: about 250 lines at most;
- no function over about 60 lines, unless its docstring says why it is long.
"""

from __future__ import annotations

import ast
from pathlib import Path
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / 'cip_ros'
ROS_FREE = ('core', 'sim', 'device', 'bags', 'analysis', 'graph')
MAX_NODE_LINES = 300
"""About 250: logic that makes a node longer belongs in the ROS-free core."""
MAX_FUNCTION_LINES = 60
LONG_REASON = 'Long because'
"""How a function's docstring says why it is longer than MAX_FUNCTION_LINES."""


def _modules(package: str) -> list[str]:
    return sorted(f'cip_ros.{package}.{p.stem}' if p.stem != '__init__' else f'cip_ros.{package}'
                  for p in (PACKAGE / package).glob('*.py'))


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


def test_the_ros_free_packages_never_import_the_nodes() -> None:
    offenders = [f'{p.relative_to(ROOT)} imports {name}'
                 for package in ROS_FREE for p in (PACKAGE / package).glob('*.py')
                 for name in _imports(p) if name.startswith(('cip_ros.nodes', 'rclpy'))]
    assert not offenders, offenders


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
