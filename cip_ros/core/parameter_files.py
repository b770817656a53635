"""ROS 2 parameters files, read before rcl reads them (ROS-free).

A parameters file maps node names (``/cip/controller``, wildcards ``/**`` and ``/*``,
or namespaces nested as keys) to ``ros__parameters`` blocks. rcl parses the whole file at
``rclpy.init``, in time that grows faster than the file (tens of seconds for 200,000
keys), and hands every node every parameter of every block that matches it. So an
executable reads each file first, in one pass of PyYAML's composer, and hands rcl a copy
that keeps only what a cip_ros node of the graph reads:

- a parameter no cip_ros node declares (``keep`` says which are known) is left out and
  named, so that it can be reported once per process (:class:`UnknownParameters`);
- a block that matches no node of the graph (another namespace, a relative name such as
  ``controller:``, which rcl reads as ``/controller``, a typo) is left out and named;
- everything else is copied as written: scalars keep their text and quoting, so rcl
  types them as it would have typed the original (``1e-3`` is a double to rcl).

A file rcl would refuse, or that is not UTF-8 YAML of this shape, raises ConfigError
naming the file, the line and the problem.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
import re

import yaml

from cip_ros.core.config import read_text
from cip_ros.core.errors import ConfigError

PARAMETERS_KEY = 'ros__parameters'
_NAME_PART = re.compile(r'^(\*\*|\*|[A-Za-z0-9_]+)$')
_BOOLEANS = {'true', 'false', 'yes', 'no', 'on', 'off'}
_Loader = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


@dataclass(frozen=True)
class CheckedFile:
    """What :func:`check_parameter_file` found in one file.

    Attributes
    ----------
    path : Path
        The file as named on the command line.
    text : str
        The file with only what the graph's nodes read, for rcl.
    unknown : tuple of str
        Parameters that no cip_ros node declares, each once, in file order.
    unread_blocks : tuple of str
        Blocks (their keys as written) that match no node of the graph.
    """

    path: Path
    text: str
    unknown: tuple[str, ...]
    unread_blocks: tuple[str, ...]


def node_name_pattern(key: str) -> re.Pattern[str]:
    """The fully qualified node names a block key matches, as rcl matches them.

    ``/**`` stands for any number of namespace levels (none included), ``/*`` for one; a
    key without a leading slash is taken from the root namespace.
    """
    name = key if key.startswith('/') else f'/{key}'
    parts = []
    for token in re.split(r'(/\*\*|/\*)', name):
        if token == '/**':
            parts.append(r'(/\w+)*')
        elif token == '/*':
            parts.append(r'/\w+')
        else:
            parts.append(re.escape(token))
    return re.compile(''.join(parts))


def check_parameter_file(path: Path, node_names: Sequence[str],
                         keep: Callable[[str], bool]) -> CheckedFile:
    """Read a parameters file; keep what the nodes ``node_names`` read (see the module).

    Parameters
    ----------
    path : Path
    node_names : sequence of str
        Fully qualified names of the graph's nodes (``/cip/controller``...).
    keep : callable
        Whether a parameter (its flat, dotted name) is one a node declares.
    """
    text = read_text(path, 'parameters file')
    try:
        root = yaml.compose(text, Loader=_Loader)
    except yaml.YAMLError as err:  # one line: the parser's message spans several
        raise ConfigError(f'parameters file {path} is not valid YAML: '
                          f'{" ".join(str(err).split())}') from err
    if root is None:
        return CheckedFile(path, '{}\n', (), ())
    if not isinstance(root, yaml.MappingNode):
        raise ConfigError(f'parameters file {path} must map node names to blocks with '
                          f'{PARAMETERS_KEY}, not {_kind(root)}')
    checker = _Checker(path, node_names, keep)
    root.value = [(k, v) for k, v in root.value if checker.entry(k, v, [])]
    out = yaml.serialize(root, Dumper=getattr(yaml, 'CSafeDumper', yaml.SafeDumper)) \
        if root.value else '{}\n'
    return CheckedFile(path, out, tuple(checker.unknown), tuple(checker.unread))


class _Checker:
    def __init__(self, path: Path, node_names: Sequence[str],
                 keep: Callable[[str], bool]) -> None:
        self.path = path
        self.node_names = node_names
        self.keep = keep
        self.unknown: dict[str, None] = {}
        self.unread: list[str] = []

    def error(self, node: yaml.Node, problem: str) -> ConfigError:
        return ConfigError(f'parameters file {self.path}, line {node.start_mark.line + 1}: '
                           f'{problem}')

    def entry(self, key: yaml.Node, value: yaml.Node, outer: list[str]) -> bool:
        """Filter one node or namespace entry in place; whether anything of it is kept."""
        name = _scalar(key)
        if name == PARAMETERS_KEY:
            raise self.error(key, f'{PARAMETERS_KEY} needs a node name above it')
        parts = [p for p in name.split('/') if p]
        for part in parts:
            if not _NAME_PART.match(part):
                raise self.error(key, f'node name {name!r}: a name holds letters, digits '
                                      f'and "_" only (or the wildcards * and **)')
        if not isinstance(value, yaml.MappingNode):
            raise self.error(key, f'block {name!r} needs a {PARAMETERS_KEY} mapping, not '
                                  f'{_kind(value)}')
        path = [*outer, *parts]
        kept: list[tuple[yaml.Node, yaml.Node]] = []
        for inner_key, inner in value.value:
            if _scalar(inner_key) == PARAMETERS_KEY:
                written = name if not outer else '/' + '/'.join(path)
                if self.block(inner_key, inner, path, written):
                    kept.append((inner_key, inner))
            elif self.entry(inner_key, inner, path):
                kept.append((inner_key, inner))
        value.value = kept
        return bool(kept)

    def block(self, key: yaml.Node, params: yaml.Node, path: list[str], written: str) -> bool:
        """Filter a ros__parameters mapping in place; whether anything of it is kept."""
        full = '/' + '/'.join(path)
        if not isinstance(params, yaml.MappingNode):
            raise self.error(key, f'block {written!r} needs a {PARAMETERS_KEY} mapping of '
                                  f'names to values, not {_kind(params)}')
        pattern = node_name_pattern(full)
        if not any(pattern.fullmatch(n) for n in self.node_names):
            self.unread.append(written if written == full else f'{written} (read as {full})')
            return False
        params.value = self.parameters(params, '')
        return bool(params.value)

    def parameters(self, mapping: yaml.MappingNode, prefix: str
                   ) -> list[tuple[yaml.Node, yaml.Node]]:
        kept: list[tuple[yaml.Node, yaml.Node]] = []
        for key, value in mapping.value:
            name = f'{prefix}{_scalar(key)}'
            if isinstance(value, yaml.MappingNode):
                if self.keep(name):  # a mapping kept whole (qos_overrides.*)
                    kept.append((key, value))
                    continue
                value.value = self.parameters(value, f'{name}.')
                if value.value:
                    kept.append((key, value))
                continue
            if isinstance(value, yaml.SequenceNode):
                self.check_sequence(name, value)
            if self.keep(name):
                kept.append((key, value))
            else:
                self.unknown.setdefault(name)
        return kept

    def check_sequence(self, name: str, sequence: yaml.SequenceNode) -> None:
        kinds = set()
        for item in sequence.value:
            if not isinstance(item, yaml.ScalarNode):
                raise self.error(item, f'{name}: an array holds values, not {_kind(item)}')
            kinds.add(_rcl_kind(item))
        if len(kinds) > 1:
            raise self.error(sequence, f'{name} mixes {" and ".join(sorted(kinds))} items; '
                                       f'an array holds one type (write 1.0 for 1 in an array '
                                       f'of doubles)')


def _scalar(node: yaml.Node) -> str:
    if not isinstance(node, yaml.ScalarNode):
        raise ConfigError(f'line {node.start_mark.line + 1}: a key must be a name, not '
                          f'{_kind(node)}')
    return str(node.value)


def _kind(node: yaml.Node) -> str:
    if isinstance(node, yaml.MappingNode):
        return 'a mapping'
    if isinstance(node, yaml.SequenceNode):
        return 'a list'
    return f'the value {node.value!r}'


def _rcl_kind(node: yaml.ScalarNode) -> str:
    """The type rcl gives a scalar: quoted is a string; else bool, integer, double, string."""
    text = str(node.value)
    if node.style in ('"', "'"):
        return 'string'
    if text.lower() in _BOOLEANS:
        return 'bool'
    try:
        int(text, 0)
        return 'integer'
    except ValueError:
        pass
    try:
        float(text)
        return 'double'
    except ValueError:
        return 'string'


@dataclass
class UnknownParameters:
    """Reports parameters no cip_ros node declares: each once, the first ``limit`` named.

    One per process, so that a name given to every node of a composed graph (a global
    ``-p``, a ``/**`` block) is reported once, and a file of many unknown names costs a
    bounded number of lines.
    """

    limit: int = 20
    seen: set[str] | None = None
    untold: int = 0

    def report(self, names: Sequence[str], where: str,
               suggest: Callable[[str], str]) -> list[str]:
        """Lines for the names not reported before (``where``: who was given them)."""
        seen = self.seen = self.seen if self.seen is not None else set()
        lines = []
        new_untold = 0
        for name in names:
            if name in seen:
                continue
            seen.add(name)
            if len(seen) <= self.limit:
                lines.append(f'parameter {name!r} given to {where} is not a cip_ros parameter '
                             f'and is ignored{suggest(name)} (docs/parameters.md)')
            else:
                new_untold += 1
        if new_untold:
            self.untold += new_untold
            many = new_untold > 1
            lines.append(f'{new_untold} more parameter{"s" if many else ""} given to {where} '
                         f'{"are" if many else "is"} not cip_ros parameter{"s" if many else ""} '
                         f'and {"are" if many else "is"} ignored (only the first {self.limit} '
                         f'are named)')
        return lines
