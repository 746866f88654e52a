//! `--ros-args` the way `ros2 run` users type them: `--params-file f.yaml`, `-p name:=value`, `-r from:=to`,
//! `-r __ns:=/x`, `-r __node:=name` (and the long forms `--param`, `--remap`). ros2-client parses none of this.
use std::path::PathBuf;

#[derive(Debug, Clone, Default, PartialEq)]
pub struct RosArgs {
    pub node_name: Option<String>,
    pub namespace: Option<String>,
    /// (from, to) topic remaps, in the order given.
    pub remaps: Vec<(String, String)>,
    /// (name, YAML-parsed value) overrides, applied after the params files.
    pub params: Vec<(String, serde_yaml::Value)>,
    pub params_files: Vec<PathBuf>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ArgsError {
    #[error("`{0}` needs a value")]
    MissingValue(String),
    #[error("`{flag} {value}`: expected name:=value")]
    BadAssignment { flag: String, value: String },
    #[error("unknown ROS argument `{0}`")]
    Unknown(String),
}

impl RosArgs {
    /// Parse everything after `--ros-args` (up to an optional `--`). Arguments before `--ros-args` are not ours.
    pub fn parse<I: IntoIterator<Item = String>>(args: I) -> Result<Self, ArgsError> {
        let mut it = args.into_iter().skip_while(|a| a != "--ros-args");
        let mut out = Self::default();
        if it.next().is_none() {
            return Ok(out);
        }
        while let Some(a) = it.next() {
            let mut value = |flag: &str| it.next().ok_or_else(|| ArgsError::MissingValue(flag.to_string()));
            match a.as_str() {
                "--" => break,
                "--ros-args" => {}
                "--params-file" => out.params_files.push(PathBuf::from(value(&a)?)),
                "-p" | "--param" => {
                    let v = value(&a)?;
                    let (name, val) = v.split_once(":=").ok_or_else(|| ArgsError::BadAssignment { flag: a.clone(), value: v.clone() })?;
                    // ROS parses -p values as YAML: 0.4 is a double, true a bool, [1, 2] a list.
                    let parsed = serde_yaml::from_str(val).unwrap_or(serde_yaml::Value::String(val.to_string()));
                    out.params.push((name.to_string(), parsed));
                }
                "-r" | "--remap" => {
                    let v = value(&a)?;
                    let (from, to) = v.split_once(":=").ok_or_else(|| ArgsError::BadAssignment { flag: a.clone(), value: v.clone() })?;
                    match from {
                        "__node" | "__name" => out.node_name = Some(to.to_string()),
                        "__ns" => out.namespace = Some(to.to_string()),
                        _ => out.remaps.push((from.to_string(), to.to_string())),
                    }
                }
                "--log-level" | "--enclave" => {
                    value(&a)?; // accepted for compatibility; logging follows RUST_LOG
                }
                "--disable-rosout-logs" | "--disable-stdout-logs" | "--enable-rosout-logs" | "--enable-stdout-logs" => {}
                other => return Err(ArgsError::Unknown(other.to_string())),
            }
        }
        Ok(out)
    }
}

/// Topic name resolution (rcl rules, simplified): `~/x` → `<ns>/<node>/x`, `x` → `<ns>/x`, `/x` stays; then the
/// first remap whose `from` equals the name as written or as resolved wins.
pub fn resolve_topic(name: &str, namespace: &str, node: &str, remaps: &[(String, String)]) -> String {
    let ns = namespace.trim_end_matches('/');
    let resolve = |n: &str| -> String {
        if let Some(rest) = n.strip_prefix("~/") {
            format!("{ns}/{node}/{rest}")
        } else if n.starts_with('/') {
            n.to_string()
        } else {
            format!("{ns}/{n}")
        }
    };
    let resolved = resolve(name);
    for (from, to) in remaps {
        if from == name || resolve(from) == resolved {
            return resolve(to);
        }
    }
    resolved
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(s: &str) -> Vec<String> {
        s.split_whitespace().map(String::from).collect()
    }

    #[test]
    fn parses_ros2_run_style_arguments() {
        let a = RosArgs::parse(args(
            "endfuser node --ros-args --params-file p.yaml -p safety_lambda:=0.3 -p selection:=medoid -p num_candidates:=64 \
             -r __ns:=/planning -r __node:=planner -r /carla/ego_vehicle/lidar:=/sensors/lidar --log-level info",
        ))
        .unwrap();
        assert_eq!(a.params_files, vec![PathBuf::from("p.yaml")]);
        assert_eq!(a.namespace.as_deref(), Some("/planning"));
        assert_eq!(a.node_name.as_deref(), Some("planner"));
        assert_eq!(a.remaps, vec![("/carla/ego_vehicle/lidar".into(), "/sensors/lidar".into())]);
        assert_eq!(a.params[0], ("safety_lambda".into(), serde_yaml::Value::from(0.3)));
        assert_eq!(a.params[1], ("selection".into(), serde_yaml::Value::from("medoid")));
        assert_eq!(a.params[2], ("num_candidates".into(), serde_yaml::Value::from(64)));
        assert_eq!(RosArgs::parse(args("endfuser node")).unwrap(), RosArgs::default());
        assert_eq!(RosArgs::parse(args("x --ros-args -p")), Err(ArgsError::MissingValue("-p".into())));
        assert!(matches!(RosArgs::parse(args("x --ros-args -p lambda")), Err(ArgsError::BadAssignment { .. })));
        assert_eq!(RosArgs::parse(args("x --ros-args --bogus")), Err(ArgsError::Unknown("--bogus".into())));
    }

    #[test]
    fn resolves_private_relative_and_remapped_names() {
        let r = vec![("cmd_vel".to_string(), "/robot/cmd_vel".to_string()), ("~/candidates".to_string(), "plans".to_string())];
        assert_eq!(resolve_topic("~/trajectory", "/planning", "endfuser", &[]), "/planning/endfuser/trajectory");
        assert_eq!(resolve_topic("~/trajectory", "/", "endfuser", &[]), "/endfuser/trajectory");
        assert_eq!(resolve_topic("/carla/ego_vehicle/lidar", "/planning", "endfuser", &[]), "/carla/ego_vehicle/lidar");
        assert_eq!(resolve_topic("cmd_vel", "/", "endfuser", &r), "/robot/cmd_vel");
        assert_eq!(resolve_topic("~/candidates", "/p", "endfuser", &r), "/p/plans");
    }
}
