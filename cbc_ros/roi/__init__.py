"""Tools for ROI files: ``python -m cbc_ros.roi cut FULL ...`` cuts an ROI model out of a full mesh
(:mod:`.cut`), with its interface from the mesh's topology and a parameter file for ``scene.roi_only``.

A layer above the core (it uses :mod:`cbc_ros.core.fem` and :mod:`cbc_ros.core.scene`) and below the ROS
package; no rclpy.
"""
