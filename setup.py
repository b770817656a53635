"""Build script of the cip_ros ament_python package."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'cip_ros'

EXECUTABLES = {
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
    'repair': 'cip_ros.bags.repair:main',
    'reference': 'cip_ros.tools.reference:main',
    'virtual_rig': 'cip_ros.device.virtual_rig:main',
    'rig_bridge': 'cip_ros.nodes.rig_bridge:main',
    'rig_graph': 'cip_ros.nodes.rig_graph:main',
}

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={PACKAGE: ['py.typed', 'nodes/*.xml']},
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', glob('config/*.yaml')),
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
        'console_scripts': [f'{name} = {target}' for name, target in EXECUTABLES.items()],
    },
)
