//! EnDfuser driving the synthetic world closed loop, in process: the rendered camera image and LiDAR sweep go
//! through the same [`Pipeline`] (preprocessing, backbone, DDIM, Algorithm 1, safety rule, PID) as the ROS node.
//! Each inference frame's σ²_s is logged with the ego position and the situation, for uncertainty maps.
use crate::sim::episode::{Agent, Control, Decision, Episode, FrameContext, Needs, Observation};
use crate::frames::XyRos;
use crate::pipeline::{Pipeline, SensorFrame};
use crate::preprocess::{CloudView, Encoding, ImageView};
use anyhow::Result;

/// One inference frame of the uncertainty log.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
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
    /// The target point the model was given and the chosen plan's last waypoint (2 s ahead), both in the ego frame,
    /// REP-103 (x forward, y left), m: at a missed turn, whether the instruction pointed into the turn and the plan
    /// did not follow it.
    pub target_rep103: [f64; 2],
    pub plan_end_rep103: [f64; 2],
    /// The controller's steer, [-1, 1], CARLA sign (positive right).
    pub steer: f64,
    /// The speed the controller was asked for (m/s, after the safety rule), and whether the creep override or its
    /// back-off replaced the controller's output: why a standing car stands.
    #[serde(default)]
    pub desired_speed: f64,
    #[serde(default)]
    pub creep: crate::planning::Override,
    /// LiDAR points in TF++'s safety box ahead of the bumper.
    #[serde(default)]
    pub safety_box: usize,
    /// The privileged situation (junction, agents, rules) the log's junction / interaction / situation columns show.
    pub context: FrameContext,
}

/// A high-variance frame kept for the gallery: the BEV the model saw, its candidates and Algorithm 1's outputs.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct GalleryFrame {
    pub route: String,
    pub t: f64,
    pub sigma2_s: f64,
    pub speed: f64,
    /// CARLA ego frame (x forward, y right), metres.
    pub candidates: Vec<crate::planning::Trajectory>,
    pub speeds: Vec<f64>,
    pub yaws_deg: Vec<f64>,
    pub selected: Option<usize>,
    pub safety_brake: bool,
    /// TF++ BEV histogram (256 × 256, rows = CARLA y from −32 m, columns = x from −32 m), values 0..1.
    pub bev: Vec<f32>,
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
    /// The route's highest-σ²_s frames (at most `gallery_size`, at least 2 s apart).
    pub gallery: Vec<GalleryFrame>,
    pub gallery_size: usize,
    last: Control,
    fields: Vec<crate::preprocess::PointField>,
    packed: Vec<u8>,
}

impl ModelAgent {
    pub fn new(pipeline: Pipeline, every: usize, route_name: String) -> Self {
        Self { pipeline, every: every.max(1), route_name, log: vec![], failures: 0, model_s: 0.0, gallery: vec![], gallery_size: 3, last: Control { brake: 1.0, ..Default::default() }, fields: crate::preprocess::lidar::xyzi_fields(), packed: vec![] }
    }
}

impl Agent for ModelAgent {
    fn needs(&self, tick: usize) -> Needs {
        // Each inference sees a full turn: this tick's half sweep and the previous tick's, so only those are cast.
        Needs { lidar: tick % self.every == 0 || (tick + 1) % self.every == 0, camera: tick % self.every == 0 }
    }

