<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>prosthesis_nodes</name>
  <version>0.1.0</version>
  <description>
    ROS 2 nodes of the prosthesis stack: sim_node (the simulated leg), controller_node (robust
    adaptive impedance control), reference_node (gait reference), recorder (rosbag2 MCAP bags),
    hardware_bridge (UDP to a rig, safety layer) and rig_emulator; the tuner and the offline
    analysis; parameter files in share/prosthesis_nodes/config.
  </description>
  <maintainer email="maintainers@prosthesis-stack.invalid">prosthesis-stack maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>prosthesis_core</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>rmw_fastrtps_cpp</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- PyPI only, no rosdep key: numba, mcap, lz4, zstandard, dask, distributed -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
