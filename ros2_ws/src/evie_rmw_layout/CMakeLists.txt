cmake_minimum_required(VERSION 3.21)  # find_file(NO_CACHE)
project(evie_rmw_layout C)

find_package(ament_cmake REQUIRED)
find_package(rmw REQUIRED)
find_package(rcutils REQUIRED)

# Compile and run src/rmw_layout.c over the rmw and rcutils headers this workspace builds
# against (a distribution install or the venv's wheels: whatever find_package found), and
# write what the compiler says the structs are, with the versions of the packages the
# headers came from. evie_ros_common.rmw_structs compares its ctypes structs with this file
# at start and refuses the rcl take on any difference.
# Configure again (and so measure again) whenever the headers or the packages' versions
# change: an upgraded rmw then rewrites the file at the next colcon build.
get_target_property(rmw_includes rmw::rmw INTERFACE_INCLUDE_DIRECTORIES)
find_file(rmw_types_h rmw/types.h PATHS ${rmw_includes} NO_DEFAULT_PATH NO_CACHE)
if(NOT rmw_types_h)
  message(FATAL_ERROR "evie_rmw_layout: rmw/types.h is not under ${rmw_includes}")
endif()
set_property(DIRECTORY APPEND PROPERTY CMAKE_CONFIGURE_DEPENDS
  ${rmw_types_h} ${rmw_DIR}/../package.xml ${rcutils_DIR}/../package.xml)

try_run(run_result compile_ok
  ${CMAKE_CURRENT_BINARY_DIR}/probe
  ${CMAKE_CURRENT_SOURCE_DIR}/src/rmw_layout.c
  LINK_LIBRARIES rmw::rmw rcutils::rcutils
  COMPILE_OUTPUT_VARIABLE compile_output
  RUN_OUTPUT_VARIABLE layout)
if(NOT compile_ok)
  message(FATAL_ERROR "evie_rmw_layout: cannot compile against the rmw headers:\n"
    "${compile_output}")
endif()
if(NOT run_result EQUAL 0)
  message(FATAL_ERROR "evie_rmw_layout: the layout probe failed (${run_result}):\n${layout}")
endif()
string(STRIP "${layout}" layout)
file(WRITE ${CMAKE_CURRENT_BINARY_DIR}/rmw_layout.json
  "{\"format\": \"evie_rmw_layout\", \"version\": 1,\n"
  " \"rmw_version\": \"${rmw_VERSION}\", \"rcutils_version\": \"${rcutils_VERSION}\",\n"
  " \"compiler\": \"${CMAKE_C_COMPILER_ID} ${CMAKE_C_COMPILER_VERSION}\",\n"
  " \"layout\": ${layout}}\n")
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/rmw_layout.json DESTINATION share/${PROJECT_NAME})

ament_package()
