//! EnDfuser: a diffusion-ensemble planner on a TransFuser++ backbone, with the uncertainty (speed variance) and
//! control logic of the paper, on libtorch through tch.
//!
//! Dependencies point one way: the planning node ([`ros`]), the synthetic world ([`sim`]) and the loader parity
//! set ([`samples`]) sit on rosbag2 writing ([`bag`]), the TF++ dataset layout ([`dataset`]) and the per-frame
//! [`pipeline`], which runs [`preprocess`] (sensor buffers → model inputs) → [`model`] (backbone once per frame,
//! DDIM over N candidates) → [`planning`] (Algorithm 1, safety rule, PID), all on [`frames`], the one REP-103 ↔
//! CARLA conversion.
//! `ros` never imports `sim`; `sim` uses `ros`'s message types and argument parsing for its ROS bridge.
pub mod bag;
pub mod dataset;
pub mod frames;
pub mod model;
pub mod pipeline;
pub mod planning;
pub mod preprocess;
pub mod ros;
pub mod scene;
pub mod samples;
pub mod sim;
