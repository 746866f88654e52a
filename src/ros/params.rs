//! Node parameters: defaults in code, then ROS 2 params files (`<node>:` or `/**:` → `ros__parameters:`), then
//! `-p name:=value` overrides. Nested YAML maps become dotted names (`topics.camera`), as in ROS 2.
use super::args::RosArgs;
use crate::planning::Selection;
use ros2_client::ParameterValue;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NodeParams {
    /// safetensors weights (with the YAML sidecar).
    pub weights: String,
    /// Non-empty: run this preset with UNTRAINED seeded weights instead of `weights` (tests, demos).
    pub init_random_preset: String,
    pub device: String,
    /// libtorch intra-op threads per inference thread (0 = all cores, split between the two inference threads under
    /// `parallel_on_cpu` on a CPU). Set it lower when the node shares the machine with other busy processes.
    pub torch_threads: i64,
    /// Split each frame over two inference threads ([`crate::model::config::RuntimeConfig::parallel_on_cpu`]).
    pub parallel_on_cpu: bool,
    pub num_candidates: i64,
    pub ddim_steps: i64,
    pub eta: f64,
    pub seed: i64,
    pub safety_rule: bool,
    pub safety_lambda: f64,
    /// random | medoid | mean
    pub selection: String,
    /// An input older than this (s) makes the node brake and report ERROR.
    pub input_timeout_s: f64,
    /// A plan whose sensor data is older than this (s) is not applied: the control loop brakes and reports ERROR.
    pub plan_timeout_s: f64,
    /// Refuse run-time changes of the safety parameters (safety_rule, safety_lambda, input_timeout_s,
    /// plan_timeout_s); they are then read-only after start-up.
    pub lock_safety_parameters: bool,
    /// Approximate-time pairing of camera and LiDAR: max stamp difference (s) and queue size per topic.
    pub sync_slop_s: f64,
    pub sync_queue_size: i64,
    /// The sensor rate the node is expected to keep up with (diagnostics compare against it).
    pub expected_rate_hz: f64,
    /// Watchdog / fail-safe period.
    pub control_rate_hz: f64,
    /// Frame of the published trajectories (REP-103).
    pub base_frame: String,
    /// Frames accepted for a target point that needs no transform.
    pub vehicle_frames: Vec<String>,
    /// Frames accepted for a target point / route given in world coordinates (transformed with odometry).
    pub world_frames: Vec<String>,
    pub hardware_id: String,
    pub use_sim_time: bool,
    /// LiDAR → base_link: [x, y, z, roll, pitch, yaw] (m, rad).
    #[serde(rename = "lidar.extrinsics")]
    pub lidar_extrinsics: Vec<f64>,
    /// The LiDAR's frame: clouds in it use `lidar.extrinsics` unless TF places it; clouds in a frame TF does not
    /// place in a vehicle frame are malformed.
    #[serde(rename = "lidar.frame_id")]
    pub lidar_frame: String,
    /// The camera's frame, checked the same way (the model sees the image as it is; TF only reports the mount).
    #[serde(rename = "camera.frame_id")]
    pub camera_frame: String,
    #[serde(rename = "lidar.merge_previous_sweep")]
    pub lidar_merge_previous_sweep: bool,
    /// TF++'s creep override: after this long standing still (s, by the sensor stamps) drive on for 1 s unless
    /// something is right ahead; 0 turns it off.
    pub creep_after_s: f64,
    /// Metres driven before a standstill's creep clock restarts (0 = TF++: any frame above 0.1 m/s).
    pub creep_reset_m: f64,
    /// The back-off from what holds the car (`planning::creep`): seconds of throttle without moving before it
    /// reverses, and how long it reverses. A back-off of 0 s is TF++'s creep alone; a pinned time of 0 keeps only the
    /// back-off from a blocked creep.
    pub creep_pinned_s: f64,
    pub creep_back_off_s: f64,
    /// TF++ RoutePlanner distances (m).
    #[serde(rename = "route.min_distance")]
    pub route_min_distance: f64,
    #[serde(rename = "route.max_distance")]
    pub route_max_distance: f64,
    /// Per-topic size caps: larger messages are counted as malformed and dropped before they are queued.
    #[serde(rename = "limits.camera_max_pixels")]
    pub camera_max_pixels: i64,
    #[serde(rename = "limits.lidar_max_points")]
    pub lidar_max_points: i64,
    #[serde(rename = "limits.route_max_points")]
    pub route_max_points: i64,
    /// Configure and activate at start-up (rclcpp's lifecycle nodes wait, unconfigured, for a manager: `false`).
    pub autostart: bool,
    /// The hard-case recorder (`ros::recorder`): rosbag2 segments around high σ²_s, safety-rule and fail-safe brakes,
    /// and `~/snapshot` calls.
    #[serde(rename = "recorder.enabled")]
    pub recorder_enabled: bool,
    #[serde(rename = "recorder.directory")]
    pub recorder_directory: String,
    #[serde(rename = "recorder.pre_seconds")]
    pub recorder_pre_s: f64,
    #[serde(rename = "recorder.post_seconds")]
    pub recorder_post_s: f64,
    #[serde(rename = "recorder.max_buffer_mb")]
    pub recorder_max_buffer_mb: i64,
    #[serde(rename = "recorder.max_disk_mb")]
    pub recorder_max_disk_mb: i64,
    #[serde(rename = "recorder.sigma_threshold")]
    pub recorder_sigma_threshold: f64,
    /// delete_oldest | stop
    #[serde(rename = "recorder.on_disk_full")]
    pub recorder_on_disk_full: String,
    /// TEST ONLY: listen on `~/test_only/inject_fault` (std_msgs/String) for injected stalls, errors and panics.
    #[serde(rename = "test_only.fault_injection")]
    pub test_fault_injection: bool,
    #[serde(rename = "topics.camera")]
    pub topic_camera: String,
    #[serde(rename = "topics.lidar")]
    pub topic_lidar: String,
    #[serde(rename = "topics.target_point")]
    pub topic_target_point: String,
    #[serde(rename = "topics.route")]
    pub topic_route: String,
    #[serde(rename = "topics.speed")]
    pub topic_speed: String,
    /// TF++'s driving command (std_msgs/Int8, a CARLA road-option code), for a model that reads it.
    #[serde(rename = "topics.command")]
    pub topic_command: String,
    #[serde(rename = "topics.odometry")]
    pub topic_odometry: String,
    /// The control output: carla-ros-bridge's control topic for the `ego_vehicle` role by default.
    #[serde(rename = "topics.control")]
    pub topic_control: String,
}

