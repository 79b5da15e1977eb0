"""ament_python package definition for iwalker_ros (works with colcon and plain pip)."""
from glob import glob

from setuptools import find_packages, setup

package_name = 'iwalker_ros'

# Every node is an executable for `ros2 run iwalker_ros <node>`.
NODES = [
    'trajectory_generator',
    'backstepping_controller',
    'dynamic_controller',
    'velocity_observer',
    'rls_identifier',
    'motor_bridge',
    'sim_plant',
]
# Several nodes in one process (same names and topics), also for `ros2 run`.
COMPOSED = ['inner_loop']

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.xml')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools', 'numpy', 'pyyaml', 'python-can', 'mcap'],
    extras_require={
        # ROS 2 Jazzy from PyPI wheels; on a ROS install these come from apt instead.
        'ros': ['ros-jazzy-rclpy[fastrtps]', 'ros-jazzy-common-interfaces'],
        'plot': ['matplotlib'],
        # the batch engine's compiled loops (iwalker sim --batch, iwalker bench); without it
        # a batch runs walker by walker, with the same results
        'sim': ['numba'],
        'test': [
            'pytest', 'flake8', 'pydocstyle', 'pep8-naming', 'flake8-quotes',
            'rosbags', 'mcap-ros2-support', 'colcon-common-extensions', 'matplotlib',
            # test_core_plant checks the RK4 plant against scipy's adaptive integrator
            'scipy',
            # test_packaging builds a wheel without build isolation (setuptools < 70.1
            # needs the wheel package for that)
            'wheel',
        ],
    },
    zip_safe=True,
    maintainer='iwalker_ros developers',
    maintainer_email='dev@iwalker-ros.invalid',
    description='ROS 2 control stack for active intelligent walkers',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            f'{n} = {package_name}.nodes.{n}:main' for n in NODES + COMPOSED
        ] + ['iwalker = iwalker_ros.cli:main'],
    },
)
