//! EnDfuser: a diffusion-ensemble planner on a TransFuser++ backbone, with the uncertainty (speed variance) and
//! control logic of the paper, on libtorch through tch.
//!
//! Data flow: [`preprocess`] (sensor buffers → model inputs, the one REP-103 → CARLA conversion) → [`model`]
//! (backbone once per frame, DDIM over N candidates) → [`planning`] (Algorithm 1, safety rule, PID).
//! [`pipeline`] runs the three in order with per-stage timings.
pub mod frames;
pub mod model;
pub mod pipeline;
pub mod planning;
pub mod preprocess;
pub mod scene;
