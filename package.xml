<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>biloc_ros</name>
  <version>0.1.0</version>
  <description>BiLoc: 1-bit vision-transformer LiDAR global localization (6-DoF pose per scan) for ROS 2, with its offline toolchain.</description>
  <maintainer email="biloc-ros@example.org">BiLoc-ROS developers</maintainer>
  <license>Apache-2.0</license>

  <!-- ament_python: colcon builds it with setup.py; the ament index marker is resource/biloc_ros, the executables
       go to lib/biloc_ros (setup.cfg) so that `ros2 run biloc_ros <exe>` finds them. Python dependencies that have
       no rosdep key on every platform (torch, rosbags, safetensors) are pip-installed: requirements.txt. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
