"""ROS 2 Jazzy nodes and message conversions around :mod:`cbc_ros.core`."""
