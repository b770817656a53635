"""A controller of one's own, as a student writes it: state feedback u = -K x.

It stands in for the project's ``controller`` node: it reads ``/cip/state_estimate``
(sensor_msgs/JointState: position [x, theta], velocity [x_dot, theta_dot]), answers each
sample once with ``/cip/command`` (geometry_msgs/AccelStamped, ``accel.linear.x`` = u in
m/s^2, stamped with the sample's stamp), and says it is armed on
``/cip/controller/armed`` (std_msgs/Bool, transient local): the stepper driver follows
commands only from an armed controller. K is an LQR gain of the linearised cart-pendulum
with the acceleration as input, from python-control.
"""

from __future__ import annotations

from typing import Any

import control
from geometry_msgs.msg import AccelStamped
import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool

G, L, M, INERTIA, DAMPING = 9.81, 0.34, 0.188, 0.0072442667, 0.001
"""The paper's rig (Section IV)."""


def lqr_gain(q: tuple[float, ...] = (10.0, 1.0, 100.0, 1.0), r: float = 1.0) -> np.ndarray:
    """K of u = -K [x, x_dot, theta, theta_dot] for the linearised pendulum on a cart."""
    j = INERTIA + M * L * L
    a = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0],
                  [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, M * G * L / j, -DAMPING / j]])
    b = np.array([[0.0], [1.0], [0.0], [-M * L / j]])
    k, _, _ = control.lqr(a, b, np.diag(q), [[r]])
    return np.asarray(k).ravel()


class BalanceController(Node):
    """u = -K x for each state estimate, stamped as the estimate; armed from the start.

    ``gain_scale`` scales K (0 gives u = 0: a controller that lets the pendulum fall).
    """

    def __init__(self, gain_scale: float = 1.0, **kwargs: Any) -> None:
        super().__init__('my_controller', namespace='/cip', **kwargs)
        self.k = gain_scale * lqr_gain()
        self.command = self.create_publisher(AccelStamped, 'command', 1000)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.armed = self.create_publisher(Bool, 'controller/armed', latched)
        self.armed.publish(Bool(data=True))
        self.create_subscription(JointState, 'state_estimate', self.on_state, 1)

    def on_state(self, msg: JointState) -> None:
        x, theta = msg.position
        x_dot, theta_dot = msg.velocity
        out = AccelStamped()
        out.header = msg.header  # the sample's stamp: the loop matches answers by it
        out.header.frame_id = 'rail'
        out.accel.linear.x = float(-self.k @ np.array([x, x_dot, theta, theta_dot]))
        self.command.publish(out)


def main() -> None:
    """Run the controller as a process of its own (the launch_testing example does)."""
    rclpy.init()
    node = BalanceController()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
