# Source this file (bash) to use the EVIE workspace: the venv's ROS 2 Jazzy wheels, then the
# built ros2_ws overlay. Run scripts/setup.sh (or any make target) first.
_evie_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
export VIRTUAL_ENV="$_evie_root/.venv"
export PATH="$VIRTUAL_ENV/bin:$PATH"
# The wheels' ament index lives in the venv prefix (it has no local_setup.* files of its own).
export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export CMAKE_PREFIX_PATH="$VIRTUAL_ENV${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}"
# Keep DDS discovery on this host, whatever the shell inherited (a ROS setup elsewhere may
# have exported SUBNET); EVIE_DISCOVERY_RANGE=SUBNET (or OFF, SYSTEM_DEFAULT) asks for another.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${EVIE_DISCOVERY_RANGE:-LOCALHOST}"
# colcon's setup script warns that the venv prefix has no local_setup files: harmless.
# shellcheck disable=SC1091
. "$_evie_root/ros2_ws/install/setup.bash" 2>/dev/null
unset _evie_root
