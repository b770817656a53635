"""A node's parameters: typed, declared from the one configuration, validated in full.

Every parameter a node declares comes from ``cip_ros.core.config`` (``node_specs``), with a
typed descriptor (description, units, range). Values are checked before they take effect,
at start-up and at runtime alike:

- an integer given for a double is converted on purpose (``r: 2`` is 2.0); any other type
  is rejected with the parameter, the value and the type it needs;
- the candidate configuration is validated as a whole (ranges and the checks between
  parameters), then the node's ``prepare`` builds everything the change needs (a design,
  a bumpless transfer, a Kalman gain); any exception there is a rejection with its reason;
- only an accepted change reaches the node's ``apply``, which only swaps in what
  ``prepare`` built and cannot fail.

At start-up a rejection is a ConfigError that names the node, the parameter, the value and
the limit (the process exits with status 1). Parameters given to the node that no cip_ros
node declares (a typo such as ``alhpa``) are named in a warning, with the closest known
names. Parameters that cannot change on a running node are read-only: a change is refused
with that reason rather than accepted and ignored.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any, Generic, TypeVar

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.exceptions import (
    InvalidParameterTypeException,
    InvalidParameterValueException,
    ParameterException,
)
from rclpy.node import Node
from rclpy.parameter import Parameter

from cip_ros.core.config import (
    ALL_SPECS,
    check_value,
    Config,
    from_flat,
    node_specs,
    ParameterSpec,
    suggestion,
    to_flat,
)
from cip_ros.core.errors import CipError, ConfigError
from cip_ros.core.parameter_files import UnknownParameters

Prepared = TypeVar('Prepared')

TYPES = {'double': ParameterType.PARAMETER_DOUBLE, 'integer': ParameterType.PARAMETER_INTEGER,
         'bool': ParameterType.PARAMETER_BOOL, 'string': ParameterType.PARAMETER_STRING,
         'double_array': ParameterType.PARAMETER_DOUBLE_ARRAY}
ROS_PARAMETERS = ('use_sim_time', 'start_type_description_service', 'qos_overrides.')
"""Parameters rclpy declares or reads itself."""
COMPUTED_PARAMETERS = ('gains.k', 'gains.c')
"""Parameters a node publishes (the controller's designed gains): read them, do not set them."""
UNKNOWN_PARAMETERS = UnknownParameters()
"""The process's report of parameters no cip_ros node declares: each named once."""


def is_cip_parameter(name: str) -> bool:
    """Whether a cip_ros node (or rclpy for it) declares the parameter ``name``."""
    return name in ALL_SPECS or name.startswith(ROS_PARAMETERS) or name in COMPUTED_PARAMETERS


def read_only(spec: ParameterSpec, node: str, runtime_changes: bool) -> bool:
    """Whether ``node`` refuses changes of ``spec`` while it runs.

    ``runtime_changes``: the node's class takes changes at all (CipNode.RUNTIME_CHANGES).
    """
    return not runtime_changes or spec.fixed_in(node)


def descriptor(spec: ParameterSpec, read_only: bool) -> ParameterDescriptor:
    """The typed ROS descriptor of a parameter."""
    limits = spec.limits()
    if read_only:
        limits = f'{limits}; read-only at runtime' if limits else 'read-only at runtime'
    units = f' [{spec.units}]' if spec.units else ''
    d = ParameterDescriptor(name=spec.name, type=TYPES[spec.kind],
                            description=f'{spec.description}{units}',
                            additional_constraints=limits, read_only=read_only,
                            dynamic_typing=False)
    if spec.kind == 'double' and spec.low is not None and spec.high is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.low),
                                                     to_value=float(spec.high), step=0.0)]
    if spec.kind == 'integer' and spec.low is not None and spec.high is not None:
        d.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high),
                                        step=0)]
    return d


def ros_value(spec: ParameterSpec, value: Any) -> Any:
    """A checked value as rclpy stores it for the spec's type."""
    if spec.kind == 'double_array':
        return [float(v) for v in value]
    if spec.kind == 'double':
        return float(value)
    return value


def convert(spec: ParameterSpec, value: Any) -> Any:
    """An integer for a double (or a list of integers for a double array) as floats."""
    if spec.kind == 'double' and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if spec.kind == 'double_array' and isinstance(value, (list, tuple)) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return [float(v) for v in value]
    return value


def overrides(node: Node) -> dict[str, Any]:
    """The values given to ``node`` for its parameters (params files, -p, the constructor).

    rclpy keeps them in ``Node._parameter_overrides`` and offers no public accessor; the
    node reads them to validate the whole configuration before anything is declared.
    """
    given: dict[str, Parameter[Any]] = getattr(node, '_parameter_overrides', {})
    return {name: p.value for name, p in given.items()}


