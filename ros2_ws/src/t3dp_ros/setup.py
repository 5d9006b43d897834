"""ament_python package t3dp_ros: console scripts for the t3dp nodes, the launch file and the params file.

``colcon build --packages-select t3dp_ros`` installs the executables into ``lib/t3dp_ros`` (setup.cfg) and the
launch / config files into ``share/t3dp_ros``. The node code is the ``t3dp_nodes`` package of the t3dp
repository (installed separately with pip; see ros2_ws/README.md).
"""

from setuptools import setup

package_name = "t3dp_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=[package_name],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/t3dp_ros"]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/launch", ["launch/t3dp.launch.py"]),
        ("share/" + package_name + "/config", ["config/params.yaml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="t3dp maintainers",
    maintainer_email="t3dp@example.com",
    description="T3DP deployment graph on ROS 2 Jazzy (console scripts over t3dp_nodes)",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "perception = t3dp_nodes.perception_node:main",
            "language = t3dp_nodes.language_node:main",
            "policy = t3dp_nodes.policy_node:main",
            "bridge = t3dp_nodes.bridge_node:main",
            "twin = t3dp_nodes.twin_node:main",
            "viz = t3dp_nodes.viz_node:main",
        ],
    },
)
