<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>carla_msgs</name>
  <version>0.1.0</version>
  <description>The one carla_msgs type the endfuser node publishes, CarlaEgoVehicleControl, field for field as carla-ros-bridge's carla_msgs defines it (same wire format and type hash), for workspaces without carla-ros-bridge. Where carla-ros-bridge's carla_msgs is built or installed, use that one and skip this package.</description>
  <maintainer email="dev@endfuser.local">endfuser developers</maintainer>
  <license>MIT</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>std_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
