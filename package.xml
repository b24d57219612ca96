<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tri_node</name>
  <version>0.1.0</version>
  <description>
    Optimal stereo point triangulation (Hartley and Sturm, "Triangulation", CVIU 1997) as a
    ROS 2 node: matched pixel pairs and two calibrated cameras in, a PointCloud2 of 3D points out.
  </description>
  <maintainer email="tri-node-maintainers@example.com">tri_node maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- The optional compiled kernel of the core (setup.py ext_modules): a C compiler and
       Python's headers. Without them the package still builds and runs its numpy code. -->
  <buildtool_depend>python3-setuptools</buildtool_depend>
  <build_depend>python3-dev</build_depend>

  <!-- Every import of the installed code, by its rosdep key (test/test_dependencies.py
       checks the imports against this list). rosbags has only a pip key; see README.md. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ros2launch</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-skimage</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-yaml</test_depend>
  <test_depend>python3-catkin-pkg</test_depend>
  <test_depend>python3-ruamel.yaml</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
