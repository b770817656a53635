"""What ran, read from the running nodes: the run description a recorder writes in its bag.

The recorder asks each node of ``RUN_DESCRIPTION`` (cip_ros.graph.description) for its
parameters through the node's parameter services, so a bag says what ran whoever started
the recorder (the launch file, ``sim_graph --record``, a recorder of its own). Nodes that do
not answer within ``DESCRIBE_S`` are named in ``described_missing``. The process's
parameter files (what of them the nodes read) and the package's version come along.
"""

from __future__ import annotations

from collections.abc import Callable
import functools
import importlib.metadata
import json
import time
from typing import Any

from rcl_interfaces.msg import ParameterType
from rclpy.node import Node
from rclpy.parameter_client import AsyncParameterClient
from rclpy.task import Future

from cip_ros.graph.description import RUN_DESCRIPTION

DESCRIBE_S = 10.0
"""How long the recorder asks for the nodes' parameters before it names the silent ones."""
Values = dict[str, str | int | float | bool | None]


def package_version() -> str:
    """The installed cip_ros version ('unknown' outside an install)."""
    try:
        return importlib.metadata.version('cip_ros')
    except importlib.metadata.PackageNotFoundError:
        return 'unknown'


def _plain(value: Any) -> str | int | float | bool | None:
    """A parameter value as bag metadata holds it (an array as JSON text)."""
    if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
        return json.dumps([float(v) if isinstance(v, float) else v for v in list(value)])
    return value if value is None or isinstance(value, (str, int, float, bool)) else str(value)


_FIELDS = {ParameterType.PARAMETER_BOOL: 'bool_value',
           ParameterType.PARAMETER_INTEGER: 'integer_value',
           ParameterType.PARAMETER_DOUBLE: 'double_value',
           ParameterType.PARAMETER_STRING: 'string_value',
           ParameterType.PARAMETER_DOUBLE_ARRAY: 'double_array_value'}


class RunDescriber:
    """Asks the graph's nodes for the run description; hands each answer to ``found``."""

    def __init__(self, node: Node, found: Callable[[Values], None]) -> None:
        self._node = node
        self._found = found
        namespace = node.get_namespace().rstrip('/')
        self._clients = {name: AsyncParameterClient(node, f'{namespace}/{name}')
                         for name in RUN_DESCRIPTION}
        self._asked: set[str] = set()
        self._answered: set[str] = set()
        self._deadline = time.monotonic() + DESCRIBE_S
        self._timer = node.create_timer(0.1, self._ask)

    def _ask(self) -> None:
        namespace = self._node.get_namespace()
        present = {n for n, ns in self._node.get_node_names_and_namespaces()
                   if ns == namespace and n in self._clients}
        for name in present - self._asked:
            client = self._clients[name]
            if client.services_are_ready():
                self._asked.add(name)
                future = client.get_parameters(list(RUN_DESCRIPTION[name]))
                future.add_done_callback(functools.partial(self._answer, name))
        if (present and self._answered >= present) or time.monotonic() > self._deadline:
            self._timer.cancel()
            self._found({'described_missing': ', '.join(sorted(present - self._answered))
                         or None})

    def _answer(self, name: str, future: Future[Any]) -> None:
        response = future.result()
        if response is None:
            return
        values: Values = {}
        for key, value in zip(RUN_DESCRIPTION[name], response.values, strict=False):
            field = _FIELDS.get(value.type)
            if field is not None:
                values[key] = _plain(getattr(value, field))
        self._answered.add(name)
        self._found(values)
