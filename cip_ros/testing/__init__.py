"""Helpers for the tests and benchmarks of cip_ros, not used by the package itself.

``synthetic`` writes loop bags with known signals (ROS-free).
"""
