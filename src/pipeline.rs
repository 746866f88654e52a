//! One frame end to end: sensor buffers → preprocessing → backbone + memory (once) → DDIM over N candidates →
//! Algorithm 1 / safety rule / PID. Owns the model, the reusable buffers and the planner state.
use crate::frames::{XyCarla, XyRos};
use crate::model::{DdimSampler, Model};
use crate::planning::creep::{Override, BACK_OFF_TWIST_MPS};
use crate::planning::{trajectories, Plan, Planner, PlanningConfig, RoadOption, Trajectory, Twist};
use crate::preprocess::{CloudStats, CloudView, ImagePreprocessor, ImageView, LidarConfig, LidarPreprocessor, Pose2, PreprocessError};
use std::time::Instant;
use tch::{Device, Kind, Tensor};

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("camera image: {0}")]
    Image(PreprocessError),
    #[error("point cloud: {0}")]
    Cloud(PreprocessError),
    #[error("{0} is not finite")]
    NonFinite(&'static str),
    #[error("the model produced non-finite candidates")]
    ModelOutput,
    #[error(transparent)]
    Steps(#[from] crate::model::diffusion::StepsOutOfRange),
    #[error("num_candidates={0} is outside 1..={MAX_CANDIDATES}")]
    Candidates(i64),
    #[error("model failure: {0}")]
    Torch(#[from] tch::TchError),
}

/// One frame of sensor data, borrowed from wherever it arrived.
#[derive(Debug, Clone, Copy)]
pub struct SensorFrame<'a> {
    pub image: ImageView<'a>,
    pub cloud: CloudView<'a>,
    /// Ego pose in the odometry frame (only used to merge the previous LiDAR sweep).
    pub pose: Option<Pose2>,
    /// Target point in REP-103 `base_link`, metres.
    pub target: XyRos,
    /// Ego speed, m/s.
    pub speed: f64,
    /// TF++'s driving command (the road option of the previous target point); only a model with
    /// `use_discrete_command` reads it.
    pub command: RoadOption,
    /// Sensor time (s, sim or wall clock) for the time-based overrides (TF++'s creep); `None` skips them.
    pub stamp_s: Option<f64>,
}

/// Wall time per stage, milliseconds.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct StageTimes {
    pub preprocess_ms: f64,
    pub backbone_ms: f64,
    pub decoder_ms: f64,
    pub postprocess_ms: f64,
}

impl StageTimes {
    pub fn total_ms(&self) -> f64 {
        self.preprocess_ms + self.backbone_ms + self.decoder_ms + self.postprocess_ms
    }
}

#[derive(Debug, Clone)]
pub struct FrameResult {
    /// All candidates, CARLA ego frame, metres.
    pub candidates: Vec<Trajectory>,
    pub plan: Plan,
    pub cloud: CloudStats,
    pub times: StageTimes,
}

#[derive(Debug, Clone)]
pub struct SamplingConfig {
    pub num_candidates: i64,
    pub ddim_steps: i64,
    pub eta: f64,
    /// Seed for the initial noise; frame i uses seed + i (or the frame's stamp: [`Pipeline::seed_noise_by_stamp`]).
    /// The noise is drawn on the host from this pipeline's own ChaCha8 stream, not libtorch's process-wide
    /// generator, so that pipelines in parallel threads (`sim eval --jobs 2`) cannot interleave each other's draws,
    /// and CPU and CUDA see the same noise. `None` draws from libtorch's generator. (η > 0 adds fresh noise from libtorch's generator at every step.)
    pub seed: Option<i64>,
}

/// Sampling settings that default to the model config's.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SamplingOverrides {
    pub candidates: Option<i64>,
    pub steps: Option<i64>,
    pub eta: Option<f64>,
    pub seed: i64,
}

impl SamplingOverrides {
    pub fn resolve(&self, model: &Model) -> SamplingConfig {
        let d = &model.net.config().diffusion;
        SamplingConfig { num_candidates: self.candidates.unwrap_or(d.num_candidates), ddim_steps: self.steps.unwrap_or(d.ddim_steps), eta: self.eta.unwrap_or(d.eta), seed: Some(self.seed) }
    }
}

/// The most candidates one frame may sample: the bound that keeps the noise and decoder buffers finite whatever a
/// caller asks for (the node's parameter contract is tighter).
pub const MAX_CANDIDATES: i64 = 4096;

