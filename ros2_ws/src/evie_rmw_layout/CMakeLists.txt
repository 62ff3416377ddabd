cmake_minimum_required(VERSION 3.8)
project(evie_rmw_layout C)

find_package(ament_cmake REQUIRED)
find_package(rmw REQUIRED)
find_package(rcutils REQUIRED)

# Compile and run src/rmw_layout.c over the rmw and rcutils headers this workspace builds
# against (a distribution install or the venv's wheels: whatever find_package found), and
# write what the compiler says the structs are, with the versions of the packages the
# headers came from. evie_ros_common.rmw_structs compares its ctypes structs with this file
# at start and refuses the rcl take on any difference.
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
