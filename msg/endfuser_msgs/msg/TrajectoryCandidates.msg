# One frame of EnDfuser output: the whole candidate set with its uncertainty.
# Frame: header.frame_id is the vehicle frame (base_link, REP-103: x forward, y left, z up);
# header.stamp is the stamp of the sensor frame the candidates were computed from.
std_msgs/Header header

uint32 num_candidates       # N
uint32 num_waypoints        # waypoints per candidate (8)
float32 waypoint_dt         # seconds between waypoints (0.25); waypoint 0 is at +waypoint_dt
# N x num_waypoints x 2 (x, y) metres in header.frame_id, row-major: [c0w0x, c0w0y, c0w1x, ...]
float32[] waypoints
float32[] speeds            # N, m/s: Algorithm 1, |wp1 - wp3| * 2
float32[] yaws              # N, degrees towards each candidate's aim waypoint, positive = left (REP-103)
int32 selected_index        # candidate that was followed; -1 when the mean trajectory was used

float32 speed_variance      # sigma^2_s, sample variance of speeds, (m/s)^2
float32 yaw_variance        # sigma^2_y, sample variance of yaws, deg^2
float32 speed_entropy       # entropy (nats) of the speeds in 0.5 m/s bins
uint32 speed_modes          # modes of a Gaussian KDE of the speeds (Scott's rule)
float32 lateral_variance    # variance (deg^2) of the bearing of each path's point at a fixed arc length
float32 lateral_arc_length  # that arc length, metres

bool safety_rule_enabled
float32 safety_lambda       # threshold on speed_variance, (m/s)^2
bool safety_brake           # the rule fired: desired speed forced to 0
float32 desired_speed       # m/s, after the safety rule

uint32 ddim_steps
float32 inference_time_ms   # preprocessing + model + planning
