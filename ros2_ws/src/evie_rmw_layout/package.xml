<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>evie_rmw_layout</name>
  <version>0.1.0</version>
  <description>The sizes and field offsets of the rmw and rcutils structs that
    evie_ros_common's trusted subscription hands to rcl, computed by the C compiler over the
    installed rmw headers when the workspace is built (share/evie_rmw_layout/rmw_layout.json),
    so that a layout is never copied by hand.</description>
  <maintainer email="evie-dev@example.com">EVIE developers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_cmake</buildtool_depend>

  <build_depend>rmw</build_depend>
  <build_depend>rcutils</build_depend>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