impl Default for NodeParams {
    fn default() -> Self {
        Self {
            weights: "weights/lite_lamps.safetensors".into(),
            init_random_preset: String::new(),
            device: "cpu".into(),
            torch_threads: 0,
            parallel_on_cpu: true,
            num_candidates: 128,
            ddim_steps: 2,
            eta: 0.0,
            seed: 0,
            safety_rule: true,
            safety_lambda: 0.4,
            selection: "random".into(),
            input_timeout_s: 0.5,
            plan_timeout_s: 0.3,
            lock_safety_parameters: true,
            sync_slop_s: 0.03,
            sync_queue_size: 10,
            expected_rate_hz: 20.0,
            control_rate_hz: 20.0,
            base_frame: "base_link".into(),
            vehicle_frames: vec!["base_link".into(), "ego_vehicle".into()],
            world_frames: vec!["map".into(), "odom".into()],
            hardware_id: "endfuser".into(),
            use_sim_time: false,
            lidar_extrinsics: vec![0.0, 0.0, 2.5, 0.0, 0.0, 0.0],
            lidar_frame: "ego_vehicle/lidar".into(),
            camera_frame: "ego_vehicle/rgb_front".into(),
            lidar_merge_previous_sweep: false,
            creep_after_s: 55.0,
            creep_reset_m: 0.0,
            creep_pinned_s: 2.0,
            creep_back_off_s: 2.0,
            route_min_distance: 7.5,
            route_max_distance: 50.0,
            camera_max_pixels: 4_194_304,
            lidar_max_points: 500_000,
            route_max_points: 100_000,
            autostart: true,
            recorder_enabled: false,
            recorder_directory: "recordings".into(),
            recorder_pre_s: 5.0,
            recorder_post_s: 2.0,
            recorder_max_buffer_mb: 512,
            recorder_max_disk_mb: 4096,
            recorder_sigma_threshold: 0.3,
            recorder_on_disk_full: "delete_oldest".into(),
            test_fault_injection: false,
            topic_camera: "/carla/ego_vehicle/rgb_front/image".into(),
            topic_lidar: "/carla/ego_vehicle/lidar".into(),
            topic_target_point: "~/target_point".into(),
            topic_route: "/carla/ego_vehicle/waypoints".into(),
            topic_speed: "/carla/ego_vehicle/speedometer".into(),
            topic_command: "~/command".into(),
            topic_odometry: "/carla/ego_vehicle/odometry".into(),
            topic_control: "/carla/ego_vehicle/vehicle_control_cmd".into(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ParamsError {
    #[error("params file {path}: {msg}")]
    File { path: String, msg: String },
    #[error("parameter {0}")]
    Invalid(String),
}

fn flatten(prefix: &str, v: &serde_yaml::Value, out: &mut serde_yaml::Mapping) {
    match v {
        serde_yaml::Value::Mapping(m) => {
            for (k, v) in m {
                let k = k.as_str().map(String::from).unwrap_or_else(|| format!("{k:?}"));
                let name = if prefix.is_empty() { k } else { format!("{prefix}.{k}") };
                flatten(&name, v, out);
            }
        }
        other => {
            out.insert(serde_yaml::Value::String(prefix.to_string()), other.clone());
        }
    }
}

/// Resolve parameters of type `T` for node `node_name` (fully qualified `fq_name`): `T::default()`, then the
/// params files in order (`/**`, the node name or its fully qualified name), then `-p` overrides; `validate` runs on
/// every stage so an error names the file it came from.
pub fn load_params<T: Serialize + serde::de::DeserializeOwned + Default>(args: &RosArgs, node_name: &str, fq_name: &str, validate: fn(&T) -> Result<(), ParamsError>) -> Result<T, ParamsError> {
    let from_flat = |flat: &serde_yaml::Mapping| -> Result<T, ParamsError> {
        let p: T = serde_yaml::from_value(serde_yaml::Value::Mapping(flat.clone())).map_err(|e| ParamsError::Invalid(e.to_string()))?;
        validate(&p)?;
        Ok(p)
    };
    let mut flat = serde_yaml::Mapping::new();
    flatten("", &serde_yaml::to_value(T::default()).unwrap(), &mut flat);
    for path in &args.params_files {
        let err = |msg: String| ParamsError::File { path: path.display().to_string(), msg };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let doc: serde_yaml::Value = serde_yaml::from_str(&text).map_err(|e| err(e.to_string()))?;
        let map = doc.as_mapping().ok_or_else(|| err("top level must be a map of node names".into()))?;
        let mut matched = false;
        for (k, v) in map {
            let key = k.as_str().unwrap_or("");
            if key == "/**" || key == node_name || key == fq_name || key.trim_start_matches('/') == fq_name.trim_start_matches('/') {
                let p = v.get("ros__parameters").ok_or_else(|| err(format!("`{key}` has no ros__parameters")))?;
                flatten("", p, &mut flat);
                matched = true;
            }
        }
        if !matched {
            log::warn!("params file {} has no section for `{fq_name}` or `/**`", path.display());
        }
        from_flat(&flat).map_err(|e| err(e.to_string()))?;
    }
    for (name, value) in &args.params {
        flat.insert(serde_yaml::Value::String(name.clone()), value.clone());
    }
    from_flat(&flat)
}

impl NodeParams {
    /// Resolve the parameters for node `node_name` (fully qualified `fq_name`) from files and overrides.
    pub fn load(args: &RosArgs, node_name: &str, fq_name: &str) -> Result<Self, ParamsError> {
        load_params(args, node_name, fq_name, Self::validate)
    }

    /// Every contract in [`SPECS`], then the relations between parameters.
    pub fn validate(&self) -> Result<(), ParamsError> {
        let values = self.values();
        for spec in SPECS {
            let v = values.get(spec.name).ok_or_else(|| ParamsError::Invalid(format!("{} has no contract value", spec.name)))?;
            spec.check(v).map_err(ParamsError::Invalid)?;
        }
        if values.len() != SPECS.len() {
            let missing: Vec<&String> = values.keys().filter(|k| spec(k).is_none()).collect();
            return Err(ParamsError::Invalid(format!("parameters without a contract: {missing:?}")));
        }
        if self.route_min_distance >= self.route_max_distance {
            return Err(ParamsError::Invalid(format!("route.min_distance={} must be below route.max_distance={}", self.route_min_distance, self.route_max_distance)));
        }
        Ok(())
    }

    /// Every parameter as a ROS value, by its dotted name.
    pub fn values(&self) -> BTreeMap<String, ParameterValue> {
        let mut flat = serde_yaml::Mapping::new();
        flatten("", &serde_yaml::to_value(self).expect("NodeParams serialises"), &mut flat);
        flat.iter().map(|(k, v)| (k.as_str().unwrap_or_default().to_string(), to_ros_value(v))).collect()
    }

    /// Every parameter's value as YAML text (a recorded segment's metadata).
    pub fn as_strings(&self) -> BTreeMap<String, String> {
        let mut flat = serde_yaml::Mapping::new();
        flatten("", &serde_yaml::to_value(self).expect("NodeParams serialises"), &mut flat);
        flat.iter().map(|(k, v)| (k.as_str().unwrap_or_default().to_string(), serde_yaml::to_string(v).unwrap_or_default().trim_end().to_string())).collect()
    }

    /// The parameters with `changes` applied, each checked against its contract, then all together; the first
    /// refusal names the parameter. Nothing is changed on error.
    /// `reload_allowed`: the node is not active, so a `reload` parameter may change (for the next configure).
    pub fn with_changes(&self, changes: &[(String, ParameterValue)], lock_safety: bool, reload_allowed: bool) -> Result<Self, (usize, String)> {
        let mut flat = serde_yaml::Mapping::new();
        flatten("", &serde_yaml::to_value(self).expect("NodeParams serialises"), &mut flat);
        for (i, (name, value)) in changes.iter().enumerate() {
            let s = spec(name).ok_or_else(|| (i, format!("parameter `{name}` is not declared")))?;
            if s.reload && !reload_allowed {
                return Err((i, format!("parameter `{name}` is read-only while the node is active: it needs a reload (deactivate, set it, then cleanup and configure)")));
            }
            if !s.dynamic && !s.reload {
                return Err((i, format!("parameter `{name}` is read-only (read at start-up only)")));
            }
            if s.safety && lock_safety {
                return Err((i, format!("parameter `{name}` is read-only: safety parameters are locked (start the node with lock_safety_parameters:=false to tune them)")));
            }
            s.check(value).map_err(|e| (i, e))?;
            flat.insert(serde_yaml::Value::String(name.clone()), from_ros_value(value));
        }
        let p: Self = serde_yaml::from_value(serde_yaml::Value::Mapping(flat)).map_err(|e| (0, e.to_string()))?;
        p.validate().map_err(|e| (0, e.to_string()))?;
        Ok(p)
    }
}

/// A parameter's type and range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Contract {
    Bool,
    Int { min: i64, max: i64 },
    /// Finite, within [min, max].
    Double { min: f64, max: f64 },
    /// One of `choices` when given; non-empty unless `may_be_empty`.
    Str { choices: &'static [&'static str], may_be_empty: bool },
    /// Exactly `len` finite numbers.
    Doubles { len: usize },
    /// Non-empty names.
    Strings,
}

/// One parameter's contract: `dynamic` ones may change at run time, `safety` ones only while unlocked, `reload`
/// ones (what the model is built from) only while the node is not active, taken at the next lifecycle configure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamSpec {
    pub name: &'static str,
    pub contract: Contract,
    pub dynamic: bool,
    pub safety: bool,
    pub reload: bool,
    pub description: &'static str,
}

const fn p(name: &'static str, contract: Contract, description: &'static str) -> ParamSpec {
    ParamSpec { name, contract, dynamic: false, safety: false, reload: false, description }
}
const fn dynamic(name: &'static str, contract: Contract, description: &'static str) -> ParamSpec {
    ParamSpec { name, contract, dynamic: true, safety: false, reload: false, description }
}
const fn safety(name: &'static str, contract: Contract, description: &'static str) -> ParamSpec {
    ParamSpec { name, contract, dynamic: true, safety: true, reload: false, description }
}
const fn reload(name: &'static str, contract: Contract, description: &'static str) -> ParamSpec {
    ParamSpec { name, contract, dynamic: false, safety: false, reload: true, description }
}
const ANY_STR: Contract = Contract::Str { choices: &[], may_be_empty: false };
const TOPIC: Contract = ANY_STR;

/// The one table of parameter contracts: start-up validation, run-time sets and `describe_parameters` read it.
/// The caps keep every allocation the parameters size (N candidates × S steps, image and cloud buffers) bounded.
pub const SPECS: &[ParamSpec] = &[
    reload("weights", ANY_STR, "safetensors weights (with the YAML sidecar beside them)"),
    reload("init_random_preset", Contract::Str { choices: &[], may_be_empty: true }, "a model preset (lite, tfpp, ...): run it with UNTRAINED seeded weights instead of `weights` (tests, demos)"),
    reload("device", ANY_STR, "cpu | cuda | cuda:N"),
    reload("torch_threads", Contract::Int { min: 0, max: 256 }, "libtorch intra-op threads per inference thread; 0 = all cores, shared between the two under parallel_on_cpu on a CPU"),
    reload("parallel_on_cpu", Contract::Bool, "CPU: the backbone's two branches and two halves of the candidates side by side on two inference threads (lite; tfpp runs faster without)"),
    dynamic("num_candidates", Contract::Int { min: 2, max: 1024 }, "trajectory candidates N (the variance needs 2)"),
    dynamic("ddim_steps", Contract::Int { min: 1, max: 100 }, "DDIM steps S"),
    dynamic("eta", Contract::Double { min: 0.0, max: 1.0 }, "DDIM eta (0 = deterministic)"),
    reload("seed", Contract::Int { min: 0, max: i32::MAX as i64 }, "noise seed, mixed with each frame's sensor stamp (a replay draws the same noise)"),
    safety("safety_rule", Contract::Bool, "brake when the speed variance exceeds safety_lambda"),
    safety("safety_lambda", Contract::Double { min: 0.0, max: 100.0 }, "brake threshold on the speed variance, (m/s)^2"),
    dynamic("selection", Contract::Str { choices: &["random", "medoid", "mean"], may_be_empty: false }, "which candidate is followed"),
    safety("input_timeout_s", Contract::Double { min: 0.02, max: 10.0 }, "an input older than this (s) brakes and reports ERROR"),
    safety("plan_timeout_s", Contract::Double { min: 0.02, max: 10.0 }, "a plan whose sensor data is older than this (s) brakes and reports ERROR"),
    p("lock_safety_parameters", Contract::Bool, "safety parameters are read-only at run time"),
    p("sync_slop_s", Contract::Double { min: 0.0, max: 1.0 }, "camera/LiDAR approximate-time window (s)"),
    p("sync_queue_size", Contract::Int { min: 1, max: 100 }, "camera/LiDAR pairing queue per topic"),
    p("expected_rate_hz", Contract::Double { min: 0.1, max: 1000.0 }, "sensor rate diagnostics compare against"),
    p("control_rate_hz", Contract::Double { min: 1.0, max: 1000.0 }, "control loop (fail-safe) rate"),
    p("base_frame", ANY_STR, "frame of the published trajectories (REP-103)"),
    p("vehicle_frames", Contract::Strings, "target-point frames that need no transform"),
    p("world_frames", Contract::Strings, "target-point / route frames transformed with odometry"),
    p("hardware_id", ANY_STR, "diagnostics hardware_id"),
    p("use_sim_time", Contract::Bool, "stamp outputs with /clock; a stopped or backwards /clock makes the inputs stale"),
    p("lidar.extrinsics", Contract::Doubles { len: 6 }, "LiDAR -> base_link x, y, z, roll, pitch, yaw (m, rad)"),
    p("lidar.frame_id", ANY_STR, "the LiDAR frame; TF's mount of it wins over lidar.extrinsics"),
    p("camera.frame_id", ANY_STR, "the camera frame"),
    p("lidar.merge_previous_sweep", Contract::Bool, "merge the previous half sweep, moved by odometry"),
    reload("creep_after_s", Contract::Double { min: 0.0, max: 3600.0 }, "TF++ creep after standing this long (s); 0 = off"),
    reload("creep_reset_m", Contract::Double { min: 0.0, max: 1000.0 }, "metres driven before the creep clock restarts"),
    reload("creep_pinned_s", Contract::Double { min: 0.0, max: 60.0 }, "held this long (s) with the throttle on -> back off; 0 = off"),
    reload("creep_back_off_s", Contract::Double { min: 0.0, max: 10.0 }, "back-off: reverse this long (s) unless points are behind; 0 = TF++"),
    p("route.min_distance", Contract::Double { min: 0.0, max: 1000.0 }, "TF++ route planner min distance (m)"),
    p("route.max_distance", Contract::Double { min: 0.0, max: 10000.0 }, "TF++ route planner max distance (m)"),
    p("limits.camera_max_pixels", Contract::Int { min: 1, max: crate::preprocess::image::MAX_IMAGE_SIDE as i64 * crate::preprocess::image::MAX_IMAGE_SIDE as i64 }, "larger images are malformed"),
    p("limits.lidar_max_points", Contract::Int { min: 1, max: crate::preprocess::lidar::MAX_POINTS as i64 }, "larger clouds are malformed"),
    p("limits.route_max_points", Contract::Int { min: 1, max: 1_000_000 }, "longer routes are malformed"),
    p("autostart", Contract::Bool, "configure and activate at start-up; false: wait, unconfigured, for a lifecycle manager"),
    p("recorder.enabled", Contract::Bool, "the hard-case recorder (README: Recorder)"),
    p("recorder.directory", ANY_STR, "segment directory"),
    p("recorder.pre_seconds", Contract::Double { min: 0.0, max: 120.0 }, "seconds before the first trigger"),
    p("recorder.post_seconds", Contract::Double { min: 0.0, max: 120.0 }, "seconds after the last trigger"),
    p("recorder.max_buffer_mb", Contract::Int { min: 8, max: 65536 }, "ring buffer, oldest dropped first, and a segment's cap (MB)"),
    p("recorder.max_disk_mb", Contract::Int { min: 8, max: 100_000_000 }, "bound over all segments (MB)"),
    p("recorder.sigma_threshold", Contract::Double { min: 0.0, max: 1000.0 }, "σ²_s that triggers a segment, (m/s)^2"),
    p("recorder.on_disk_full", Contract::Str { choices: &["delete_oldest", "stop"], may_be_empty: false }, "at max_disk_mb: delete the oldest, or stop (ERROR)"),
    p("test_only.fault_injection", Contract::Bool, "TEST ONLY: accept injected stalls, errors and panics on ~/test_only/inject_fault"),
    p("topics.camera", TOPIC, "sensor_msgs/Image"),
    p("topics.lidar", TOPIC, "sensor_msgs/PointCloud2"),
    p("topics.target_point", TOPIC, "geometry_msgs/PointStamped"),
    p("topics.route", TOPIC, "nav_msgs/Path"),
    p("topics.speed", TOPIC, "std_msgs/Float32"),
    p("topics.command", TOPIC, "std_msgs/Int8, latched: TF++'s driving command (CARLA road-option code), for a model with use_discrete_command"),
    p("topics.odometry", TOPIC, "nav_msgs/Odometry"),
    p("topics.control", TOPIC, "output: carla_msgs/CarlaEgoVehicleControl"),
];

/// The parameter table of the README, from [`SPECS`] and the defaults (a test keeps the README equal to it).
pub fn markdown_table() -> String {
    let defaults = NodeParams::default().values();
    let mut out = String::from("| parameter | type and range | default | run time | what it does |\n|---|---|---|---|---|\n");
    for s in SPECS {
        let range = match s.contract {
            Contract::Bool => "bool".to_string(),
            Contract::Int { min, max } => format!("int [{min}, {max}]"),
            Contract::Double { min, max } => format!("double [{min}, {max}]"),
            Contract::Str { choices, .. } if !choices.is_empty() => format!("string: {}", choices.iter().map(|c| if c.is_empty() { "\"\"".to_string() } else { c.to_string() }).collect::<Vec<_>>().join(" \\| ")),
            Contract::Str { .. } => "string".to_string(),
            Contract::Doubles { len } => format!("{len} doubles"),
            Contract::Strings => "string list".to_string(),
        };
        let default = match &defaults[s.name] {
            ParameterValue::String(v) if v.is_empty() => "\"\"".to_string(),
            ParameterValue::String(v) => format!("`{v}`"),
            ParameterValue::Boolean(b) => b.to_string(),
            ParameterValue::Integer(i) => i.to_string(),
            ParameterValue::Double(x) => format!("{x:?}"),
            ParameterValue::DoubleArray(v) => format!("{v:?}"),
            ParameterValue::StringArray(v) => format!("{v:?}").replace('"', ""),
            other => format!("{other:?}"),
        };
        let when = match (s.dynamic, s.safety, s.reload) {
            (_, _, true) => "reload (not while active)",
            (false, _, _) => "start-up",
            (true, false, _) => "dynamic",
            (true, true, _) => "safety (locked by default)",
        };
        out += &format!("| `{}` | {range} | {default} | {when} | {} |\n", s.name, s.description.replace('|', "\\|"));
    }
    out
}

pub fn spec(name: &str) -> Option<&'static ParamSpec> {
    SPECS.iter().find(|s| s.name == name)
}

