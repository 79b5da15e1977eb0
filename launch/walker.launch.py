"""
Launch the iwalker_ros graph on the real walker: motor_bridge (CAN) instead of sim_plant.

    ros2 launch iwalker_ros walker.launch.py [params_file:=my.yaml] [namespace:=walker1]
        [inner_loop:=true] [use_sim_time:=false] [autostart:=false|true]

Launch arguments:
- ``params_file``: the parameter YAML (default: the installed share/iwalker_ros/config/
  iwalker.yaml). Use ``/**:`` (or ``/**/<node>:``) keys so it also applies under a namespace.
- ``inner_loop`` (default false): ``true`` runs velocity_observer, dynamic_controller and
  rls_identifier in one process (``ros2 run iwalker_ros inner_loop``; same names, topics and
  parameters, about half the CPU per step).
- ``namespace``: runs every node, and so every relative topic of DESIGN §3, under it.
- ``use_sim_time`` (default false): the real walker runs on the wall clock; set true only
  when something else (e.g. ``iwalker replay --clock``) publishes ``/clock``.
- ``autostart`` (default **false**): ``motor_bridge`` is a lifecycle node and starts
  *unconfigured*, so the drives are not armed until a person does it deliberately::

      ros2 lifecycle set /motor_bridge configure
      ros2 lifecycle set /motor_bridge activate

  (with a namespace: ``/<namespace>/motor_bridge``). ``autostart:=true`` configures and then
  activates it as soon as it is up: use it only where the walker is known to be safe to move,
  e.g. on a test stand.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.conditions import IfCondition
from launch.events import matches_action
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from lifecycle_msgs.msg import Transition

from iwalker_ros.launch_graph import common_arguments, controller_nodes, PACKAGE  # noqa: I100

BRIDGE = 'motor_bridge'


def generate_launch_description():
    """Declare the arguments, the controller nodes and the lifecycle motor_bridge."""
    autostart = LaunchConfiguration('autostart')
    entities = common_arguments('false', 'run on /clock instead of the wall clock') + [
        DeclareLaunchArgument('autostart', default_value='false',
                              description='configure and activate motor_bridge at once '
                                          '(default off: arm the walker deliberately)'),
    ]
    entities += controller_nodes()
    bridge = LifecycleNode(
        package=PACKAGE, executable=BRIDGE, name=BRIDGE,
        namespace=LaunchConfiguration('namespace'),
        parameters=[LaunchConfiguration('params_file'),
                    {'use_sim_time': LaunchConfiguration('use_sim_time')}],
        output='screen', emulate_tty=True)
    entities.append(bridge)
    # autostart: configure once the process is up, activate when configuring succeeded
    entities.append(RegisterEventHandler(
        OnStateTransition(
            target_lifecycle_node=bridge, start_state='configuring', goal_state='inactive',
            entities=[EmitEvent(event=ChangeState(
                lifecycle_node_matcher=matches_action(bridge),
                transition_id=Transition.TRANSITION_ACTIVATE))]),
        condition=IfCondition(autostart)))
    entities.append(EmitEvent(
        event=ChangeState(lifecycle_node_matcher=matches_action(bridge),
                          transition_id=Transition.TRANSITION_CONFIGURE),
        condition=IfCondition(autostart)))
    return LaunchDescription(entities)