fn check_candidates(n: i64) -> Result<(), PipelineError> {
    if (1..=MAX_CANDIDATES).contains(&n) {
        Ok(())
    } else {
        Err(PipelineError::Candidates(n))
    }
}

pub struct Pipeline {
    pub model: Model,
    sampler: DdimSampler,
    sampling: SamplingConfig,
    image_pre: ImagePreprocessor,
    lidar_pre: LidarPreprocessor,
    pub planner: Planner,
    creep: crate::planning::Creep,
    frame_index: i64,
    /// Seed each frame's noise from its sensor stamp instead of its index ([`Pipeline::seed_noise_by_stamp`]).
    noise_by_stamp: bool,
    noise: Vec<f32>,
}

/// SplitMix64's finaliser: a stamp and a seed mixed into a well-spread 64-bit seed.
fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Fill `buf` with `n` standard normal draws from ChaCha8 seeded with `seed`.
fn seeded_normal(buf: &mut Vec<f32>, seed: u64, n: usize) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    buf.clear();
    buf.extend((0..n).map(|_| rng.sample::<f32, _>(rand_distr::StandardNormal)));
}

impl Pipeline {
    pub fn new(model: Model, sampling: SamplingConfig, lidar: LidarConfig, planning: PlanningConfig) -> Result<Self, PipelineError> {
        check_candidates(sampling.num_candidates)?;
        let d = &model.net.config().diffusion;
        let sampler = DdimSampler::new(&model.net.schedule, sampling.ddim_steps, sampling.eta, d.clip_sample)?;
        Ok(Self { model, sampler, sampling, image_pre: ImagePreprocessor::default(), lidar_pre: LidarPreprocessor::new(lidar), creep: crate::planning::Creep::new(planning.creep), planner: Planner::new(planning), frame_index: 0, noise_by_stamp: false, noise: vec![] })
    }

    pub fn sampling(&self) -> &SamplingConfig {
        &self.sampling
    }

    /// Change N, S or η between frames (the node's dynamic parameters).
    pub fn set_sampling(&mut self, sampling: SamplingConfig) -> Result<(), PipelineError> {
        check_candidates(sampling.num_candidates)?;
        let clip = self.model.net.config().diffusion.clip_sample;
        self.sampler = DdimSampler::new(&self.model.net.schedule, sampling.ddim_steps, sampling.eta, clip)?;
        self.sampling = sampling;
        Ok(())
    }

    fn sync(&self) {
        if let Device::Cuda(i) = self.model.device {
            tch::Cuda::synchronize(i as i64);
        }
    }

    /// The LiDAR's mount in `base_link` for the frames from now on (the node takes it from TF when TF has it).
    pub fn set_lidar_to_base(&mut self, lidar_to_base: nalgebra::Isometry3<f32>) {
        self.lidar_pre.set_sensor_to_base(lidar_to_base);
    }

