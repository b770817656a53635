"""Build script of the cip_ros ament_python package."""

import ast
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = 'cip_ros'


def programs() -> dict[str, str]:
    """The executables of cip_ros/tools/programs.py (read: setup runs without its deps)."""
    tree = ast.parse((Path(__file__).parent / PACKAGE / 'tools' / 'programs.py').read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == 'PROGRAMS' for t in node.targets):
            return dict(ast.literal_eval(node.value))
    raise RuntimeError('cip_ros/tools/programs.py defines no PROGRAMS')


EXECUTABLES = programs()

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={PACKAGE: ['py.typed', 'ros/*.xml']},
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', glob('config/*.yaml') + glob('config/*.xml')),
        (f'share/{PACKAGE}/layouts', glob('layouts/*')),
        (f'share/{PACKAGE}/launch', glob('launch/*.launch.py')),
        (f'share/{PACKAGE}/urdf', glob('urdf/*.urdf')),
        (f'share/{PACKAGE}/rviz', glob('rviz/*.rviz')),
    ],
    install_requires=['setuptools'],
    # colcon test runs pytest only when the package names it as its test extra
    # (ament/ament_package#157); tests_require would break colcon's setuptools pin.
    extras_require={'test': ['pytest']},
    zip_safe=False,
    maintainer='cip_ros maintainers',
    maintainer_email='cip_ros@example.org',
    description='Cart inverted pendulum balancing (ILQR / integral SMC) as ROS 2 nodes',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [f'{name} = cip_ros.tools.programs:{name}' for name in EXECUTABLES],
        # The fixtures of cip_ros.testing for any package's tests (docs/testing.md).
        'pytest11': ['cip_ros = cip_ros.testing.plugin'],
    },
)
