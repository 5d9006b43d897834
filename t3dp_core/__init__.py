"""t3dp_core: the ROS-free library of t3dp (preprocessing, datasets, models, training, evaluation, kinematics).

Nothing in this package imports rclpy; the ROS 2 nodes in ``t3dp_nodes`` are thin adapters over it.
"""

__version__ = "0.1.0"
