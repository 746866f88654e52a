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
    /// `--log-level` values in order (`LEVEL` or `LOGGER:=LEVEL`; see [`super::logging::LogLevels`]).
    pub log_levels: Vec<String>,
    /// `--disable-rosout-logs`: records go to stderr only.
    pub disable_rosout: bool,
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
                "--log-level" => out.log_levels.push(value(&a)?),
                "--enclave" => {
                    value(&a)?; // accepted for compatibility: no DDS Security here
                }
                "--disable-rosout-logs" => out.disable_rosout = true,
                "--enable-rosout-logs" => out.disable_rosout = false,
                "--disable-stdout-logs" | "--enable-stdout-logs" => {}
                other => return Err(ArgsError::Unknown(other.to_string())),
            }
        }
        Ok(out)
    }
}

/// A topic name as rcl expands it: `~/x` → `<ns>/<node>/x`, `x` → `<ns>/x`, `/x` stays.
fn expand(name: &str, namespace: &str, node: &str) -> String {
    let ns = namespace.trim_end_matches('/');
    if let Some(rest) = name.strip_prefix("~/") {
        format!("{ns}/{node}/{rest}")
    } else if name.starts_with('/') {
        name.to_string()
    } else {
        format!("{ns}/{name}")
    }
}

/// Whether remap rule `from` applies to topic `name`: it equals the name as written or as expanded.
fn remap_applies(from: &str, name: &str, namespace: &str, node: &str) -> bool {
    from == name || expand(from, namespace, node) == expand(name, namespace, node)
}

/// Topic name resolution (rcl rules, simplified): the name expanded ([`expand`]), then the first remap whose `from`
/// equals the name as written or as expanded wins.
pub fn resolve_topic(name: &str, namespace: &str, node: &str, remaps: &[(String, String)]) -> String {
    match remaps.iter().find(|(from, _)| remap_applies(from, name, namespace, node)) {
        Some((_, to)) => expand(to, namespace, node),
        None => expand(name, namespace, node),
    }
}

/// The remap rules that apply to none of `names` (the topic names as the node writes them): a rule that names no
/// topic of the node is almost always a typo, or a `~` that the shell expanded.
pub fn unused_remaps<'a>(names: &[String], namespace: &str, node: &str, remaps: &'a [(String, String)]) -> Vec<&'a (String, String)> {
    remaps.iter().filter(|(from, _)| !names.iter().any(|n| remap_applies(from, n, namespace, node))).collect()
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
    fn remap_rules_that_name_no_topic_are_found() {
        let names: Vec<String> = ["~/cmd_vel", "/carla/ego_vehicle/lidar", "/diagnostics"].map(String::from).to_vec();
        let rules: Vec<(String, String)> = [("~/cmd_vel", "/x"), ("/planning/endfuser/cmd_vel", "/y"), ("/root/cmd_vel", "/z"), ("/carla/ego_vehicle/lidar", "/l"), ("lidar", "/w")]
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .to_vec();
        // `~/cmd_vel` as written and expanded, and the absolute LiDAR name apply; a shell-expanded `~` and a relative
        // name that expands elsewhere do not.
        let unused: Vec<&str> = unused_remaps(&names, "/planning", "endfuser", &rules).iter().map(|r| r.0.as_str()).collect();
        assert_eq!(unused, vec!["/root/cmd_vel", "lidar"]);
        let a = RosArgs::parse(args("x --ros-args --log-level warn --log-level rustdds:=info --disable-rosout-logs")).unwrap();
        assert_eq!((a.log_levels, a.disable_rosout), (vec!["warn".to_string(), "rustdds:=info".to_string()], true));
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
