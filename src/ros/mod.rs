//! ROS 2 I/O: message structs matching `msg/` and the ROS interfaces, `--ros-args` and params files, node state
//! (sync, latest-wins slot, counters) and the node itself.
pub mod args;
pub mod fuzz;
pub mod lifecycle;
pub mod logging;
pub mod tf;
pub mod type_hash;
pub mod msgs;
pub mod node;
pub mod param_server;
pub mod params;
pub mod safety;
pub mod services;
pub mod state;
