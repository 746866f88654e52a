//! DART-style recovery data (Laskey et al. 2017): the expert's steering is replaced by a constant for short, seeded
//! bursts (the driver looks away; an additive disturbance is cancelled by the pure pursuit within a frame), so
//! the drive leaves the lane centre and the expert's own correction back to it is recorded with consistent camera,
//! LiDAR and labels. Camera-shift twins only move the camera; these frames move the car. A saved frame whose label
//! window (the next `PRED_LEN` frames) contains a disturbed interval is flagged and not trained on, so every label
//! is the expert's own driving.
use super::ExpertAgent;
use crate::sim::episode::{Agent, Decision, Episode, Needs, Observation};
use anyhow::Result;
use rand::{Rng, SeedableRng};

/// Burst schedule, in saved frames so that a burst covers whole frame intervals.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PerturbConfig {
    /// Frames between bursts, U[min, max].
    pub gap_frames: (usize, usize),
    /// Burst length in frames, U[min, max].
    pub burst_frames: (usize, usize),
    /// Steer held during a burst (CARLA units, ±1 = full lock), |steer| ~ U[min, max], sign random.
    pub steer: (f64, f64),
    /// No burst below this speed (m/s): it would not move the car.
    pub min_speed: f64,
}

impl Default for PerturbConfig {
    fn default() -> Self {
        // Measured on 20 training routes: 0.5 m or more off the lane centre in 18 % of the usable samples, 1 m or more
        // in 4 %, p99 1.5 m: the range the model drifts into closed loop (it hits parked cars at ~1 m right).
        // Weaker bursts (0.08–0.22, 2–3 frames) gave 8 % beyond 0.5 m, an additive disturbance almost nothing.
        Self { gap_frames: (12, 24), burst_frames: (2, 4), steer: (0.12, 0.3), min_speed: 3.0 }
    }
}

/// The expert with seeded steering bursts; `Decision::perturbed` says whether this tick's control was disturbed.
pub struct PerturbedExpert {
    pub inner: ExpertAgent,
    cfg: PerturbConfig,
    save_every: usize,
    rng: rand_chacha::ChaCha8Rng,
    /// Frames until the next burst, or left in the current one.
    frames_left: usize,
    /// The steer held while a burst lasts.
    burst_steer: Option<f64>,
}

impl PerturbedExpert {
    pub fn new(ep: &Episode, cfg: PerturbConfig, save_every: usize, seed: u64) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xda27);
        let frames_left = rng.gen_range(cfg.gap_frames.0..=cfg.gap_frames.1);
        Self { inner: ExpertAgent::new(ep), cfg, save_every, rng, frames_left, burst_steer: None }
    }

    /// At a saved frame: count down, and start or end a burst.
    fn next_frame(&mut self, speed: f64, calm: bool) {
        self.frames_left = self.frames_left.saturating_sub(1);
        if self.frames_left > 0 {
            return;
        }
        let c = self.cfg;
        if self.burst_steer.take().is_some() {
            self.frames_left = self.rng.gen_range(c.gap_frames.0..=c.gap_frames.1);
        } else if speed < c.min_speed || !calm {
            self.frames_left = 1; // not now: try again at the next frame
        } else {
            let mag = self.rng.gen_range(c.steer.0..=c.steer.1);
            self.burst_steer = Some(if self.rng.gen_bool(0.5) { mag } else { -mag });
            self.frames_left = self.rng.gen_range(c.burst_frames.0..=c.burst_frames.1);
        }
    }
}

impl Agent for PerturbedExpert {
    fn needs(&self, tick: usize) -> Needs {
        self.inner.needs(tick)
    }

    fn act(&mut self, ep: &Episode, obs: &Observation) -> Result<Decision> {
        let mut d = self.inner.act(ep, obs)?;
        if ep.tick % self.save_every == 0 {
            let (sit, c) = d.expert.as_ref().expect("the expert agent reports its situation");
            // Not next to pedestrians or while the expert is braking for something: a burst there is a crash,
            // and a crashed route is not trained on at all.
            let calm = !sit.pedestrian_close && !c.hazard_brake && sit.leader.is_none_or(|l| l.0 > 15.0);
            self.next_frame(obs.speed, calm);
        }
        if let Some(steer) = self.burst_steer {
            d.control.steer = steer;
            d.perturbed = true;
        }
        Ok(d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::scoring::route_offset;
    use crate::sim::episode::{drive, EpisodeConfig, SensorNoise};
    use crate::sim::town::TownConfig;

    /// Drive one training-town route; per tick: (perturbed, distance of the ego from the dense route).
    fn run(agent: &mut dyn Agent, ep: &mut Episode) -> Vec<(bool, f64)> {
        let mut log = vec![];
        drive(ep, agent, &|_| Needs::default(), &mut |ep, obs, d| {
            let er = &ep.world.ego_route;
            log.push((d.perturbed, route_offset(&er.route, er.progress, [obs.pose.x, obs.pose.y]).1));
            Ok(())
        })
        .unwrap();
        log
    }

    fn episode() -> Episode {
        Episode::new(EpisodeConfig { town: TownConfig { seed: 3, ..Default::default() }, route_seed: 77, vehicles: 0, walkers: 0, max_seconds: 60.0, scenarios: vec![], noise: SensorNoise::default(), route_targets: Default::default() })
    }

    #[test]
    fn bursts_cover_whole_frame_intervals_and_move_the_car_off_the_lane_centre() {
        let mut ep = episode();
        let mut plain_agent = ExpertAgent::new(&ep);
        let plain = run(&mut plain_agent, &mut ep);
        let mut ep = episode();
        let mut agent = PerturbedExpert::new(&ep, PerturbConfig::default(), 5, 1);
        let pert = run(&mut agent, &mut ep);
        let bursts = pert.windows(2).filter(|w| !w[0].0 && w[1].0).count();
        assert!(bursts >= 3, "{bursts} bursts in 60 s");
        // The flag is constant over each saved-frame interval [5j, 5j + 5), so a frame's flag describes the whole
        // drive to the next frame.
        for chunk in pert.chunks(5) {
            assert!(chunk.iter().all(|c| c.0 == chunk[0].0));
        }
        let share = |l: &[(bool, f64)], m: f64| l.iter().filter(|x| x.1 > m).count() as f64 / l.len() as f64;
        assert!(share(&plain, 0.6) < 0.05 && share(&plain, 1.0) == 0.0, "the plain expert strays");
        assert!(share(&pert, 1.0) > 0.05, "bursts put the car 1 m off in only {:.1} % of the ticks", 100.0 * share(&pert, 1.0));
        // ... and the expert brings it back: within 5 s of every burst (not cut short by the next) the car is
        // within 0.3 m of the lane centre again.
        let ends: Vec<usize> = (1..pert.len()).filter(|&i| pert[i - 1].0 && !pert[i].0).collect();
        assert!(ends.len() >= 3);
        for &e in &ends {
            let after = &pert[e..(e + 100).min(pert.len())];
            let until_next = after.iter().take_while(|p| !p.0).count();
            if until_next == 100 {
                assert!(after.iter().any(|p| p.1 < 0.3), "not back within 0.3 m in 5 s after the burst ending at tick {e}");
            }
        }
        let summary = ep.summary("t".into(), 0);
        // (A burst to the left may touch the opposite lane: such a route is not trained on, like a crashed one.)
        assert!(!summary.infractions.iter().any(|i| i.starts_with("Collision")), "{:?}", summary.infractions);
    }
}
