<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>esd_ros</name>
  <version>0.1.0</version>
  <description>
    Model-free control-barrier-function safety filter for robotic endoscopic submucosal
    dissection (ESD): planner, CBF safety filter (OSQP), velocity controller and a simulated
    3-DOF endoscope, with MCAP recording and offline verification of h(x) &gt;= 0.
  </description>
  <maintainer email="maintainers@esd-ros.invalid">esd_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every key below is a rosdep key of rosdistro (rosdep/base.yaml, rosdep/python.yaml) or a
       package of the kilted distribution; test/test_package.py checks them against
       test/data/rosdep_keys.txt. -->
  <build_depend>python3-setuptools</build_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <!-- launch/esd.launch.py, and the `ros2 launch` verb that runs it -->
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ros2launch</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-pydantic</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <!-- No rosdep key exists (rosdistro rosdep/*.yaml) for osqp, mcap, zstandard or lz4 (the
       last two read MCAP chunks and come with mcap): after `rosdep install`, run
         pip install 'osqp>=1.0,<2' 'mcap>=1.2,<2' 'zstandard>=0.21' 'lz4>=4.0'
       (docs/ros2.md). setup.py's install_requires lists them for pip. -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-jsonschema</test_depend>
  <test_depend>python3-mypy</test_depend>
  <test_depend>python3-ruff-pip</test_depend>
  <!-- test/test_package.py parses this file -->
  <test_depend>python3-catkin-pkg-modules</test_depend>
  <!-- test/test_robot.py: the dynamics against pinocchio (the kilted ROS package) -->
  <test_depend>pinocchio</test_depend>
  <!-- the optional quadprog QP backend (setup.py extra 'quadprog') -->
  <test_depend>quadprog-pip</test_depend>
  <!-- test/test_wheel.py: a wheel build and a colcon workspace build -->
  <test_depend>python3-wheel</test_depend>
  <test_depend>python3-colcon-common-extensions</test_depend>
  <!-- No rosdep key exists for import-linter (test/test_layers.py): pip install
       'import-linter>=2.0' (docs/ros2.md). -->

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
