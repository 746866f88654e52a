# Field-compatible with carla_msgs/CarlaEgoVehicleControl.
std_msgs/Header header
float32 throttle            # [0, 1]
float32 steer               # [-1, 1], positive = right (CARLA convention)
float32 brake               # [0, 1]
bool hand_brake
bool reverse
int32 gear
bool manual_gear_shift
