"""Launch triangulation_node with the package's parameters file.

    ros2 launch tri_node triangulation.launch.py
    ros2 launch tri_node triangulation.launch.py namespace:=stereo params_file:=/path/params.yaml

Topics are relative, so with ``namespace:=stereo`` the node reads ``/stereo/matches``,
``/stereo/left/camera_info``, ``/stereo/right/camera_info`` and writes ``/stereo/points``.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare


def generate_launch_description() -> LaunchDescription:
    """Describe the launch: the node, its namespace and its parameters file."""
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
            Node(
                package="tri_node",
                executable="triangulation_node",
                name="triangulation_node",
                namespace=LaunchConfiguration("namespace"),
                parameters=[LaunchConfiguration("params_file")],
                output="screen",
                emulate_tty=True,
            ),
        ]
    )