    /// One inference on empty inputs (a black image, no points, a target ahead, standing still), to load kernels
    /// and check that the model gives finite candidates before it plans. It leaves the frame counter, the planner
    /// and the creep as they were, so seeded runs draw the same noise with or without it.
    pub fn warm_up(&mut self) -> Result<(), PipelineError> {
        let dev = self.model.device;
        let [h, w] = self.model.net.config().backbone.image_size;
        let side = self.lidar_pre.config().bev.side() as i64;
        let n = self.sampling.num_candidates;
        let flat = tch::no_grad(|| -> Result<Vec<f32>, PipelineError> {
            let image = Tensor::zeros([1, 3, h, w], (Kind::Float, dev));
            let lidar = Tensor::zeros([1, 1, side, side], (Kind::Float, dev));
            let tp = Tensor::from_slice(&[10.0f32, 0.0]).view([1, 2]).to_device(dev);
            let speed = Tensor::zeros([1, 1], (Kind::Float, dev));
            let command = crate::model::command_one_hot(&[RoadOption::LaneFollow.code()], dev);
            let enc = self.model.net.encode(&image, &lidar, &tp, &speed, &command);
            let mut noise = vec![];
            seeded_normal(&mut noise, 0, (n * self.model.net.config().denoiser.n_waypoints * 2) as usize);
            let noise = Tensor::from_slice(&noise).view([n, self.model.net.config().denoiser.n_waypoints, 2]).to_device(dev);
            let c = self.model.net.sample(&enc.memory, n, &self.sampler, Some(&noise));
            Ok(Vec::<f32>::try_from(c.to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1))?)
        })?;
        self.sync();
        if flat.iter().any(|v| !v.is_finite()) {
            return Err(PipelineError::ModelOutput);
        }
        Ok(())
    }

    /// With a seed, draw each stamped frame's noise from the seed and the frame's sensor stamp rather than from
    /// seed + frame index: the same frame gets the same candidates whichever frames came before it or were skipped,
    /// so a recorded segment replayed into the node reproduces them. The node does this; offline runs keep the index.
    pub fn seed_noise_by_stamp(&mut self, on: bool) {
        self.noise_by_stamp = on;
    }

    /// Forget the creep's standstill and back-off clocks: a node that was not planning for a while starts afresh.
    pub fn reset_creep(&mut self) {
        self.creep = crate::planning::Creep::new(self.creep.cfg);
    }

    pub fn run(&mut self, frame: &SensorFrame) -> Result<FrameResult, PipelineError> {
        if !frame.speed.is_finite() {
            return Err(PipelineError::NonFinite("ego speed"));
        }
        if !(frame.target.x.is_finite() && frame.target.y.is_finite()) {
            return Err(PipelineError::NonFinite("target point"));
        }
        let dev = self.model.device;
        let cfg = self.model.net.config().backbone.clone();
        let t0 = Instant::now();
        let image = self.image_pre.to_tensor(&frame.image, cfg.image_size).map_err(PipelineError::Image)?.to_device(dev);
        let side = self.lidar_pre.config().bev.side() as i64;
        let (bev, cloud) = self.lidar_pre.process(&frame.cloud, frame.pose).map_err(PipelineError::Cloud)?;
        let lidar = Tensor::from_slice(bev).view([1, 1, side, side]).to_device(dev);
        let target: XyCarla = frame.target.into();
        let tp = Tensor::from_slice(&target.as_array()).view([1, 2]).to_device(dev);
        let speed = Tensor::from_slice(&[frame.speed as f32]).view([1, 1]).to_device(dev);
        let command = crate::model::command_one_hot(&[frame.command.code()], dev);
        self.sync();
        let t1 = Instant::now();

        let (candidates, t2, t3) = tch::no_grad(|| -> Result<_, PipelineError> {
            let enc = self.model.net.encode(&image, &lidar, &tp, &speed, &command);
            self.sync();
            let t2 = Instant::now();
            let n = self.sampling.num_candidates;
            let (by_stamp, index) = (self.noise_by_stamp, self.frame_index);
            let noise = self.sampling.seed.map(|s| {
                let shape = [n, self.model.net.config().denoiser.n_waypoints, 2];
                let seed = match frame.stamp_s {
                    Some(t) if by_stamp => mix64(s as u64 ^ mix64((t * 1e9).round() as i64 as u64)),
                    _ => s.wrapping_add(index) as u64,
                };
                seeded_normal(&mut self.noise, seed, shape.iter().product::<i64>() as usize);
                Tensor::from_slice(&self.noise).view(shape)
            });
            let c = self.model.net.sample(&enc.memory, n, &self.sampler, noise.as_ref());
            let flat = Vec::<f32>::try_from(c.to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1))?;
            let t3 = Instant::now();
            Ok((flat, t2, t3))
        })?;
        self.frame_index += 1;
        if candidates.iter().any(|v| !v.is_finite()) {
            return Err(PipelineError::ModelOutput);
        }
        let candidates: Vec<Trajectory> = trajectories(&candidates).collect();
        let mut plan = self.planner.plan(&candidates, frame.speed);
        if let Some(t) = frame.stamp_s {
            let points = crate::planning::creep::Surroundings { ahead: cloud.safety_box, behind: cloud.rear_box, target_bearing: (target.y as f64).atan2(target.x as f64) };
            plan.creep = self.creep.apply(t, frame.speed, points, &mut plan.control);
            if plan.creep == Override::BackOff {
                plan.twist = Twist { linear_x: if plan.control.reverse { -BACK_OFF_TWIST_MPS } else { 0.0 }, angular_z: 0.0 };
            }
        }
        let t4 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        Ok(FrameResult { candidates, plan, cloud, times: StageTimes { preprocess_ms: ms(t0, t1), backbone_ms: ms(t1, t2), decoder_ms: ms(t2, t3), postprocess_ms: ms(t3, t4) } })
    }
}
