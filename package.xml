<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>rodyn_ros</name>
  <version>0.1.0</version>
  <description>
    RoDyn robot-dynamic 2.5D world model for ROS 2: demo bags to training clips, training and evaluation,
    and a predictor node that publishes imagined future RGB / depth / robot-mask streams.
  </description>
  <maintainer email="maintainers@rodyn-ros.dev">rodyn_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- rosdep keys (rosdistro rosdep/python.yaml). In the documented venv (requirements/ros.txt) its pinned
       wheels shadow these Ubuntu packages; zarr, numcodecs, rosbags, mcap, safetensors and torch 2.13 have no
       rosdep key (Ubuntu's python3-torch is not the pinned build) and come from requirements/ros.txt only. -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-pil</exec_depend>
  <!-- launch/predictor.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
