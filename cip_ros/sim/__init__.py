"""ROS-free simulated hardware: the rig's pulse generator, cycle accounting, pacing.

``SimulatedRig`` is the plant behind the encoders and the pulse generator; the node
``plant_sim`` only adapts it to messages and timers. Nothing here imports rclpy.
"""
