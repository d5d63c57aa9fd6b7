"""ROS 2 Jazzy nodes and message conversions around :mod:`cbc_ros.core`.

Layers, each importing only the ones before it (and :mod:`cbc_ros.core`; ``test/test_layout.py`` checks it):

- :mod:`.msgs`: message conversions, plain functions (PointCloud2 and Marker <-> core arrays), no Node
- :mod:`.runtime`: what the nodes run on: parameters, start-up and spin loop, the batch worker, state
  files and the journal, the fit loop, bounds, overload counting, diagnostics, publishers
- :mod:`.nodes`: the three node classes and their executables (``ros2 run cbc_ros <executable>``)
- :mod:`.client`: a planner's client for the server's queries
"""
