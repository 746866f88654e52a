//! The node's logging as rclcpp does it: `--ros-args --log-level` sets the level, records go to stderr and to
//! `/rosout` (rcl_interfaces/msg/Log), and dependencies stay quiet unless asked for.
//!
//! Records are handed to `/rosout` through a bounded queue and published from a thread of their own, so that
//! logging never waits on DDS and a burst of records drops the excess (counted) instead of blocking the control loop.
use log::{Level, LevelFilter, Log, Metadata, Record};
use ros2_client::dds::Publisher;
use ros2_client::log::Log as LogMsg;
use ros2_client::qos::{Durability, History};
use ros2_client::QosProfile;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, SyncSender, TrySendError};
use std::sync::{Mutex, OnceLock};

/// Dependencies' level unless `RUST_LOG` or `--log-level <crate>:=<level>` asks for more: rustdds warns about
/// every reader proxy without locators, hundreds of lines a minute in a private namespace.
const DEPENDENCY_LEVEL: &str = "error";
/// Dependencies whose level `--log-level NAME:=LEVEL` can set.
const DEPENDENCIES: [&str; 2] = ["rustdds", "ros2_client"];
/// Dependency records that their crate logs as ERROR but that are harmless to the node, logged at DEBUG instead
/// (the README names them), so that a user can read ERROR as a fault. Each: the target, and what its message holds.
const HARMLESS: [(&str, &[&str]); 3] = [
    // ros2-client 0.12's node subscribes `/clock` for its own use with builtin_interfaces/Time, and the node's own
    // subscription has rosgraph_msgs/Clock, the type ROS 2 uses: rustdds sees one topic with two types in one
    // participant. The node's subscription is the one that reads the clock.
    ("rustdds::discovery::discovery_db", &["Inconsistent topic update", "rosgraph_msgs::msg::dds_::Clock_", "builtin_interfaces::msg::dds_::Time_"]),
    // At shutdown: ros2-client's spin task has already stopped when the node is dropped.
    ("ros2_client::node", &["Cannot notify spin task to stop"]),
    // At shutdown: the multicast group is left after the interface can no longer route it (a namespace's loopback).
    ("rustdds::network::udp_listener", &["leave_multicast_group"]),
];

/// Whether a record is one of [`HARMLESS`].
fn harmless(target: &str, msg: &str) -> bool {
    HARMLESS.iter().any(|(t, parts)| target == *t && parts.iter().all(|p| msg.contains(p)))
}

/// Records waiting for `/rosout`.
const QUEUE: usize = 1000;
/// rcl's `/rosout` QoS: reliable, transient local, the last 1000 records, each kept 10 s, so that a console started
/// after the node still gets its start-up.
pub const ROSOUT_QOS: QosProfile = QosProfile::publisher_default()
    .durability(Durability::TransientLocal)
    .history(History::KeepLast { depth: 1000 })
    .lifespan(Some(std::time::Duration::from_secs(10)));

/// The log level settings of `--ros-args --log-level`: the node's own and per dependency.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LogLevels {
    pub node: Option<LevelFilter>,
    pub dependencies: Vec<(String, LevelFilter)>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LogLevelError {
    #[error("--log-level `{0}`: expected debug, info, warn, error or fatal")]
    Level(String),
    #[error("--log-level `{0}`: no logger of that name (the node's name or one of {DEPENDENCIES:?})")]
    Logger(String),
}

/// rcl's level names (case-insensitive); fatal is the `log` crate's error.
pub fn parse_level(s: &str) -> Result<LevelFilter, LogLevelError> {
    match s.to_ascii_lowercase().as_str() {
        "debug" => Ok(LevelFilter::Debug),
        "info" => Ok(LevelFilter::Info),
        "warn" | "warning" => Ok(LevelFilter::Warn),
        "error" | "fatal" => Ok(LevelFilter::Error),
        "unset" => Ok(LevelFilter::Info),
        _ => Err(LogLevelError::Level(s.to_string())),
    }
}

