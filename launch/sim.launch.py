"""
Launch the whole iwalker_ros graph on the simulated walker (sim_plant, no motor_bridge).

    ros2 launch iwalker_ros sim.launch.py [params_file:=my.yaml] [namespace:=walker1]
        [inner_loop:=true] [use_sim_time:=true|false] [lockstep:=true|false]

Launch arguments:
- ``params_file``: the parameter YAML (default: the installed share/iwalker_ros/config/
  iwalker.yaml). Use ``/**:`` (or ``/**/<node>:``) keys so it also applies under a namespace.
- ``inner_loop`` (default false): ``true`` runs velocity_observer, dynamic_controller and
  rls_identifier in one process (``ros2 run iwalker_ros inner_loop``; same names, topics and
  parameters, about half the CPU per step).
- ``namespace``: runs every node, and so every relative topic of DESIGN §3, under it
  (e.g. ``walker1`` gives ``/walker1/cmd_vel``); ``/clock`` and ``/diagnostics`` stay global.
- ``use_sim_time`` (default true): sim_plant owns time and publishes ``/clock``
  (``publish_clock`` follows this argument) and every node runs on it. ``false`` runs the
  simulation on the wall clock.
- ``lockstep`` (default: same as use_sim_time): sim_plant advances a step only after the
  torque command for the current step arrived, so the graph never misses a step on a slow
  machine. Only meaningful on sim time.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from iwalker_ros.launch_graph import common_arguments, controller_nodes, PACKAGE  # noqa: I100


def generate_launch_description():
    """Declare the arguments, the controller nodes and sim_plant."""
    use_sim_time = LaunchConfiguration('use_sim_time')
    lockstep = LaunchConfiguration('lockstep')
    entities = common_arguments('true', 'run on the /clock that sim_plant publishes') + [
        DeclareLaunchArgument('lockstep', default_value=use_sim_time,
                              description='sim_plant waits for the torque command of each step'),
    ]
    # the observer takes the torque sim_plant applied from joint_states itself
    entities += controller_nodes({'velocity_observer': {'torque_source': 'joint_states'}})
    entities.append(Node(
        package=PACKAGE, executable='sim_plant', name='sim_plant',
        namespace=LaunchConfiguration('namespace'),
        parameters=[LaunchConfiguration('params_file'),
                    {'use_sim_time': use_sim_time, 'publish_clock': use_sim_time,
                     'lockstep': lockstep}],
        output='screen', emulate_tty=True))
    return LaunchDescription(entities)
