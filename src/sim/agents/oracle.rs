//! The waypoint oracle: perfect waypoints through the model's controller. It separates planning error from control
//! error: the privileged expert decides the target speed, the waypoints are lane-centre route points 0.25 s apart
//! at that speed (what a perfect planner would output), and the TF++ PID that the model agent uses turns them into
//! control, at the model agent's inference rate. If this agent leaves its lane, the controller (or the vehicle it
//! drives) is to blame, not the model.
use super::ExpertAgent;
use crate::sim::episode::{Agent, Control, Decision, Episode, Needs, Observation};
use crate::planning::{candidate_speed, Controller, ControllerConfig, Trajectory, WAYPOINT_DT};
use anyhow::Result;

pub struct WaypointOracle {
    expert: ExpertAgent,
    controller: Controller,
    every: usize,
    last: Control,
}

impl WaypointOracle {
    pub fn new(ep: &Episode, controller: ControllerConfig, every: usize) -> Self {
        Self { expert: ExpertAgent::new(ep), controller: Controller::new(controller), every: every.max(1), last: Control { brake: 1.0, ..Default::default() } }
    }

    /// The route's lane-centre points `v · 0.25 · (i + 1)` metres ahead of the ego's route progress, in the CARLA
    /// ego frame (x forward, y right) that the controller takes.
    pub fn waypoints(ep: &Episode, v: f64) -> Trajectory {
        let er = &ep.world.ego_route;
        let pose = ep.pose();
        std::array::from_fn(|i| {
            // Route points are about 1 m apart; past the end the last segment is extended, so that the waypoints
            // do not bunch up (and stop the car) short of the finish.
            let k = (er.progress as f64 + v * WAYPOINT_DT * (i + 1) as f64).round() as usize;
            let n = er.route.len();
            let (a, b) = (er.route[n - 2], er.route[n - 1]);
            let beyond = k.saturating_sub(n - 1) as f64;
            let p = if beyond > 0.0 { [b[0] + (b[0] - a[0]) * beyond, b[1] + (b[1] - a[1]) * beyond] } else { er.route[k] };
            let q = pose.to_ego(&nalgebra::Point3::new(p[0], p[1], 0.0));
            [q[0] as f32, -q[1] as f32]
        })
    }
}

impl Agent for WaypointOracle {
    fn needs(&self, _: usize) -> Needs {
        Needs::default()
    }

    fn act(&mut self, ep: &Episode, obs: &Observation) -> Result<Decision> {
        // The expert is stepped every tick so that its route progress stays current.
        let expert = self.expert.act(ep, obs)?;
        if ep.tick % self.every == 0 {
            let target = expert.expert.map_or(0.0, |(_, c)| c.target_speed);
            let wps = Self::waypoints(ep, target);
            let c = self.controller.step(&wps, obs.speed, candidate_speed(&wps)).control;
            self.last = Control { throttle: c.throttle, brake: c.brake, steer: c.steer, reverse: c.reverse };
        }
        Ok(Decision { control: self.last, expert: None, perturbed: false })
    }
}
