//! `endfuser_node --ros-args ...`: the ROS 2 planning node, for `ros2 run`-style launching.
fn main() -> anyhow::Result<()> {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info,rustdds=warn")).init();
    endfuser::ros::node::run(std::env::args().collect())
}
