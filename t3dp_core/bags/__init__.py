"""ROS 2 bags without rosbag2: MCAP via rosbags (``Stores.ROS2_JAZZY``), the real robot's topics.

Writing (the twin's demo recorder), reading (``t3dp bag info``) and converting bags into the training dataset
(``t3dp bag to-dataset``) need no rclpy; playing and recording through a live graph live in t3dp_nodes.
"""

from t3dp_core.bags.io import BagError, BagWriter, bag_info, read_messages
from t3dp_core.bags.topics import TOPICS

__all__ = ["TOPICS", "BagError", "BagWriter", "bag_info", "read_messages"]
