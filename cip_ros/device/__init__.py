"""ROS-free device protocol of the cip_ros rig: codec, serial link, clock mapping, virtual rig.

``docs/device_protocol.md`` is the specification (protocol version 1). The modules:
``protocol`` (types, layouts, constants), ``codec`` (COBS framing, CRC-16, encode and
decode), ``link`` (a serial link on pyserial with a reader thread), ``clock`` (device
time to host time), ``sequence`` (gaps and wrap of sequence numbers and counters),
``session`` and ``checks`` (the bridge's side), ``conformance`` (the checks of
``rig_check``, a device against the specification) and ``virtual`` (the device itself,
simulated, on a pseudo-terminal). Nothing here imports rclpy.
"""