fn type_name(v: &ParameterValue) -> &'static str {
    match v {
        ParameterValue::NotSet => "not set",
        ParameterValue::Boolean(_) => "bool",
        ParameterValue::Integer(_) => "integer",
        ParameterValue::Double(_) => "double",
        ParameterValue::String(_) => "string",
        ParameterValue::ByteArray(_) => "byte array",
        ParameterValue::BooleanArray(_) => "bool array",
        ParameterValue::IntegerArray(_) => "integer array",
        ParameterValue::DoubleArray(_) => "double array",
        ParameterValue::StringArray(_) => "string array",
    }
}

impl ParamSpec {
    /// The value's type must be the contract's (as rclcpp: an integer is no double) and in range.
    pub fn check(&self, v: &ParameterValue) -> Result<(), String> {
        let n = self.name;
        let wrong = |want: &str| Err(format!("parameter `{n}` is {want}, got {}", type_name(v)));
        match (self.contract, v) {
            (_, ParameterValue::NotSet) => Err(format!("parameter `{n}` cannot be unset")),
            (Contract::Bool, ParameterValue::Boolean(_)) => Ok(()),
            (Contract::Bool, _) => wrong("a bool"),
            (Contract::Int { min, max }, ParameterValue::Integer(i)) => {
                if (min..=max).contains(i) {
                    Ok(())
                } else {
                    Err(format!("parameter `{n}`={i} is outside [{min}, {max}]"))
                }
            }
            (Contract::Int { .. }, _) => wrong("an integer"),
            (Contract::Double { min, max }, ParameterValue::Double(x)) => {
                if x.is_finite() && *x >= min && *x <= max {
                    Ok(())
                } else {
                    Err(format!("parameter `{n}`={x} is outside [{min}, {max}] or not finite"))
                }
            }
            (Contract::Double { .. }, _) => wrong("a double"),
            (Contract::Str { choices, may_be_empty }, ParameterValue::String(s)) => {
                if s.is_empty() && !may_be_empty {
                    Err(format!("parameter `{n}` cannot be empty"))
                } else if !choices.is_empty() && !choices.contains(&s.as_str()) {
                    Err(format!("parameter `{n}`=`{s}` must be one of {choices:?}"))
                } else {
                    Ok(())
                }
            }
            (Contract::Str { .. }, _) => wrong("a string"),
            (Contract::Doubles { len }, ParameterValue::DoubleArray(x)) => {
                if x.len() == len && x.iter().all(|v| v.is_finite()) {
                    Ok(())
                } else {
                    Err(format!("parameter `{n}` needs {len} finite numbers, got {x:?}"))
                }
            }
            (Contract::Doubles { .. }, _) => wrong("a double array"),
            (Contract::Strings, ParameterValue::StringArray(x)) => {
                if !x.is_empty() && x.iter().all(|s| !s.is_empty()) {
                    Ok(())
                } else {
                    Err(format!("parameter `{n}` needs one or more non-empty names"))
                }
            }
            (Contract::Strings, _) => wrong("a string array"),
        }
    }

