"""Thin rclpy nodes over the core: parameters in, messages in, one core call, messages out."""
