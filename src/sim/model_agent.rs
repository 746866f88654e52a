//! EnDfuser driving the synthetic world closed loop, in process: the rendered camera image and LiDAR sweep go
//! through the same [`Pipeline`] (preprocessing, backbone, DDIM, Algorithm 1, safety rule, PID) as the ROS node.
//! Each inference frame's σ²_s is logged with the ego position and the situation, for uncertainty maps.
use super::episode::{Agent, Control, Decision, Episode, Needs, Observation};
use crate::frames::XyRos;
use crate::pipeline::{Pipeline, SensorFrame};
use crate::preprocess::{CloudView, Encoding, ImageView};
use anyhow::Result;

/// One inference frame of the uncertainty log.
#[derive(Debug, Clone, serde::Serialize)]
pub struct UncertaintyRecord {
    pub route: String,
    pub t: f64,
    /// World position (m).
    pub x: f64,
    pub y: f64,
    pub speed: f64,
    pub sigma2_s: f64,
    pub sigma2_yaw: f64,
    pub safety_brake: bool,
    pub junction: bool,
    pub interaction: bool,
}

pub struct ModelAgent {
    pub pipeline: Pipeline,
    /// Infer every this many 20 Hz ticks and hold the control in between (1 = every tick, as TF++).
    pub every: usize,
    pub route_name: String,
    pub log: Vec<UncertaintyRecord>,
    /// Frames the pipeline failed on (the agent braked).
    pub failures: usize,
    /// Wall time in the pipeline (s).
    pub model_s: f64,
    last: Control,
    fields: Vec<crate::preprocess::PointField>,
    packed: Vec<u8>,
}

impl ModelAgent {
    pub fn new(pipeline: Pipeline, every: usize, route_name: String) -> Self {
        Self { pipeline, every: every.max(1), route_name, log: vec![], failures: 0, model_s: 0.0, last: Control { brake: 1.0, ..Default::default() }, fields: crate::scene::xyzi_fields(), packed: vec![] }
    }
}

impl Agent for ModelAgent {
    fn needs(&self, tick: usize) -> Needs {
        // The LiDAR is cast every tick so that each inference sees a full turn (this half + the previous one).
        Needs { lidar: true, camera: tick % self.every == 0 }
    }

    fn act(&mut self, ep: &Episode, obs: &Observation) -> Result<Decision> {
        let (Some(rgb), Some(sweep)) = (&obs.rgb, &obs.sweep) else { return Ok(Decision { control: self.last, expert: None }) };
        self.packed.clear();
        self.packed.extend(sweep.iter().flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())));
        let n = sweep.len() as u32;
        let tp = obs.pose.to_ego(&nalgebra::Point3::new(obs.target_world[0], obs.target_world[1], 0.0));
        let cam = &ep.camera;
        let frame = SensorFrame {
            image: ImageView { width: cam.width, height: cam.height, step: cam.width * 3, encoding: Encoding::Rgb8, data: rgb },
            cloud: CloudView { width: n, height: 1, point_step: 16, row_step: 16 * n, fields: &self.fields, is_bigendian: false, data: &self.packed },
            pose: None,
            target: XyRos { x: tp[0] as f32, y: tp[1] as f32 },
            speed: obs.speed,
        };
        let t0 = std::time::Instant::now();
        let result = self.pipeline.run(&frame);
        self.model_s += t0.elapsed().as_secs_f64();
        self.last = match result {
            Ok(r) => {
                let ctx = ep.context();
                let u = &r.plan.uncertainty;
                self.log.push(UncertaintyRecord {
                    route: self.route_name.clone(),
                    t: ep.world.time,
                    x: obs.pose.x,
                    y: obs.pose.y,
                    speed: obs.speed,
                    sigma2_s: u.speed_var,
                    sigma2_yaw: u.yaw_var,
                    safety_brake: r.plan.safety_brake,
                    junction: ctx.junction,
                    interaction: ctx.interaction,
                });
                let c = r.plan.control;
                Control { throttle: c.throttle, brake: c.brake, steer: c.steer }
            }
            Err(e) => {
                // A model failure brakes, as the node does.
                self.failures += 1;
                log::warn!("{}: frame at {:.2} s failed ({e}); braking", self.route_name, ep.world.time);
                Control { brake: 1.0, ..Default::default() }
            }
        };
        Ok(Decision { control: self.last, expert: None })
    }
}