impl LogLevels {
    /// Apply one `--log-level` value: `LEVEL` (the node's logger) or `NAME:=LEVEL`, where NAME is the node's
    /// logger name (`node_name`, or `ns.node` under a namespace) or a dependency.
    pub fn apply(&mut self, value: &str, node_name: &str) -> Result<(), LogLevelError> {
        match value.split_once(":=") {
            None => self.node = Some(parse_level(value)?),
            Some((name, level)) => {
                let level = parse_level(level)?;
                if name == node_name || name.rsplit('.').next() == Some(node_name) || name == "endfuser" {
                    self.node = Some(level);
                } else if DEPENDENCIES.contains(&name) {
                    self.dependencies.retain(|(n, _)| n != name);
                    self.dependencies.push((name.to_string(), level));
                } else {
                    return Err(LogLevelError::Logger(name.to_string()));
                }
            }
        }
        Ok(())
    }

    /// The env_logger filter these settings give (used only when `RUST_LOG` is unset).
    pub fn filter(&self) -> String {
        let mut f = format!("{}", self.node.unwrap_or(LevelFilter::Info)).to_lowercase();
        for d in DEPENDENCIES {
            let level = self.dependencies.iter().find(|(n, _)| n == d).map(|(_, l)| format!("{l}").to_lowercase()).unwrap_or(DEPENDENCY_LEVEL.into());
            f.push_str(&format!(",{d}={level}"));
        }
        f
    }
}

struct Entry {
    level: Level,
    msg: String,
    file: String,
    function: String,
    line: u32,
    stamp: ros2_client::builtin_interfaces::Time,
}

struct NodeLogger {
    inner: env_logger::Logger,
    rosout: OnceLock<SyncSender<Entry>>,
    dropped: AtomicU64,
}

impl Log for NodeLogger {
    fn enabled(&self, m: &Metadata) -> bool {
        self.inner.enabled(m)
    }

