"""Numerical core: meshes, materials, assembly, solvers, sub-models and CBC estimation.

Pure numpy/scipy/meshio; this package must never import rclpy.
"""
