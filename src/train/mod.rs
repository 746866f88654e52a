//! `endfuser train`: the DDPM x0 objective (paper Eq. 3, K = 100) on TF++-layout data, AdamW as TF++ uses it
//! (amsgrad, lr 3e-4, weight decay 0.01), seeded, with colour augmentation, per-epoch validation (minADE / minFDE
//! over the candidates, ADE of the selected one, the σ²_s distribution), checkpoints and resume.
//!
//! One forward of the backbone serves `noises_per_frame` noisy copies of the label (different k-independent noise,
//! one k per frame, as the sampler uses one step per frame): the backbone is the expensive part on a CPU.
pub mod adamw;
pub mod augment;
pub mod balance;
pub mod cache;
pub mod checkpoint;
pub mod config;
pub mod ema;
pub mod loss;
pub mod sampling;
pub mod trainer;
pub mod validate;

pub use config::{RunState, TrainConfig};
pub use trainer::train;
pub use validate::{validate, HeldOut, Validation};
