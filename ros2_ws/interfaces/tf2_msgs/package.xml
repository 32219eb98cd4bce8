<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tf2_msgs</name>
  <version>0.36.0</version>
  <description>
    tf2_msgs/msg/TFMessage alone, for a Python environment whose ROS 2 comes from PyPI wheels
    (which do not ship tf2_msgs). Same package, message name and fields as ROS's tf2_msgs, so
    the same DDS type and type hash: /tf from here is /tf to RViz, tf2 and Foxglove. Built into
    the venv by `make` only when `import tf2_msgs` fails; never overlay a ROS install with it.
  </description>
  <maintainer email="maintainers@prosthesis-stack.invalid">prosthesis-stack maintainers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
