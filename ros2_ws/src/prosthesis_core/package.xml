<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>prosthesis_core</name>
  <version>0.1.0</version>
  <description>
    The pure numerical core of the prosthesis stack (Azimi, Simon, Richter, DSCC 2015), no rclpy:
    Table I parameters, the leg model and regressor (Eqs. 1-7, 13-15), the RK4 plant, the target
    impedance model, the adaptive controller, the gait reference, the cost and the PSO; with the
    bundled CSU treadmill gait in share/prosthesis_core/gait.
  </description>
  <maintainer email="maintainers@prosthesis-stack.invalid">prosthesis-stack maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- PyPI only, no rosdep key: numba -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