    /// `ParameterDescriptor` with the type, the range, `read_only`, and the choices as additional constraints.
    /// `reload_allowed`: the node is not active, so a `reload` parameter is writable now.
    pub fn descriptor(&self, lock_safety: bool, reload_allowed: bool) -> ros2_client::parameters::raw::ParameterDescriptor {
        use ros2_client::parameters::raw::{FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType as T};
        let (ty, ints, floats, extra) = match self.contract {
            Contract::Bool => (T::BOOL, vec![], vec![], String::new()),
            Contract::Int { min, max } => (T::INTEGER, vec![IntegerRange { from_value: min, to_value: max, step: 0 }], vec![], String::new()),
            Contract::Double { min, max } => (T::DOUBLE, vec![], vec![FloatingPointRange { from_value: min, to_value: max, step: 0.0 }], "finite".into()),
            Contract::Str { choices, .. } if !choices.is_empty() => (T::STRING, vec![], vec![], format!("one of: {}", choices.join(", "))),
            Contract::Str { .. } => (T::STRING, vec![], vec![], "non-empty".into()),
            Contract::Doubles { len } => (T::DOUBLE_ARRAY, vec![], vec![], format!("{len} finite numbers")),
            Contract::Strings => (T::STRING_ARRAY, vec![], vec![], "non-empty names".into()),
        };
        let extra = match (self.reload, extra.is_empty()) {
            (false, _) => extra,
            (true, true) => "needs a reload: writable only while not active, taken at the next configure".into(),
            (true, false) => format!("{extra}; needs a reload: writable only while not active, taken at the next configure"),
        };
        ParameterDescriptor {
            name: self.name.into(),
            r#type: ty,
            description: self.description.into(),
            additional_constraints: extra,
            read_only: !(self.dynamic || (self.reload && reload_allowed)) || (self.safety && lock_safety),
            dynamic_typing: false,
            floating_point_range: floats,
            integer_range: ints,
        }
    }
}

