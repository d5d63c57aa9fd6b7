<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>cbc_ros</name>
  <version>0.1.0</version>
  <description>
    Compliance boundary conditions (CBC) for region-of-interest soft-tissue finite-element models:
    estimates the springs that stand in for the rest of the body from observed displacements, and
    serves ROI deformation predictions over ROS 2.
  </description>
  <maintainer email="cbc-ros-dev@example.com">cbc_ros developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-meshio</exec_depend>
  <!-- launch/demo.launch.py (ros2 launch cbc_ros demo.launch.py) -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- Optional, so not declared: python3-pyamg (Debian/Ubuntu package) speeds up full models above
       core.solve.DIRECT_MAX_DOFS free DOFs (AMG-preconditioned CG; without it the core's own two-level CG).
       rosdistro has no rosdep key for it, and format 3 has no optional dependency tag. -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>launch_testing</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
