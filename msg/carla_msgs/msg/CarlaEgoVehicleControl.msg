# carla_msgs/msg/CarlaEgoVehicleControl, the control carla-ros-bridge takes on
# /carla/<role_name>/vehicle_control_cmd: its fields, for the peers and the type hash. A ROS 2 install gets the package
# itself from carla-ros-bridge; this folder is not built.
std_msgs/Header header
float32 throttle            # [0, 1]
float32 steer               # [-1, 1], positive = right (CARLA convention)
float32 brake               # [0, 1]
bool hand_brake
bool reverse
int32 gear
bool manual_gear_shift
