"""Everything that adapts rclpy to the ROS-free packages.

The node base, parameters, spin, diagnostics, QoS, clocks, transport, housekeeping, the
conversions between messages and core records, launching.

The ROS-free packages never import it (test/house/test_house.py checks); the nodes of
``cip_ros.nodes`` are built from it.
"""
