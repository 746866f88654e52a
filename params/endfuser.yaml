# endfuser node parameters (ROS 2 format). Pass with:
#   endfuser_node --ros-args --params-file params/endfuser.yaml [-p name:=value ...]
# These are the defaults. Reload parameters (weights, device, seed, creep_*, ...) may change only while the node is
# not active, for its next lifecycle configure. Dynamic at run time: num_candidates, ddim_steps, eta, selection, and, only with
# lock_safety_parameters: false, the safety parameters safety_rule, safety_lambda, input_timeout_s, plan_timeout_s.
# Every parameter has a type and a range (`describe_parameters` reports them); sets outside them are refused.
/**:
  ros__parameters:
    weights: weights/lite_lamps.safetensors
    init_random_preset: ""          # e.g. lite: UNTRAINED seeded weights, for tests only
    device: cpu                     # cpu | cuda | cuda:N
    torch_threads: 0                # libtorch intra-op threads per inference thread; 0 = all cores, shared
    parallel_on_cpu: true           # two inference threads: the backbone's two branches, two halves of the candidates (lite; false for tfpp)
    num_candidates: 128
    ddim_steps: 2
    eta: 0.0
    seed: 0
    safety_rule: true
    safety_lambda: 0.4              # brake when the speed variance exceeds this, (m/s)^2
    selection: random               # random | medoid | mean
    creep_after_s: 55.0             # TF++ creep: standing this long (s) -> 1 s at throttle 0.4 unless blocked; 0 = off
    creep_reset_m: 0.0              # metres driven before that clock restarts; 0 = TF++ (any motion above 0.1 m/s)
    creep_pinned_s: 2.0             # held this long with the throttle on (by what it hit) -> back off; 0 = off
    creep_back_off_s: 2.0           # back-off: reverse this long, wheels turned away from the plan; 0 = TF++
    input_timeout_s: 0.5            # older inputs -> brake + ERROR
    plan_timeout_s: 0.3             # a plan on sensor data older than this -> brake + ERROR (tfpp on CPU: ~2.5)
    lock_safety_parameters: true    # the four safety parameters are read-only at run time
    autostart: true                 # configure + activate at start-up; false: wait, unconfigured, for a lifecycle manager
    sync_slop_s: 0.03               # camera/LiDAR approximate-time window
    sync_queue_size: 10
    expected_rate_hz: 20.0
    control_rate_hz: 20.0
    base_frame: base_link
    vehicle_frames: [base_link, ego_vehicle]
    world_frames: [map, odom]
    hardware_id: endfuser
    use_sim_time: false
    lidar:
      extrinsics: [0.0, 0.0, 2.5, 0.0, 0.0, 0.0]   # LiDAR -> base_link x, y, z, roll, pitch, yaw (unless TF has it)
      frame_id: ego_vehicle/lidar   # TF's mount of this frame wins over extrinsics
      merge_previous_sweep: false
    camera:
      frame_id: ego_vehicle/rgb_front
    route:
      min_distance: 7.5
      max_distance: 50.0
    limits:                         # larger messages are counted as malformed and dropped
      camera_max_pixels: 4194304
      lidar_max_points: 500000
      route_max_points: 100000
    recorder:                       # hard cases to rosbag2 segments (README: Recorder)
      enabled: false
      directory: recordings
      pre_seconds: 5.0
      post_seconds: 2.0
      max_buffer_mb: 512
      max_disk_mb: 4096
      sigma_threshold: 0.3          # speed variance that triggers a segment, (m/s)^2
      on_disk_full: delete_oldest   # or stop
    test_only:
      fault_injection: false        # TEST ONLY: ~/test_only/inject_fault (stall/error/panic); never in a vehicle
    topics:
      camera: /carla/ego_vehicle/rgb_front/image
      lidar: /carla/ego_vehicle/lidar
      target_point: ~/target_point
      route: /carla/ego_vehicle/waypoints
      speed: /carla/ego_vehicle/speedometer
      command: ~/command              # std_msgs/Int8, read only by a model with use_discrete_command
      odometry: /carla/ego_vehicle/odometry
      control: /carla/ego_vehicle/vehicle_control_cmd   # output: carla_msgs/CarlaEgoVehicleControl
