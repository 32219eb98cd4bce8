<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>prosthesis_description</name>
  <version>0.1.0</version>
  <description>
    The prosthesis test robot as a robot model: the URDF of the 3-DOF leg (Table I), the
    leg_description node (/robot_description and TF from /joint_states, as robot_state_publisher
    does) and the live_view node (a Foxglove WebSocket server forwarding the stack's topics),
    with a Foxglove layout in share/prosthesis_description/foxglove.
  </description>
  <maintainer email="maintainers@prosthesis-stack.invalid">prosthesis-stack maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>prosthesis_core</exec_depend>
  <exec_depend>prosthesis_nodes</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <!-- PyPI only, no rosdep key: foxglove-sdk -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
