//! Node parameters: defaults in code, then ROS 2 params files (`<node>:` or `/**:` → `ros__parameters:`), then
//! `-p name:=value` overrides. Nested YAML maps become dotted names (`topics.camera`), as in ROS 2.
use super::args::RosArgs;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NodeParams {
    /// safetensors weights (with the YAML sidecar).
    pub weights: String,
    /// Non-empty: run this preset with UNTRAINED seeded weights instead of `weights` (tests, demos).
    pub init_random_preset: String,
    pub device: String,
    /// libtorch intra-op threads for inference (0 = libtorch's default, all cores). Set it lower when the node
    /// shares the machine with other busy processes.
    pub torch_threads: i64,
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
    #[serde(rename = "lidar.merge_previous_sweep")]
    pub lidar_merge_previous_sweep: bool,
    /// TF++'s creep override: after this long standing still (s, by the sensor stamps) drive on for 1 s unless
    /// something is right ahead; 0 turns it off.
    pub creep_after_s: f64,
    /// Metres driven before a standstill's creep clock restarts (0 = TF++: any frame above 0.1 m/s).
    pub creep_reset_m: f64,
    /// TF++ RoutePlanner distances (m).
    #[serde(rename = "route.min_distance")]
    pub route_min_distance: f64,
    #[serde(rename = "route.max_distance")]
    pub route_max_distance: f64,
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
    #[serde(rename = "topics.odometry")]
    pub topic_odometry: String,
}

impl Default for NodeParams {
    fn default() -> Self {
        Self {
            weights: "weights/lite.safetensors".into(),
            init_random_preset: String::new(),
            device: "cpu".into(),
            torch_threads: 0,
            num_candidates: 128,
            ddim_steps: 2,
            eta: 0.0,
            seed: 0,
            safety_rule: true,
            safety_lambda: 0.4,
            selection: "random".into(),
            input_timeout_s: 0.5,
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
            lidar_merge_previous_sweep: false,
            creep_after_s: 55.0,
            creep_reset_m: 0.0,
            route_min_distance: 7.5,
            route_max_distance: 50.0,
            topic_camera: "/carla/ego_vehicle/rgb_front/image".into(),
            topic_lidar: "/carla/ego_vehicle/lidar".into(),
            topic_target_point: "~/target_point".into(),
            topic_route: "/carla/ego_vehicle/waypoints".into(),
            topic_speed: "/carla/ego_vehicle/speedometer".into(),
            topic_odometry: "/carla/ego_vehicle/odometry".into(),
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

    pub fn validate(&self) -> Result<(), ParamsError> {
        let bad = |m: String| Err(ParamsError::Invalid(m));
        if self.num_candidates < 2 {
            return bad(format!("num_candidates={} must be ≥ 2 (a variance needs two samples)", self.num_candidates));
        }
        if !(1..=100).contains(&self.ddim_steps) {
            return bad(format!("ddim_steps={} must be in 1..=100", self.ddim_steps));
        }
        if self.selection.parse::<crate::planning::Selection>().is_err() {
            return bad(format!("selection=`{}` must be random, medoid or mean", self.selection));
        }
        if !(self.input_timeout_s > 0.0) || !(self.control_rate_hz > 0.0) || !(self.expected_rate_hz > 0.0) {
            return bad("input_timeout_s, control_rate_hz and expected_rate_hz must be > 0".into());
        }
        if !(self.safety_lambda >= 0.0) {
            return bad(format!("safety_lambda={} must be ≥ 0", self.safety_lambda));
        }
        if self.lidar_extrinsics.len() != 6 {
            return bad(format!("lidar.extrinsics has {} values; expected [x, y, z, roll, pitch, yaw]", self.lidar_extrinsics.len()));
        }
        if self.sync_queue_size < 1 || !(self.sync_slop_s >= 0.0) {
            return bad("sync_queue_size must be ≥ 1 and sync_slop_s ≥ 0".into());
        }
        Ok(())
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
    fn shipped_params_file_is_valid() {
        let f = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("params/endfuser.yaml");
        let args = RosArgs { params_files: vec![f], ..Default::default() };
        let p = NodeParams::load(&args, "endfuser", "/endfuser").unwrap();
        assert_eq!(p, NodeParams::default(), "params/endfuser.yaml documents the defaults");
    }
}
