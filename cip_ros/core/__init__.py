"""ROS-free core: model, gain design, controllers, estimators, stepper, plant, metrics.

Nothing in this package imports rclpy, so it is tested in milliseconds and shared by
the offline runner, the nodes and the bag analysis.
"""