    fn log(&self, r: &Record) {
        if !self.inner.matches(r) {
            return;
        }
        if r.level() <= Level::Warn && !r.target().starts_with("endfuser") && harmless(r.target(), &r.args().to_string()) {
            let lowered = Record::builder().args(*r.args()).level(Level::Debug).target(r.target()).module_path(r.module_path()).file(r.file()).line(r.line()).build();
            if self.inner.matches(&lowered) {
                self.inner.log(&lowered);
            }
            return;
        }
        self.inner.log(r);
        // Only the node's own records: a dependency logging from inside the publish would feed itself.
        if !r.target().starts_with("endfuser") {
            return;
        }
        if let Some(tx) = self.rosout.get() {
            let e = Entry {
                level: r.level(),
                msg: r.args().to_string(),
                file: r.file().unwrap_or_default().to_string(),
                function: r.module_path().unwrap_or_default().to_string(),
                line: r.line().unwrap_or(0),
                // rcutils stamps log records with the system clock, also under simulation time.
                stamp: ros2_client::builtin_interfaces::Time::now(),
            };
            if let Err(TrySendError::Full(_)) = tx.try_send(e) {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    fn flush(&self) {
        self.inner.flush()
    }
}

static LOGGER: OnceLock<&'static NodeLogger> = OnceLock::new();

/// Install the logger (once per process; later calls keep the first): `levels` when given, else `RUST_LOG` when
/// set, else the defaults.
/// An explicit `--log-level` wins over `RUST_LOG`, as the command line is the more specific of the two.
pub fn init(levels: &LogLevels) {
    let _ = LOGGER.get_or_init(|| {
        let inner = if *levels == LogLevels::default() {
            env_logger::Builder::from_env(env_logger::Env::default().default_filter_or(levels.filter())).build()
        } else {
            env_logger::Builder::new().parse_filters(&levels.filter()).build()
        };
        let max = inner.filter();
        let logger: &'static NodeLogger = Box::leak(Box::new(NodeLogger { inner, rosout: OnceLock::new(), dropped: AtomicU64::new(0) }));
        if log::set_logger(logger).is_ok() {
            log::set_max_level(max);
        }
        logger
    });
}

/// Start publishing the node's records on `/rosout` with `publisher` (`ROSOUT_QOS`), under the logger name `name`
/// (rcl's: `ns.node`). Records logged before this are on stderr only.
pub fn attach_rosout(publisher: Publisher<LogMsg>, name: String) {
    let Some(logger) = LOGGER.get() else { return };
    let (tx, rx) = sync_channel::<Entry>(QUEUE);
    if logger.rosout.set(tx).is_err() {
        return;
    }
    let publisher = Mutex::new(publisher);
    std::thread::Builder::new()
        .name("rosout".into())
        .spawn(move || {
            let p = publisher.lock().unwrap_or_else(|e| e.into_inner());
            for e in rx {
                let level = match e.level {
                    Level::Error => LogMsg::ERROR,
                    Level::Warn => LogMsg::WARN,
                    Level::Info => LogMsg::INFO,
                    Level::Debug | Level::Trace => LogMsg::DEBUG,
                };
                // A failed write is not logged: that would log about logging.
                let _ = p.publish(LogMsg { stamp: e.stamp, level, name: name.clone(), msg: e.msg, file: e.file, function: e.function, line: e.line });
            }
        })
        .map(|_| ())
        .unwrap_or_else(|e| eprintln!("rosout thread: {e}"));
}

/// Records dropped because `/rosout` fell behind.
pub fn dropped() -> u64 {
    LOGGER.get().map(|l| l.dropped.load(Ordering::Relaxed)).unwrap_or(0)
}

/// rcl's logger name of a node: `ns.sub.node` for `/ns/sub` and `node`.
pub fn logger_name(namespace: &str, node: &str) -> String {
    let ns = namespace.trim_matches('/');
    if ns.is_empty() {
        node.to_string()
    } else {
        format!("{}.{node}", ns.replace('/', "."))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn harmless_dependency_errors_and_only_those_are_lowered() {
        assert!(harmless("rustdds::discovery::discovery_db", r#"Inconsistent topic update from GUID {01}: type was: "rosgraph_msgs::msg::dds_::Clock_" new type: "builtin_interfaces::msg::dds_::Time_""#));
        assert!(!harmless("rustdds::discovery::discovery_db", r#"Inconsistent topic update from GUID {01}: type was: "sensor_msgs::msg::dds_::Image_" new type: "std_msgs::msg::dds_::String_""#));
        assert!(harmless("ros2_client::node", "Cannot notify spin task to stop: Closed(..)"));
        assert!(harmless("rustdds::network::udp_listener", "leave_multicast_group: Os { code: 19 }"));
        assert!(!harmless("rustdds::network::udp_listener", "join_multicast_group: Os { code: 19 }"));
        assert!(!harmless("endfuser::ros::node", "leave_multicast_group"));
    }

    #[test]
    fn log_level_arguments_as_rcl_reads_them() {
        let mut l = LogLevels::default();
        assert_eq!(l.filter(), "info,rustdds=error,ros2_client=error");
        l.apply("WARN", "endfuser").unwrap();
        assert_eq!(l.node, Some(LevelFilter::Warn));
        l.apply("planning.endfuser:=debug", "endfuser").unwrap();
        assert_eq!(l.node, Some(LevelFilter::Debug));
        l.apply("rustdds:=info", "endfuser").unwrap();
        assert_eq!(l.filter(), "debug,rustdds=info,ros2_client=error");
        assert_eq!(l.apply("loud", "endfuser"), Err(LogLevelError::Level("loud".into())));
        assert_eq!(l.apply("tf2:=debug", "endfuser"), Err(LogLevelError::Logger("tf2".into())));
        assert_eq!(parse_level("fatal"), Ok(LevelFilter::Error));
        assert_eq!((logger_name("/", "endfuser"), logger_name("/planning/a/", "endfuser")), ("endfuser".into(), "planning.a.endfuser".into()));
    }
}
