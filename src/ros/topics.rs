//! The node's topics in one table: the name (or the parameter that names it), the type, the QoS kind and the
//! direction. The wiring ([`super::node`]) creates every topic from it, `endfuser topics` prints it (the rclpy
//! graph test reads that), and a test keeps the README's I/O tables equal to it.
use super::params::NodeParams;
use serde::Serialize;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    In,
    Out,
}

/// How a topic's QoS is chosen; [`super::qos`] turns each into a profile.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum QosKind {
    /// Best effort, keep-last 5 (SensorDataQoS): matches reliable and best-effort publishers alike.
    Sensor,
    /// Reliable, keep-last 1, blocking at most 5 ms: the control.
    Control,
    /// Reliable, keep-last N.
    Reliable(usize),
    /// Reliable, keep-last 1, transient local: latched inputs (a route, a command).
    Latched,
    /// Reliable, keep-last N, transient local (tf2's /tf_static).
    LatchedDepth(usize),
    /// rcl's /rosout QoS (reliable, transient local, 1000).
    Rosout,
    /// ros2-client's own /parameter_events publisher.
    ParameterEvents,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TopicSpec {
    /// How the wiring asks for it.
    pub key: &'static str,
    /// The default name (`~/` is the node's namespace).
    pub name: &'static str,
    /// The parameter that renames it, if one does.
    pub param: Option<&'static str>,
    pub package: &'static str,
    pub type_name: &'static str,
    pub qos: QosKind,
    pub direction: Direction,
    /// Only under some parameters or models (the README says when).
    pub conditional: bool,
}

const fn t(key: &'static str, name: &'static str, param: Option<&'static str>, package: &'static str, type_name: &'static str, qos: QosKind, direction: Direction) -> TopicSpec {
    TopicSpec { key, name, param, package, type_name, qos, direction, conditional: false }
}

const fn conditional(s: TopicSpec) -> TopicSpec {
    TopicSpec { conditional: true, ..s }
}

use Direction::{In, Out};
use QosKind::*;

pub const TOPICS: &[TopicSpec] = &[
    t("camera", "/carla/ego_vehicle/rgb_front/image", Some("topics.camera"), "sensor_msgs", "Image", Sensor, In),
    t("lidar", "/carla/ego_vehicle/lidar", Some("topics.lidar"), "sensor_msgs", "PointCloud2", Sensor, In),
    t("target_point", "~/target_point", Some("topics.target_point"), "geometry_msgs", "PointStamped", Reliable(5), In),
    t("route", "/carla/ego_vehicle/waypoints", Some("topics.route"), "nav_msgs", "Path", Latched, In),
    t("speed", "/carla/ego_vehicle/speedometer", Some("topics.speed"), "std_msgs", "Float32", Sensor, In),
    t("odometry", "/carla/ego_vehicle/odometry", Some("topics.odometry"), "nav_msgs", "Odometry", Sensor, In),
    conditional(t("command", "~/command", Some("topics.command"), "std_msgs", "Int8", Latched, In)),
    t("clock", "/clock", None, "rosgraph_msgs", "Clock", Sensor, In),
    t("tf", "/tf", None, "tf2_msgs", "TFMessage", Reliable(100), In),
    t("tf_static", "/tf_static", None, "tf2_msgs", "TFMessage", LatchedDepth(100), In),
    conditional(t("inject_fault", "~/test_only/inject_fault", None, "std_msgs", "String", Reliable(10), In)),
    t("control", "/carla/ego_vehicle/vehicle_control_cmd", Some("topics.control"), "carla_msgs", "CarlaEgoVehicleControl", Control, Out),
    t("cmd_vel", "~/cmd_vel", None, "geometry_msgs", "Twist", Control, Out),
    t("candidates", "~/candidates", None, "endfuser_msgs", "TrajectoryCandidates", Reliable(10), Out),
    t("trajectory", "~/trajectory", None, "nav_msgs", "Path", Reliable(10), Out),
    t("speed_variance", "~/speed_variance", None, "std_msgs", "Float32", Reliable(10), Out),
    t("markers", "~/markers", None, "visualization_msgs", "MarkerArray", Reliable(10), Out),
    t("diagnostics", "/diagnostics", None, "diagnostic_msgs", "DiagnosticArray", Reliable(10), Out),
    t("transition_event", "~/transition_event", None, "lifecycle_msgs", "TransitionEvent", Reliable(10), Out),
    t("parameter_events", "/parameter_events", None, "rcl_interfaces", "ParameterEvent", ParameterEvents, Out),
    t("rosout", "/rosout", None, "rcl_interfaces", "Log", Rosout, Out),
];

/// The topic the wiring asks for by `key`; a key not in [`TOPICS`] is a bug in the wiring.
pub fn spec(key: &str) -> &'static TopicSpec {
    TOPICS.iter().find(|s| s.key == key).unwrap_or_else(|| panic!("no topic `{key}` in ros::topics::TOPICS"))
}

impl TopicSpec {
    /// The name with these parameters: the renaming parameter's value, else the default.
    pub fn name_with(&self, p: &NodeParams) -> String {
        match self.param.and_then(|n| p.values().remove(n)) {
            Some(ros2_client::ParameterValue::String(s)) => s,
            _ => self.name.to_string(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_readme_io_tables_are_this_table() {
        let readme = std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md")).unwrap();
        let section = |title: &str| -> Vec<String> {
            let from = readme.find(&format!("### {title}\n")).unwrap_or_else(|| panic!("README has no ### {title}"));
            readme[from..].lines().skip(1).skip_while(|l| !l.starts_with('|')).take_while(|l| l.starts_with('|')).skip(2).map(str::to_string).collect()
        };
        let defaults = NodeParams::default();
        for (title, dir) in [("Inputs", In), ("Outputs", Out)] {
            let rows = section(title);
            let documented: Vec<_> = TOPICS.iter().filter(|s| s.direction == dir && s.key != "inject_fault").collect();
            for s in &documented {
                assert_eq!(s.name_with(&defaults), s.name, "{}: the table's default is the parameter's default", s.key);
                let ty = format!("{}/{}", s.package, s.type_name);
                assert!(rows.iter().any(|r| r.contains(&format!("`{}`", s.name)) && r.split('|').nth(2).is_some_and(|c| c.trim() == ty)),
                        "README ### {title} has no row for `{}` ({ty})", s.name);
            }
            // And no README row for a topic the table does not have.
            for r in &rows {
                let names: Vec<&str> = r.split('|').nth(1).unwrap_or("").split('`').skip(1).step_by(2).collect();
                assert!(names.iter().all(|n| documented.iter().any(|s| s.name == *n)), "README row not in ros::topics::TOPICS: {r}");
            }
        }
    }
}
