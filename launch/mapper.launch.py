"""Launch the mapper node (and, with ``rviz:=true``, RViz with the package's view).

    ros2 launch hessianforge_ros mapper.launch.py points:=/velodyne_points \
        [params_file:=my.yaml] [base_frame:=base_link] [use_sim_time:=true] [rviz:=true] \
        [shutdown_timeout:=15]

Without ``params_file`` the node picks the settings of its device (``node.profile: auto``).
``base_frame`` names the robot's body frame (the child of ``odom`` on TF; the sensor's mount on it
is ``node.base_to_sensor`` in the params file); empty, the params file's, or the sensor's. The
launch sets ``FASTRTPS_DEFAULT_PROFILES_FILE`` to the package's ``params/fastdds.xml`` (shared
memory sized for 2 MB clouds at 10 Hz) unless the environment names one already; the sensor driver
should run with the same profile. On shutdown launch sends SIGINT and escalates to SIGTERM after
``sigterm_timeout``: that is set past the node's ``node.shutdown_timeout`` (the time from a stop
signal to the saved map), so the final save is never cut short.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, SetEnvironmentVariable
from launch.conditions import IfCondition
from launch.substitutions import EnvironmentVariable, LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = "hessianforge_ros"
SAVE_MARGIN_S = 15.0  # a save longer than the node's own estimate still finishes before SIGTERM


def _mapper(context):
    """The node, with the arguments as they were given."""
    shutdown_timeout = float(LaunchConfiguration("shutdown_timeout").perform(context))
    params_file = LaunchConfiguration("params_file").perform(context)
    use_sim_time = LaunchConfiguration("use_sim_time").perform(context).lower() in ("true", "1")
    base_frame = LaunchConfiguration("base_frame").perform(context)
    overrides = {"use_sim_time": use_sim_time, "node.shutdown_timeout": shutdown_timeout}
    if base_frame:
        overrides["node.base_frame"] = base_frame
    parameters = ([params_file] if params_file else []) + [overrides]
    return [Node(package=PACKAGE, executable="mapper", name="mapper", output="screen",
                 parameters=parameters, remappings=[("points", LaunchConfiguration("points"))],
                 sigterm_timeout=str(shutdown_timeout + SAVE_MARGIN_S), sigkill_timeout="10.0")]


def generate_launch_description():
    share = get_package_share_directory(PACKAGE)
    return LaunchDescription([
        DeclareLaunchArgument("points", default_value="points",
                              description="the LiDAR's PointCloud2 topic"),
        DeclareLaunchArgument("params_file", default_value="",
                              description="ROS 2 params YAML (empty: the device's profile)"),
        DeclareLaunchArgument("base_frame", default_value="",
                              description="the robot's body frame (empty: the params file's, else the sensor's)"),
        DeclareLaunchArgument("use_sim_time", default_value="false",
                              description="follow /clock (a replayed bag)"),
        DeclareLaunchArgument("shutdown_timeout", default_value="15.0",
                              description="seconds from a stop signal to the saved map"),
        DeclareLaunchArgument("rviz", default_value="false", description="start RViz with the mapper's view"),
        SetEnvironmentVariable("FASTRTPS_DEFAULT_PROFILES_FILE", EnvironmentVariable(
            "FASTRTPS_DEFAULT_PROFILES_FILE", default_value=os.path.join(share, "params", "fastdds.xml"))),
        OpaqueFunction(function=_mapper),
        Node(package="rviz2", executable="rviz2", name="rviz2", output="log",
             arguments=["-d", os.path.join(share, "rviz", "mapper.rviz")],
             parameters=[{"use_sim_time": LaunchConfiguration("use_sim_time")}],
             condition=IfCondition(LaunchConfiguration("rviz"))),
    ])