/// A YAML scalar or list as a ROS parameter value (ints stay integers, as ROS parses `-p` values).
pub fn to_ros_value(v: &serde_yaml::Value) -> ParameterValue {
    use serde_yaml::Value as Y;
    match v {
        Y::Bool(b) => ParameterValue::Boolean(*b),
        Y::Number(n) => match n.as_i64() {
            Some(i) => ParameterValue::Integer(i),
            None => ParameterValue::Double(n.as_f64().unwrap_or(f64::NAN)),
        },
        Y::String(s) => ParameterValue::String(s.clone()),
        Y::Sequence(s) if s.iter().all(|x| x.is_number()) => ParameterValue::DoubleArray(s.iter().filter_map(|x| x.as_f64()).collect()),
        Y::Sequence(s) if s.iter().all(|x| x.is_string()) => ParameterValue::StringArray(s.iter().filter_map(|x| x.as_str().map(String::from)).collect()),
        _ => ParameterValue::NotSet,
    }
}

fn from_ros_value(v: &ParameterValue) -> serde_yaml::Value {
    use serde_yaml::Value as Y;
    match v {
        ParameterValue::NotSet => Y::Null,
        ParameterValue::Boolean(b) => Y::Bool(*b),
        ParameterValue::Integer(i) => Y::from(*i),
        ParameterValue::Double(x) => Y::from(*x),
        ParameterValue::String(s) => Y::String(s.clone()),
        ParameterValue::ByteArray(b) => Y::Sequence(b.iter().map(|x| Y::from(*x)).collect()),
        ParameterValue::BooleanArray(b) => Y::Sequence(b.iter().map(|x| Y::Bool(*x)).collect()),
        ParameterValue::IntegerArray(a) => Y::Sequence(a.iter().map(|x| Y::from(*x)).collect()),
        ParameterValue::DoubleArray(a) => Y::Sequence(a.iter().map(|x| Y::from(*x)).collect()),
        ParameterValue::StringArray(a) => Y::Sequence(a.iter().map(|x| Y::String(x.clone())).collect()),
    }
}

