"""Helpers of the node and graph tests: a probe node, domain isolation, process runs."""

from __future__ import annotations

from collections.abc import Callable
import os
from pathlib import Path
import subprocess
import sys
import time

from geometry_msgs.msg import AccelStamped
import numpy as np
from rclpy.context import Context
from rclpy.node import Node
from sensor_msgs.msg import JointState

from cip_ros.nodes.common import RECORDER_QOS

ROOT = Path(__file__).resolve().parents[1]
_next_domain = [10 + os.getpid() % 50]


def fresh_domain_id() -> int:
    """A ROS_DOMAIN_ID no other test of this session uses."""
    _next_domain[0] += 1
    return 10 + (_next_domain[0] - 10) % 90


def _ns(msg: JointState | AccelStamped) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


class Probe(Node):
    """Records ground truth and commands by sample stamp.

    It subscribes to the encoder counts too, so the plant can wait for it
    (wait_for_subscribers = 2).
    """

    def __init__(self, on_command: Callable[[Probe, int, float], None] | None = None,
                 context: Context | None = None) -> None:
        super().__init__('probe', namespace='/cip', context=context)
        self.truth: dict[int, tuple[float, float, float, float]] = {}
        self.commands: dict[int, float] = {}
        self.counts = 0
        self._on_command = on_command
        self.create_subscription(JointState, 'ground_truth/state', self._truth, RECORDER_QOS)
        self.create_subscription(AccelStamped, 'command', self._command, RECORDER_QOS)
        self.create_subscription(JointState, 'encoder/counts', self._count, RECORDER_QOS)

    def _truth(self, m: JointState) -> None:
        self.truth[_ns(m)] = (m.position[0], m.velocity[0], m.position[1], m.velocity[1])

    def _command(self, m: AccelStamped) -> None:
        self.commands[_ns(m)] = m.accel.linear.x
        if self._on_command is not None:
            self._on_command(self, len(self.commands), m.accel.linear.x)

    def _count(self, m: JointState) -> None:
        self.counts += 1

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(stamps in s, true states (N, 4), commands (M,)) in stamp order."""
        keys = sorted(self.truth)
        cmd = np.array([self.commands[k] for k in sorted(self.commands)])
        return (np.array(keys) * 1e-9, np.array([self.truth[k] for k in keys]), cmd)


def ros_env(domain_id: int) -> dict[str, str]:
    """Environment of a graph process on its own domain."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['PYTHONUNBUFFERED'] = '1'
    return env


def start(executable: str | Path, args: list[str], domain_id: int,
          log: Path) -> subprocess.Popen[bytes]:
    """Start an executable (a path, or a console script of this venv)."""
    path = Path(executable)
    if not path.is_absolute():
        path = Path(sys.executable).parent / executable
    handle = log.open('wb')
    return subprocess.Popen([str(path), *args], env=ros_env(domain_id), stdout=handle,
                            stderr=subprocess.STDOUT)


def stop_all(processes: list[subprocess.Popen[bytes]], timeout: float = 10.0) -> None:
    """SIGINT, then SIGKILL what is still running."""
    for p in processes:
        if p.poll() is None:
            p.send_signal(2)
    deadline = time.monotonic() + timeout
    for p in processes:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
