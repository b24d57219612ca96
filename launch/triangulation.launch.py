"""Launch triangulation_node with the package's parameters file.

    ros2 launch tri_node triangulation.launch.py
    ros2 launch tri_node triangulation.launch.py namespace:=stereo params_file:=/path/params.yaml
    ros2 launch tri_node triangulation.launch.py use_sim_time:=true   # with ros2 bag play --clock
    ros2 launch tri_node triangulation.launch.py params_file:=rig.yaml   # 3 or more cameras: below

A rig of three or more cameras is named by the ``cameras`` string array of the parameters file
(see docs/node.md, "Three or more cameras"): a file is where ROS 2 takes array parameters.

Topics are relative, so with ``namespace:=stereo`` the node reads ``/stereo/matches``,
``/stereo/left/camera_info``, ``/stereo/right/camera_info`` and writes ``/stereo/points``. The
node is named ``triangulation_node`` in every namespace, which the shipped file's key
``/**/triangulation_node`` matches (its own ``params_file`` needs a key that matches too).
``use_sim_time`` is given after the file, so it wins over a value the file may hold.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare


def generate_launch_description() -> LaunchDescription:
    """Describe the launch: the node, its namespace, its parameters file and its clock."""
    default_params = PathJoinSubstitution([FindPackageShare("tri_node"), "config", "params.yaml"])
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                "params_file",
                default_value=default_params,
                description="YAML file with the triangulation_node parameters",
            ),
            DeclareLaunchArgument(
                "namespace", default_value="", description="Namespace of the node and its topics"
            ),
            DeclareLaunchArgument(
                "use_sim_time",
                default_value="false",
                description="true: run the node's clock on /clock (a bag played with --clock)",
            ),
            Node(
                package="tri_node",
                executable="triangulation_node",
                name="triangulation_node",
                namespace=LaunchConfiguration("namespace"),
                parameters=[
                    LaunchConfiguration("params_file"),
                    {"use_sim_time": LaunchConfiguration("use_sim_time")},
                ],
                output="screen",
                emulate_tty=True,
            ),
        ]
    )
