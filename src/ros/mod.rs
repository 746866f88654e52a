//! ROS 2 I/O: message structs matching `msg/` and the ROS interfaces, `--ros-args` and params files, and the node,
//! one module per stage of a frame's path: `state` (input checks, pairing, the frame slot), `inference`, `control`,
//! `outputs`, `diagnostics`, with `managed` (the lifecycle) and `node` (the wiring) above them.
pub mod args;
mod clock;
mod control;
mod diagnostics;
mod inference;
mod managed;
mod outputs;
mod qos;
pub mod fuzz;
pub mod lifecycle;
pub mod logging;
pub mod tf;
pub mod topics;
pub mod msgs;
pub mod node;
pub mod param_server;
pub mod recorder;
pub mod params;
pub mod safety;
pub mod services;
pub mod state;
