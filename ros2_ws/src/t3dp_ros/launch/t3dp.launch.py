"""Start the t3dp nodes, one process each, with one params file.

    ros2 launch t3dp_ros t3dp.launch.py                              # robot: perception, language, policy, bridge
    ros2 launch t3dp_ros t3dp.launch.py params_file:=/abs/params.yaml
    ros2 launch t3dp_ros t3dp.launch.py twin:=true                   # the MuJoCo twin instead of camera + driver (sim time)
    ros2 launch t3dp_ros t3dp.launch.py viz:=true                     # + Rerun (set viz.rrd or viz.spawn in the file)
    ros2 launch t3dp_ros t3dp.launch.py camera_tf:=true               # + static TF base_link -> camera_link (RViz)

Set ``policy.bundle`` (and ``language.text_encoder`` to the same bundle folder, ``language.task``) in the params
file. The bridge starts disabled: ``ros2 service call /t3dp/enable std_srvs/srv/SetBool "{data: true}"``.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def _camera_tf(context):
    """tf2_ros's static_transform_publisher with base_link -> camera_link from perception's calibration (the
    camera driver publishes camera_link -> camera_depth_optical_frame itself; see t3dp calib tf)."""
    if LaunchConfiguration("camera_tf").perform(context).lower() not in ("true", "1"):
        return []
    from t3dp_nodes.perception_node import camera_tf_arguments

    sim_time = LaunchConfiguration("use_sim_time").perform(context).lower() in ("true", "1")
    arguments = camera_tf_arguments(LaunchConfiguration("params_file").perform(context),
                                    calibration_file=LaunchConfiguration("calibration_file").perform(context),
                                    sim_time=sim_time)
    return [Node(package="tf2_ros", executable="static_transform_publisher", name="camera_tf", output="screen",
                 arguments=arguments)]


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory("t3dp_ros"), "config", "params.yaml")
    params = [LaunchConfiguration("params_file"), {"use_sim_time": LaunchConfiguration("use_sim_time")}]
    twin = IfCondition(LaunchConfiguration("twin"))
    viz = IfCondition(LaunchConfiguration("viz"))
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params, description="t3dp params file"),
        DeclareLaunchArgument("twin", default_value="false", description="start the MuJoCo twin node"),
        # the twin publishes /clock: twin:=true implies sim time for the other nodes (override for a bag + /clock)
        DeclareLaunchArgument("use_sim_time", default_value=LaunchConfiguration("twin"),
                              description="default: the value of twin; true with a bag played with --clock"),
        DeclareLaunchArgument("viz", default_value="false", description="start the Rerun viz node"),
        DeclareLaunchArgument("camera_tf", default_value="false",
                              description="publish base_link -> camera_link from the calibration (tf2_ros)"),
        DeclareLaunchArgument("calibration_file", default_value="",
                              description="camera_tf's calibration (default: perception.calibration_file)"),
        OpaqueFunction(function=_camera_tf),
        Node(package="t3dp_ros", executable="perception", name="perception", output="screen", parameters=params),
        Node(package="t3dp_ros", executable="language", name="language", output="screen", parameters=params),
        Node(package="t3dp_ros", executable="policy", name="policy", output="screen", parameters=params),
        Node(package="t3dp_ros", executable="bridge", name="bridge", output="screen", parameters=params),
        # the twin is the /clock source: it never runs on sim time (the node forces use_sim_time false)
        Node(package="t3dp_ros", executable="twin", name="twin", output="screen",
             parameters=[LaunchConfiguration("params_file")], condition=twin),
        Node(package="t3dp_ros", executable="viz", name="viz", output="screen", parameters=params, condition=viz),
    ])
