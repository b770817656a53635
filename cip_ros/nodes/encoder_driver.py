"""encoder_driver: raw encoder counts to calibrated joint positions in metres and radians.

The counts come from ``encoder.source`` (``topic``: ``encoder/counts`` from plant_sim or
rig_bridge, or a plugin). The calibration of ``encoder.*`` (zero counts, signs; see
cip_ros.core.sensors.Encoders) is applied here, the one place that turns counts into
positions, so a pendulum encoder zeroed while hanging reads upright as 0.

Two std_srvs/Trigger services calibrate it on a rig (docs/rig.md): ``~/zero_cart`` (the cart
stands at home now: ``encoder.cart_zero_counts`` becomes the current count) and
``~/zero_pendulum_hanging`` (the pendulum hangs at rest now: ``encoder.pendulum_upright_counts``
becomes the current count plus half a revolution). Each sets the parameter, so ``ros2 param
dump`` saves it, and says what it set; it refuses, with the reason, before the first sample
or while the joint moves (cip_ros.core.zeroing).

Samples with non-finite or fractional counts, wrong names or lengths, stamps older than
the last sample or ahead of the newest known time, or (real time) stamps older than
``safety.max_input_age_s`` are rejected and counted; nothing goes out for them. The
status turns WARN when no counts have come for ``safety.max_input_age_s``, STALE after a
whole diagnostics period.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from cip_ros.core.config import Config
from cip_ros.core.errors import MessageError
from cip_ros.core.health import Health
from cip_ros.core.records import EncoderCounts
from cip_ros.core.safety import check_stamp_order
from cip_ros.core.sensors import Encoders
from cip_ros.core.zeroing import Calibrated, CountsWindow
from cip_ros.device.errors import CalibrationError
from cip_ros.graph.topics import JOINT_POSITIONS, ZERO_CART, ZERO_PENDULUM_HANGING
from cip_ros.ros import conversions as conv
from cip_ros.ros.base import CipNode
from cip_ros.ros.diagnostics import input_health, NodeStatus
from cip_ros.ros.encoder_sources import open_source
from cip_ros.ros.spin import spin_nodes


class EncoderDriver(CipNode):
    """Converts each raw sample and republishes it with the sample's stamp."""

    NAME = 'encoder_driver'
    CHAIN_PLACE = 1
    TASK = 'encoders'

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.params = self.declare_config(self._prepare, self._apply)
        self._last_stamp_ns = -1
        self._positions_out = conv.PositionsOut()
        self.window = CountsWindow()
        self._apply(self.params.config, self.params.prepared)
        self.pub = self.publisher(JOINT_POSITIONS)
        self.serve(ZERO_CART, self._zero_cart)
        self.serve(ZERO_PENDULUM_HANGING, self._zero_pendulum_hanging)
        self.start_diagnostics(self.params.config.diagnostics_period_s)
        self.source = open_source(self.params.config.encoder.source, self, self._on_counts,
                                  self._on_reject)

    @staticmethod
    def _prepare(config: Config) -> Encoders:
        return Encoders(config.encoder)

    def _apply(self, config: Config, encoders: Encoders) -> None:
        self.encoders = encoders
        self.set_input_limits(config)

    def _on_counts(self, stamp_ns: int, counts: EncoderCounts) -> None:
        if self.fault is not None:
            return
        try:
            check_stamp_order(stamp_ns, self._last_stamp_ns)
            self.check_input_time(stamp_ns)
            positions = self.encoders.to_positions(counts)
        except MessageError as err:
            self._on_reject(err)
            return
        self._last_stamp_ns = stamp_ns
        self.window.add(stamp_ns, counts)
        self.pub.publish(self._positions_out.write(positions, stamp_ns))
        self.sample_done(stamp_ns)

    def _on_reject(self, err: MessageError) -> None:
        self.log.reject('encoder sample', err)

    # Calibration ---------------------------------------------------------------------
    def _zero_cart(self, request: Trigger.Request, response: Trigger.Response
                   ) -> Trigger.Response:
        encoder = self.params.config.encoder
        return self._calibrate(response, lambda: self.window.zero_cart(encoder.cart_zero_counts))

    def _zero_pendulum_hanging(self, request: Trigger.Request, response: Trigger.Response
                               ) -> Trigger.Response:
        encoder = self.params.config.encoder
        return self._calibrate(response, lambda: self.window.zero_pendulum_hanging(
            encoder.pendulum_counts_per_rev, encoder.pendulum_upright_counts))

    def _calibrate(self, response: Trigger.Response,
                   calibrate: Callable[[], Calibrated]) -> Trigger.Response:
        try:
            result = calibrate()
        except CalibrationError as err:
            return conv.fill_trigger(response, False, f'not calibrated: {err}')
        outcome = self.set_parameters([Parameter(result.parameter, value=result.value)])[0]
        if not outcome.successful:
            return conv.fill_trigger(response, False, f'{result.parameter} = {result.value:g} '
                                                      f'was refused: {outcome.reason}')
        self.get_logger().info(f'calibrated: {result.message}')
        return conv.fill_trigger(response, True, result.message)

    def health(self) -> NodeStatus:
        """OK while converting; WARN or STALE when the counts stop."""
        config = self.params.config
        stopped = input_health(self.monitor, config.safety.max_input_age_s,
                               config.diagnostics_period_s, 'encoder sample')
        if self._last_stamp_ns < 0:
            level, message = Health.OK, 'waiting for the first sample'
        elif stopped is not None:
            level, message = stopped[0], stopped[1]
        else:
            level, message = Health.OK, 'converting'
        return level, message, [('source', config.encoder.source), ('dropped_samples', 0)]


def main(args: list[str] | None = None) -> int:
    """Run the encoder driver."""
    return spin_nodes([EncoderDriver], args, fresh_process=True)


if __name__ == '__main__':
    raise SystemExit(main())