/// Parameters that can change at run time; the inference thread applies them between frames, the control loop
/// reads the timeouts every period.
#[derive(Debug, Clone, PartialEq)]
pub struct Dynamic {
    pub safety_rule: bool,
    pub safety_lambda: f64,
    pub selection: Selection,
    pub num_candidates: i64,
    pub ddim_steps: i64,
    pub eta: f64,
    pub input_timeout_s: f64,
    pub plan_timeout_s: f64,
}

impl Dynamic {
    /// From parameters that passed their contracts (so `selection` parses).
    pub fn from_params(p: &NodeParams) -> Self {
        Self {
            safety_rule: p.safety_rule,
            safety_lambda: p.safety_lambda,
            selection: p.selection.parse().unwrap_or(Selection::Random),
            num_candidates: p.num_candidates,
            ddim_steps: p.ddim_steps,
            eta: p.eta,
            input_timeout_s: p.input_timeout_s,
            plan_timeout_s: p.plan_timeout_s,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_then_overrides_with_nested_names() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("p.yaml");
        std::fs::write(
            &f,
            "/**:\n  ros__parameters:\n    safety_lambda: 0.3\n    topics:\n      camera: /cam\nendfuser:\n  ros__parameters:\n    num_candidates: 64\nother_node:\n  ros__parameters:\n    num_candidates: 3\n",
        )
        .unwrap();
        let args = RosArgs { params_files: vec![f.clone()], params: vec![("selection".into(), "medoid".into())], ..Default::default() };
        let p = NodeParams::load(&args, "endfuser", "/endfuser").unwrap();
        assert_eq!(p.safety_lambda, 0.3);
        assert_eq!(p.topic_camera, "/cam");
        assert_eq!(p.num_candidates, 64);
        assert_eq!(p.selection, "medoid");
        assert_eq!(p.topic_lidar, "/carla/ego_vehicle/lidar", "untouched defaults stay");

        std::fs::write(&f, "/**:\n  ros__parameters:\n    safety_lamda: 0.3\n").unwrap();
        let e = NodeParams::load(&args, "endfuser", "/endfuser").unwrap_err().to_string();
        assert!(e.contains("p.yaml") && e.contains("safety_lamda"), "{e}");
        let args = RosArgs { params: vec![("ddim_steps".into(), 0.into())], ..Default::default() };
        assert!(NodeParams::load(&args, "endfuser", "/endfuser").unwrap_err().to_string().contains("ddim_steps"));
    }

    #[test]
    fn readme_parameter_table_is_the_contract_table() {
        let readme = std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md")).unwrap();
        let table = markdown_table();
        assert!(readme.contains(&table), "README.md's parameter table differs from params::SPECS; paste this:\n{table}");
    }

    #[test]
    fn shipped_params_file_is_valid() {
        let f = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("params/endfuser.yaml");
        let args = RosArgs { params_files: vec![f], ..Default::default() };
        let p = NodeParams::load(&args, "endfuser", "/endfuser").unwrap();
        assert_eq!(p, NodeParams::default(), "params/endfuser.yaml documents the defaults");
    }
}
