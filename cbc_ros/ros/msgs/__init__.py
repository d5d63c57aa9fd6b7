"""Message conversions: plain functions between ROS messages and core arrays, no Node, no rclpy.

- :mod:`.point_cloud`: PointCloud2 <-> numpy, byte-compatible with ``sensor_msgs_py.point_cloud2``
- :mod:`.rules`: the rules every received cloud obeys (frame, node matching, vectors, errors), which the
  codecs below call
- :mod:`.observation_cloud`, :mod:`.compliance_cloud`, :mod:`.padding_cloud`, :mod:`.queries`, :mod:`.cases`,
  :mod:`.roi_cloud`, :mod:`.marker`: one cloud layout each (``docs/interfaces.md``); :mod:`.probe_force`:
  the observation cloud's probe-force fields
- :mod:`.contact_wire`: the one-point contact query and its answer as CDR bytes (the server's fast path)

May import :mod:`cbc_ros.core` and the message packages (sensor_msgs, std_msgs, geometry_msgs,
visualization_msgs); never :mod:`cbc_ros.ros.runtime` or the nodes.
"""
