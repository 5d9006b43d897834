"""t3dp_ros: the ament_python wrapper of the t3dp nodes (console scripts, launch file, params).

The nodes themselves live in the ``t3dp_nodes`` package of the t3dp repository, which must be importable by
the ROS 2 Python (``pip install -e <t3dp checkout>``; see ros2_ws/README.md). This package only adds the
executables ``ros2 run`` / ``ros2 launch`` find under ``lib/t3dp_ros``.
"""
