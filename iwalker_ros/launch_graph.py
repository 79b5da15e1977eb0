"""
What ``launch/sim.launch.py`` and ``launch/walker.launch.py`` share: arguments and controllers.

The launch packages are imported only when a launch file calls these (a ROS install has them;
``iwalker demo`` and the tests do not need them).
"""
import os

PACKAGE = 'iwalker_ros'
# the nodes of DESIGN §2 besides the plant (sim_plant) or the drives (motor_bridge)
CONTROLLERS = (
    'trajectory_generator',
    'backstepping_controller',
    'dynamic_controller',
    'velocity_observer',
    'rls_identifier',
)


def common_arguments(use_sim_time_default, use_sim_time_description):
    """Declare params_file, namespace, inner_loop and use_sim_time (both launch files)."""
    from ament_index_python.packages import get_package_share_directory
    from launch.actions import DeclareLaunchArgument
    default_params = os.path.join(get_package_share_directory(PACKAGE), 'config',
                                  'iwalker.yaml')
    return [
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='parameter YAML for all nodes'),
        DeclareLaunchArgument('namespace', default_value='',
                              description='namespace of every node and topic'),
        DeclareLaunchArgument('inner_loop', default_value='false',
                              description='run velocity_observer, dynamic_controller and '
                                          'rls_identifier in one process (the inner_loop '
                                          'executable): about half the CPU per step'),
        DeclareLaunchArgument('use_sim_time', default_value=use_sim_time_default,
                              description=use_sim_time_description),
    ]


def controller_nodes(overrides=None):
    """
    Return one Node per controller, and the inner_loop process in place of three of them.

    Every node gets the params file, then {'use_sim_time': ...} and ``overrides[name]``;
    with ``inner_loop:=true`` the observer, dynamic controller and identifier run as one
    ``inner_loop`` process (no name=: it would rename all three) with their overrides merged.
    """
    from launch.conditions import IfCondition, UnlessCondition
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    from .nodes.inner_loop import NAMES as INNER_LOOP
    overrides = overrides or {}
    params_file, namespace = LaunchConfiguration('params_file'), LaunchConfiguration('namespace')
    inner_loop = LaunchConfiguration('inner_loop')

    def params(names):
        out = {'use_sim_time': LaunchConfiguration('use_sim_time')}
        for name in names:
            out.update(overrides.get(name, {}))
        return [params_file, out]

    nodes = []
    for name in CONTROLLERS:
        alone = {'condition': UnlessCondition(inner_loop)} if name in INNER_LOOP else {}
        nodes.append(Node(package=PACKAGE, executable=name, name=name, namespace=namespace,
                          parameters=params([name]), output='screen', emulate_tty=True,
                          **alone))
    nodes.append(Node(package=PACKAGE, executable='inner_loop', namespace=namespace,
                      parameters=params(INNER_LOOP), output='screen', emulate_tty=True,
                      condition=IfCondition(inner_loop)))
    return nodes
