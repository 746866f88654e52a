# carla_msgs/msg/CarlaEgoVehicleControl, the control carla-ros-bridge takes on
# /carla/<role_name>/vehicle_control_cmd: carla-ros-bridge's fields, names, types and order (so the wire format and
# the RIHS01 type hash are the same; comments do not enter either). Where carla-ros-bridge's carla_msgs is installed,
# that package serves instead of this one.
std_msgs/Header header
float32 throttle            # [0, 1]
float32 steer               # [-1, 1], positive = right (CARLA convention)
float32 brake               # [0, 1]
bool hand_brake
bool reverse
int32 gear
bool manual_gear_shift
