"""Compliance boundary conditions (CBC) for region-of-interest soft-tissue FEM.

``cbc_ros.core`` is the numerical library (numpy, scipy, meshio; no ROS); ``cbc_ros.ros`` holds the
thin ROS 2 Jazzy nodes that wrap it.
"""
