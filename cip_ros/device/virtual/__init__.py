"""The virtual device: the device of docs/device_protocol.md, simulated, on a pseudo-terminal.

``model`` (the device logic over a simulated rig), ``faults`` (fault injection), ``pty``
(the 1 kHz loop on a pseudo-terminal); the command line is ``virtual_rig``
(cip_ros.tools.virtual_rig). ROS-free.
"""

from cip_ros.device.virtual.faults import Deviations, Faults
from cip_ros.device.virtual.model import DeviceCore, Reported
from cip_ros.device.virtual.pty import VirtualRig

__all__ = ['DeviceCore', 'Deviations', 'Faults', 'Reported', 'VirtualRig']
