# Sourced (`source launch_scripts/ros_env.sh`): rclpy from the ROS 2 Jazzy wheels in the project venv plus msg/'s
# endfuser_msgs and carla_msgs from the prefix launch_scripts/setup_ros.sh builds (ENDFUSER_ROS_MSGS_PREFIX, default
# target/ros_msgs), on rmw_fastrtps_cpp. Sourcing it twice adds nothing twice. Returns 1, saying why, when a piece is
# missing.
_endfuser_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
_endfuser_venv="$_endfuser_root/.venv"
_endfuser_prefix="${ENDFUSER_ROS_MSGS_PREFIX:-$_endfuser_root/target/ros_msgs}"

_endfuser_prepend() {  # VAR DIR: DIR first in the colon list VAR, once
  case ":${!1:-}:" in
    *":$2:"*) ;;
    *) export "$1=$2${!1:+:${!1}}" ;;
  esac
}

if [ ! -d "$_endfuser_venv/share/rclpy" ] || [ ! -f "$_endfuser_prefix/share/endfuser_msgs/package.xml" ] \
   || [ ! -f "$_endfuser_prefix/share/carla_msgs/package.xml" ]; then
  echo "ros_env.sh: rclpy in $_endfuser_venv or the msg packages in $_endfuser_prefix missing: run launch_scripts/setup_ros.sh" >&2
  unset -f _endfuser_prepend; unset _endfuser_root _endfuser_venv _endfuser_prefix
  return 1
fi

# Libraries, first to last: the built messages' typesupport libraries (rclpy dlopens them by name), the wheels' (venv
# lib/), and the ros_*.libs folders auditwheel vendored into the wheels.
for _endfuser_d in "$_endfuser_venv"/lib/python3*/site-packages/ros_*.libs "$_endfuser_venv/lib" "$_endfuser_prefix/lib"; do
  [ -d "$_endfuser_d" ] && _endfuser_prepend LD_LIBRARY_PATH "$_endfuser_d"
done
for _endfuser_d in "$_endfuser_prefix"/lib/python3*/site-packages; do
  _endfuser_prepend PYTHONPATH "$_endfuser_d"
done
_endfuser_prepend AMENT_PREFIX_PATH "$_endfuser_venv"
_endfuser_prepend AMENT_PREFIX_PATH "$_endfuser_prefix"
# `python` is then the venv's, the one with rclpy.
_endfuser_prepend PATH "$_endfuser_venv/bin"
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
export ROS_VERSION=2 ROS_DISTRO="${ROS_DISTRO:-jazzy}"
# The wheels' ros_wheels_bootstrapper (a .pth) re-executes every venv python once to set LD_LIBRARY_PATH, in a
# random order; it is set above, so skip that.
export _ROS_WHEELS_BOOTSTRAP_COMPLETE=1
unset -f _endfuser_prepend; unset _endfuser_root _endfuser_venv _endfuser_prefix _endfuser_d
