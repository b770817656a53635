"""cip_ros: a stepper-driven cart inverted pendulum balanced by ILQR or integral SMC."""

__version__ = '0.1.0'