    fn act(&mut self, ep: &Episode, obs: &Observation) -> Result<Decision> {
        let (Some(rgb), Some(sweep)) = (&obs.rgb, &obs.sweep) else { return Ok(Decision { control: self.last, expert: None, perturbed: false }) };
        self.packed.clear();
        self.packed.extend(sweep.iter().flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())));
        let tp = obs.pose.to_ego(&nalgebra::Point3::new(obs.target_world[0], obs.target_world[1], 0.0));
        let cam = &ep.camera;
        let frame = SensorFrame {
            image: ImageView { width: cam.width, height: cam.height, step: cam.width * 3, encoding: Encoding::Rgb8, data: rgb },
            cloud: CloudView::unorganized(&self.fields, 16, &self.packed),
            pose: None,
            target: XyRos { x: tp[0] as f32, y: tp[1] as f32 },
            speed: obs.speed,
            command: obs.command,
            stamp_s: Some(ep.world.time),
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
                    target_rep103: [tp[0], tp[1]],
                    plan_end_rep103: [r.plan.chosen[7][0] as f64, -r.plan.chosen[7][1] as f64],
                    steer: r.plan.control.steer as f64,
                    desired_speed: r.plan.desired_speed,
                    creep: r.plan.creep,
                    safety_box: r.cloud.safety_box,
                    context: ctx,
                });
                let v = u.speed_var;
                let weakest = self.gallery.iter().map(|g| g.sigma2_s).fold(f64::INFINITY, f64::min);
                let near = self.gallery.iter().position(|g| (g.t - ep.world.time).abs() < 2.0);
                let keep = match near {
                    Some(i) => v > self.gallery[i].sigma2_s,
                    None => self.gallery.len() < self.gallery_size || v > weakest,
                };
                if keep && self.gallery_size > 0 {
                    if let Some(i) = near {
                        self.gallery.remove(i);
                    } else if self.gallery.len() >= self.gallery_size {
                        let i = self.gallery.iter().enumerate().min_by(|a, b| a.1.sigma2_s.total_cmp(&b.1.sigma2_s)).unwrap().0;
                        self.gallery.remove(i);
                    }
                    self.gallery.push(GalleryFrame {
                        route: self.route_name.clone(),
                        t: ep.world.time,
                        sigma2_s: v,
                        speed: obs.speed,
                        candidates: r.candidates.clone(),
                        speeds: r.plan.speeds.clone(),
                        yaws_deg: r.plan.yaws_deg.clone(),
                        selected: r.plan.selected,
                        safety_brake: r.plan.safety_brake,
                        bev: crate::sim::sensors::bev_of_sweep(sweep),
                        junction: ctx.junction,
                        interaction: ctx.interaction(),
                    });
                }
                let c = r.plan.control;
                Control { throttle: c.throttle, brake: c.brake, steer: c.steer, reverse: c.reverse }
            }
            Err(e) => {
                // A model failure brakes, as the node does.
                self.failures += 1;
                log::warn!("{}: frame at {:.2} s failed ({e}); braking", self.route_name, ep.world.time);
                Control { brake: 1.0, ..Default::default() }
            }
        };
        Ok(Decision { control: self.last, expert: None, perturbed: false })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Config, Model};
    use crate::pipeline::SamplingConfig;
    use crate::sim::episode::EpisodeConfig;

    #[test]
    fn the_log_gives_the_target_in_the_ego_frame_rep103() {
        let mut ep = Episode::new(EpisodeConfig { vehicles: 0, walkers: 0, ..EpisodeConfig::evaluation(100, 100_001, vec![]) });
        // Turn the car 30° to the left of its route: the target, ahead along the route, is now to its right.
        ep.world.ego.yaw += 30f64.to_radians();
        let model = Model::new_init(&Config::lite(), tch::Device::Cpu, 0).unwrap();
        let sampling = SamplingConfig { num_candidates: 4, ddim_steps: 2, eta: 0.0, seed: Some(0) };
        let mut agent = ModelAgent::new(Pipeline::new(model, sampling, Default::default(), Default::default()).unwrap(), 1, "r".into());
        let obs = ep.observe(Needs { lidar: true, camera: true });
        agent.act(&ep, &obs).unwrap();
        let [x, y] = agent.log[0].target_rep103;
        let d = (obs.target_world[0] - obs.pose.x).hypot(obs.target_world[1] - obs.pose.y);
        assert!((x.hypot(y) - d).abs() < 1e-6, "a rotation keeps the distance: {x}, {y} against {d}");
        // Ahead along the route is 30° to the right of the car: y = −d·sin 30° in REP-103 (y left).
        let bearing = y.atan2(x).to_degrees();
        assert!(x > 0.0 && (bearing + 30.0).abs() < 8.0, "target at {bearing:.1}° ({x:.1}, {y:.1})");
    }
}
