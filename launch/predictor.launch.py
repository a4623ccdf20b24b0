"""`ros2 launch rodyn_ros predictor.launch.py`: the predictor with config/predictor.yaml, and optionally the player.

Arguments (`ros2 launch rodyn_ros predictor.launch.py --show-args` lists them):
  params_file         predictor parameters (default: the installed config/predictor.yaml)
  player              true: also start the player (default false: a live camera and arm feed the predictor)
  bag                 what the player plays (default: the installed sample bag, samples/metaworld_push_bag)
  loop                the player replays the bag again and again (default true)
  color_topic, depth_topic, camera_info_topic, ee_pose_topic, joint_state_topic, plan_topic:
                      the predictor's input topics (set as its parameters) and the player's outputs (remapped
                      from the recorded realsense-ros / A1 driver names, the defaults)
  output_prefix       namespace of the imagined streams (default /rodyn)
  lifecycle           true: start the predictor as a managed (lifecycle) node and take it through configure
                      (loads the model) and activate (serves), as nav2's lifecycle manager would (default false)

The topic arguments override params_file.
Example: `ros2 launch rodyn_ros predictor.launch.py player:=true bag:=/data/demo1`; managed:
`ros2 launch rodyn_ros predictor.launch.py player:=true lifecycle:=true`, then `ros2 lifecycle set
/rodyn_predictor deactivate` (and activate, cleanup, shutdown) pauses or unloads it.
"""
from pathlib import Path

import lifecycle_msgs.msg
from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.conditions import IfCondition, UnlessCondition
from launch.events import matches_action
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState

from launch import LaunchDescription

PACKAGE = 'rodyn_ros'

# launch argument -> (default = config/predictor.yaml's, description): predictor parameters, player remappings.
TOPICS = {
    'color_topic': ('/camera/camera/color/image_raw', 'colour image topic'),
    'depth_topic': ('/camera/camera/aligned_depth_to_color/image_raw', 'depth aligned to colour'),
    'camera_info_topic': ('/camera/camera/color/camera_info', 'CameraInfo of the colour stream'),
    'ee_pose_topic': ('/end_effector_pose', 'end-effector pose (PoseStamped)'),
    'joint_state_topic': ('/joint_states_host', 'JointState with the gripper (and arm joints)'),
    'plan_topic': ('/rodyn/action_plan', 'action plan'),
}


def _share() -> Path:
    return Path(get_package_share_directory(PACKAGE))


def generate_launch_description() -> LaunchDescription:
    share = _share()
    args = [
        DeclareLaunchArgument('params_file', default_value=str(share / 'config' / 'predictor.yaml'),
                              description='predictor parameters file (/**: ros__parameters:)'),
        DeclareLaunchArgument('player', default_value='false', description='also start the player (true|false)'),
        DeclareLaunchArgument('bag', default_value=str(share / 'samples' / 'metaworld_push_bag'),
                              description='rosbag2 folder, .mcap or clip store the player plays '
                                          '(default: the packaged sample bag)'),
        DeclareLaunchArgument('loop', default_value='true', description='the player loops (true|false)'),
        DeclareLaunchArgument('output_prefix', default_value='/rodyn',
                              description='namespace of the imagined streams'),
        DeclareLaunchArgument('lifecycle', default_value='false',
                              description='a managed (lifecycle) predictor, configured and activated (true|false)'),
    ]
    args += [DeclareLaunchArgument(name, default_value=default, description=text)
             for name, (default, text) in TOPICS.items()]
    topics = {name: LaunchConfiguration(name) for name in TOPICS}
    managed = IfCondition(LaunchConfiguration('lifecycle'))
    parameters = [LaunchConfiguration('params_file'), {**topics, 'output_prefix': LaunchConfiguration('output_prefix')}]
    predictor = Node(
        package=PACKAGE, executable='predictor', name='rodyn_predictor', output='screen', parameters=parameters,
        condition=UnlessCondition(LaunchConfiguration('lifecycle')),
    )
    managed_predictor = LifecycleNode(
        package=PACKAGE, executable='predictor', name='rodyn_predictor', namespace='', output='screen',
        parameters=[*parameters, {'lifecycle': True}], condition=managed,
    )
    # lifecycle:=true: configure at start, activate once configured (the model loaded)
    configure = EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(managed_predictor),
                                            transition_id=lifecycle_msgs.msg.Transition.TRANSITION_CONFIGURE),
                          condition=managed)
    activate = RegisterEventHandler(OnStateTransition(
        target_lifecycle_node=managed_predictor, goal_state='inactive',
        entities=[EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(managed_predictor),
                                              transition_id=lifecycle_msgs.msg.Transition.TRANSITION_ACTIVATE))]),
        condition=managed)
    player = Node(
        package=PACKAGE, executable='player', name='rodyn_player', output='screen',
        arguments=[LaunchConfiguration('bag')],
        parameters=[{'loop': LaunchConfiguration('loop')}],
        # a bag is replayed on its recorded topic names: remap those (the config defaults) to the arguments
        remappings=[(default, topics[name]) for name, (default, _) in TOPICS.items()],
        condition=IfCondition(LaunchConfiguration('player')),
    )
    return LaunchDescription([*args, predictor, managed_predictor, activate, configure, player])
