"""The package's executables: each name and the ``main`` it runs.

setup.py makes one console script per entry (``ros2 run cip_ros <name>``), pointing at this
module, which holds no import but the standard library's: until the program's own module
is imported (rclpy, numpy, scipy: a second or more), Ctrl-C ends the process at once,
without a traceback. The program then handles its signals itself: a node's, for which a
stop is the normal end, in cip_ros.ros.spin (exit code 0); a tool's (TOOLS), whose work a
stop cuts short, in cip_ros.tools.stopping (one line, exit code 128 + the signal's number).
"""

from __future__ import annotations

from collections.abc import Callable
import importlib
import signal
import sys
from typing import Any

PROGRAMS = {
    'plant_sim': 'cip_ros.nodes.plant_sim:main',
    'encoder_driver': 'cip_ros.nodes.encoder_driver:main',
    'state_estimator': 'cip_ros.nodes.state_estimator:main',
    'controller': 'cip_ros.nodes.controller:main',
    'stepper_driver': 'cip_ros.nodes.stepper_driver:main',
    'sim_graph': 'cip_ros.nodes.sim_graph:main',
    'recorder': 'cip_ros.nodes.recorder:main',
    'simulate': 'cip_ros.tools.simulate:main',
    'experiment': 'cip_ros.tools.experiment:main',
    'analyze': 'cip_ros.tools.analyze:main',
    'sweep': 'cip_ros.tools.sweep:main',
    'calibrate': 'cip_ros.tools.calibrate:main',
    'repair': 'cip_ros.tools.repair:main',
    'reference': 'cip_ros.tools.reference:main',
    'virtual_rig': 'cip_ros.tools.virtual_rig:main',
    'rig_check': 'cip_ros.tools.rig_check:main',
    'rig_bridge': 'cip_ros.nodes.rig_bridge:main',
    'rig_graph': 'cip_ros.nodes.rig_graph:main',
}
"""Executable name -> ``module:function``; the function takes ``sys.argv`` itself."""

TOOLS = frozenset(('simulate', 'experiment', 'analyze', 'sweep', 'calibrate', 'repair',
                   'reference', 'virtual_rig', 'rig_check'))
"""The command-line tools: their ``main`` runs under cip_ros.tools.stopping.stoppable
(virtual_rig, a device that runs until stopped, then takes its signals itself)."""


DEPENDENCIES = {
    'numpy': ('numpy', 'python3-numpy'), 'scipy': ('scipy', 'python3-scipy'),
    'yaml': ('PyYAML', 'python3-yaml'), 'matplotlib': ('matplotlib', 'python3-matplotlib'),
    'serial': ('pyserial', 'python3-serial'), 'control': ('control', 'python-control-pip'),
    'cobs': ('cobs', 'python-cobs-pip'), 'rosbags': ('rosbags', 'python3-rosbags-pip'),
    'mcap': ('mcap', 'mcap-ros2-support'), 'mcap_ros2': ('mcap-ros2-support',
                                                        'mcap-ros2-support'),
}
"""Imported module -> (its PyPI distribution, its rosdep key), for the message of a program
whose dependency is not installed (docs/ros_install.md)."""


def program(name: str) -> Callable[[], Any]:
    """The console script of ``name``: imports its module with Ctrl-C quiet, then runs it.

    A dependency that is not installed ends it with one line naming the package and how to
    install it (exit 1).
    """
    module, function = PROGRAMS[name].split(':')

    def run() -> Any:
        previous = signal.signal(signal.SIGINT, signal.SIG_DFL)
        try:
            main = getattr(importlib.import_module(module), function)
        except ModuleNotFoundError as err:
            missing = (err.name or '').split('.')[0]
            if missing not in DEPENDENCIES:
                raise
            distribution, key = DEPENDENCIES[missing]
            print(f'[FATAL] {name} needs the Python package {distribution}, which is not '
                  f'installed: rosdep install --from-paths src (key {key}), or pip install '
                  f'{distribution}', file=sys.stderr)
            return 1
        if name in TOOLS:  # its handlers replace SIG_DFL: no gap for a KeyboardInterrupt
            from cip_ros.tools.stopping import stoppable
            return stoppable(name, main)
        signal.signal(signal.SIGINT, previous)
        return main()
    run.__name__ = name
    return run


def __getattr__(name: str) -> Callable[[], Any]:
    """``from cip_ros.tools.programs import sim_graph`` (what a console script does)."""
    if name not in PROGRAMS:
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    return program(name)
