//! `endfuser_node --ros-args ...`: the ROS 2 planning node, for `ros2 run`-style launching. Logging is set up by
//! the node from `--log-level` (ros::logging).
fn main() -> anyhow::Result<()> {
    endfuser::ros::node::run(std::env::args().collect())
}