class NodeParameters(Generic[Prepared]):
    """Declares, validates and applies one node's parameters.

    Parameters
    ----------
    node : Node
    name : str
        The node's key in ``cip_ros.core.config.NODES``: which parameters it declares.
    prepare : callable
        Builds what a configuration needs (designs, gains); raises to reject it.
    apply : callable
        Takes an accepted configuration and what ``prepare`` built for it; never fails.
    computed : sequence of (name, default)
        Parameters the node publishes (gains); outside changes are rejected.
    fixed : bool
        True: nothing can change at runtime (the plant, the recorder).
    """

    def __init__(self, node: Node, name: str, prepare: Callable[[Config], Prepared],
                 apply: Callable[[Config, Prepared], None] | None = None,
                 computed: Iterable[tuple[str, Any]] = (), fixed: bool = False) -> None:
        self._node = node
        self._specs = {s.name: s for s in node_specs(name)}
        self._prepare = prepare
        self._apply = apply
        self._computed = dict(computed)
        self._internal = False
        self._declaring = True
        self._pending: tuple[Config, Prepared] | None = None
        given = overrides(node)
        self._warn_unknown(name, given)
        mine = {k: convert(self._specs[k], v) for k, v in given.items() if k in self._specs}
        who = f'node {node.get_fully_qualified_name()}'
        try:
            self.config = from_flat(mine)
        except CipError as err:
            raise ConfigError(f'{who}: {err}') from err
        try:
            self.prepared = prepare(self.config)
        except Exception as err:  # a design that cannot be built is a start-up error too
            raise ConfigError(f'{who}: {_reason(err)}{_given(mine)}') from err
        node.add_pre_set_parameters_callback(self._convert)
        node.add_on_set_parameters_callback(self._validate)
        flat = to_flat(self.config)
        try:
            for spec in self._specs.values():
                node.declare_parameter(spec.name, ros_value(spec, flat[spec.name]),
                                       descriptor(spec, read_only(spec, name, not fixed)),
                                       ignore_override=True)
            for key, default in self._computed.items():
                node.declare_parameter(key, default, ParameterDescriptor(
                    name=key, description='computed by the node; read it, do not set it'),
                    ignore_override=True)
        except (InvalidParameterValueException, InvalidParameterTypeException,
                ParameterException) as err:
            raise ConfigError(f'node {node.get_fully_qualified_name()}: {err}') from err
        self._declaring = False
        node.add_post_set_parameters_callback(self._applied)

    def _warn_unknown(self, name: str, given: dict[str, Any]) -> None:
        unknown = [k for k in given if not is_cip_parameter(k)]
        for line in UNKNOWN_PARAMETERS.report(unknown, self._node.get_fully_qualified_name(),
                                              suggestion):
            self._node.get_logger().warning(line)

    # Runtime changes --------------------------------------------------------------------
    def _convert(self, params: list[Parameter[Any]]) -> list[Parameter[Any]]:
        out = []
        for p in params:
            spec = self._specs.get(p.name)
            value = convert(spec, p.value) if spec is not None else p.value
            out.append(p if value is p.value else Parameter(p.name, value=value))
        return out

    def _validate(self, params: list[Parameter[Any]]) -> SetParametersResult:
        if self._declaring:
            return SetParametersResult(successful=True)  # validated as a whole before
        if not self._internal and any(p.name in self._computed for p in params):
            names = [p.name for p in params if p.name in self._computed]
            return SetParametersResult(successful=False,
                                       reason=f'{", ".join(names)} are computed by the node')
        changes = {p.name: p.value for p in params if p.name in self._specs}
        if not changes:
            return SetParametersResult(successful=True)
        try:
            for key, value in changes.items():
                check_value(self._specs[key], value)
            config = from_flat(changes, self.config)
        except CipError as err:
            return self._reject(str(err))
        try:
            prepared = self._prepare(config)
        except Exception as err:  # any failure to build the change rejects it
            return self._reject(f'{_reason(err)}{_given(changes)}')
        self._pending = (config, prepared)
        return SetParametersResult(successful=True)

    def _reject(self, reason: str) -> SetParametersResult:
        self._node.get_logger().warning(f'rejected parameter change: {reason}')
        return SetParametersResult(successful=False, reason=reason)

    def _applied(self, params: Sequence[Parameter[Any]]) -> None:
        pending, self._pending = self._pending, None
        if pending is None or self._internal:
            return
        self.config, self.prepared = pending
        if self._apply is not None:
            self._apply(*pending)

    def publish_computed(self, values: dict[str, Any]) -> None:
        """Set the node's computed parameters (for example the designed gains)."""
        self._internal = True
        try:
            self._node.set_parameters([Parameter(k, value=v) for k, v in values.items()])
        finally:
            self._internal = False


def _reason(err: Exception) -> str:
    """An exception as one line; a bug's exception type is named."""
    text = ' '.join(str(err).split())
    return text if isinstance(err, CipError) else \
        f'the configuration cannot be built: {type(err).__name__}: {text}'


def _given(values: dict[str, Any]) -> str:
    """The parameters that made a configuration, for a rejection that names no single one."""
    if not values:
        return ''
    shown = ', '.join(f'{k} = {v!r}' for k, v in list(values.items())[:6])
    more = ', ...' if len(values) > 6 else ''
    return f' (given: {shown}{more})'
