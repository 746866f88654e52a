//! The node's clock: wall time, or the latest `/clock` under `use_sim_time`.
use super::msgs::*;

/// The node's clock: wall time, or the latest `/clock` (rosgraph_msgs/Clock) under `use_sim_time`.
/// (ros2-client's own sim time listens to `/clock` typed builtin_interfaces/Time, which a ROS 2 publisher of
/// rosgraph_msgs/Clock does not match, so the node keeps its own.)
pub(super) struct NodeClock {
    pub(super) sim: bool,
    pub(super) sim_ns: std::sync::atomic::AtomicI64,
}

impl NodeClock {
    pub(super) fn nanos(&self) -> i64 {
        if self.sim {
            self.sim_ns.load(std::sync::atomic::Ordering::Relaxed)
        } else {
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as i64).unwrap_or(0)
        }
    }

    pub(super) fn now(&self) -> Time {
        let ns = self.nanos();
        Time { sec: ns.div_euclid(1_000_000_000) as i32, nanosec: ns.rem_euclid(1_000_000_000) as u32 }
    }
}
