"""An executable's command line: its ROS arguments, namespace and parameter files.

The ``--ros-args`` part of a command line as rcl reads it; the namespace ``/cip`` given
to a process's nodes unless ``-r __ns:=...`` says otherwise; and the parameter files,
checked and handed to rcl as copies with only what the graph's nodes read
(cip_ros.core.parameter_files): a file rcl would refuse, or one of 200,000 unknown keys,
is one line or a few, not a traceback or minutes of start-up.
"""

from __future__ import annotations

from collections.abc import Sequence
import contextlib
import os
from pathlib import Path
import tempfile

from cip_ros.core.config import NODES, suggestion
from cip_ros.core.errors import ConfigError
from cip_ros.core.parameter_files import check_parameter_file
from cip_ros.graph.topics import NAMESPACE
from cip_ros.ros.parameters import is_cip_parameter, UNKNOWN_PARAMETERS

DEFAULT_NAMESPACE = NAMESPACE
PARAMETER_FILES: list[tuple[str, str]] = []
"""This process's parameter files, (name, what of it the graph's nodes read), in order:
the recorder writes them into its bag's run description."""


def ros_arguments(args: Sequence[str]) -> list[str]:
    """The ``--ros-args`` part of a command line (without the markers)."""
    out: list[str] = []
    inside = False
    for arg in args:
        if arg == '--ros-args':
            inside = True
        elif arg == '--':
            inside = False
        elif inside:
            out.append(arg)
    return out


def namespace_of(args: Sequence[str], default: str = DEFAULT_NAMESPACE) -> str:
    """The namespace ``-r __ns:=...`` gives the process's nodes (the last one wins)."""
    namespace = default
    for arg in ros_arguments(args):
        if arg.startswith('__ns:='):
            namespace = arg.split(':=', 1)[1]
    return '/' + namespace.strip('/') if namespace.strip('/') else ''


def with_default_namespace(args: Sequence[str], namespace: str = DEFAULT_NAMESPACE) -> list[str]:
    """``args`` with ``-r __ns:=namespace``, unless they remap the namespace already.

    It goes before the first ``--ros-args``, so that an option the user left without its
    value at the end of the line stays last.
    """
    ros = ros_arguments(args)
    if any(a.startswith('__ns:=') or ':__ns:=' in a for a in ros):
        return list(args)
    first = args.index('--ros-args') if '--ros-args' in args else len(args)
    return [*args[:first], '--ros-args', '-r', f'__ns:={namespace}', '--', *args[first:]]


def parameter_file_indices(args: Sequence[str]) -> list[int]:
    """Indices in ``args`` of the files that follow ``--params-file`` in its ROS part.

    ConfigError when one is missing (the end of the line, or another option).
    """
    indices = []
    inside = False
    for i, arg in enumerate(args):
        if arg == '--ros-args':
            inside = True
        elif arg == '--':
            inside = False
        elif inside and arg == '--params-file':
            following = args[i + 1] if i + 1 < len(args) else None
            if following is None or following.startswith('-'):
                raise ConfigError('--params-file needs the path of a parameters file after '
                                  'it' + (f', not {following!r}' if following else ''))
            indices.append(i + 1)
    return indices


class CheckedParameterFiles:
    """A command line whose parameter files are checked, with copies for rcl.

    Each file is read once (:func:`cip_ros.core.parameter_files.check_parameter_file`)
    against the cip_ros nodes of the process's namespace; in :attr:`argv` it is replaced
    by a temporary copy with only what those nodes read, removed by :meth:`remove` once
    rcl has read it. :attr:`warnings` names the unread blocks, and the unknown
    parameters once for the whole process.
    """

    def __init__(self, args: Sequence[str]) -> None:
        self.argv = list(args)
        self.warnings: list[str] = []
        self.copies: dict[str, str] = {}
        namespace = namespace_of(args)
        node_names = [f'{namespace}/{n}' for n in NODES]
        try:
            for i in parameter_file_indices(args):
                name = args[i]
                checked = check_parameter_file(Path(name), node_names, is_cip_parameter)
                self.warnings.extend(
                    f'parameters file {name}: block {block!r} names no cip_ros node of '
                    f'namespace {namespace or "/"} ({", ".join(NODES)}); its parameters are '
                    f'ignored' for block in checked.unread_blocks)
                self.warnings.extend(f'parameters file {name}: {line}' for line in
                                     UNKNOWN_PARAMETERS.report(checked.unknown, 'the graph',
                                                               suggestion))
                PARAMETER_FILES.append((name, checked.text))
                handle, copy = tempfile.mkstemp(prefix='cip_ros_params_', suffix='.yaml')
                with os.fdopen(handle, 'w') as out:
                    out.write(checked.text)
                self.copies[copy] = name
                self.argv[i] = copy
        except BaseException:
            self.remove()
            raise

    def original_names(self, text: str) -> str:
        """``text`` (an error of rcl) with each copy's path replaced by its file's."""
        for copy, name in self.copies.items():
            text = text.replace(copy, name)
        return text

    def remove(self) -> None:
        """Remove the copies."""
        for copy in self.copies:
            with contextlib.suppress(OSError):
                os.unlink(copy)


HELP_FLAGS = ('-h', '--help')


def take_flag(argv: list[str], flag: str) -> bool:
    """Whether ``flag`` stands before ``--ros-args`` in ``argv``; it is removed from there."""
    ros_start = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    if flag not in argv[:ros_start]:
        return False
    argv.remove(flag)
    return True


def help_requested(argv: list[str], usage: str) -> bool:
    """Print ``usage`` and say so when ``-h`` or ``--help`` stands before ``--ros-args``.

    A composed graph's own flags come before ``--ros-args``; rcl ignores what it does not
    know there, so without this a request for help would start the graph.
    """
    ros_start = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    if not any(a in HELP_FLAGS for a in argv[1:ros_start]):
        return False
    print(usage.rstrip())
    return True
