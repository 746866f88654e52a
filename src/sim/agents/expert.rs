//! The privileged rule-based expert as an agent, and its rollout from a copy of the world (DAgger labels).
use crate::sim::episode::{Agent, Control, Decision, Episode, Needs, Observation, DT};
use crate::sim::scenarios::fire;
use crate::sim::world::World;
use anyhow::Result;

/// The privileged rule-based expert as an agent.
pub struct ExpertAgent {
    pub expert: crate::sim::dynamics::Expert,
}

impl ExpertAgent {
    pub fn new(ep: &Episode) -> Self {
        Self::taking_over(&ep.world)
    }

    /// The expert as it would drive from the world's current state: its only state is its route progress, which
    /// the world tracks with the same rule (`advance_progress` on the ego's position), so an expert made here at any
    /// tick of an expert drive is the one that drove it.
    pub fn taking_over(world: &World) -> Self {
        let er = &world.ego_route;
        let junctions = er.junctions.iter().map(|&n| world.town.nodes[n]).collect();
        let mut expert = crate::sim::dynamics::Expert::new(Default::default(), er.route.clone(), junctions);
        expert.progress = er.progress;
        Self { expert }
    }
}

/// What the expert would drive from here, for DAgger labels: the ego's world positions after every
/// `ticks_per_point` of `points × ticks_per_point` expert-driven ticks on a copy of the world, and whether that
/// drive stayed clean (no infraction and no route deviation). The agent's own drive continues untouched.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertRollout {
    pub positions: Vec<[f64; 2]>,
    pub clean: bool,
}

pub fn expert_rollout(ep: &Episode, ticks_per_point: usize, points: usize) -> ExpertRollout {
    let mut w = ep.world.clone();
    let mut scenarios = ep.scenarios.clone();
    let mut expert = ExpertAgent::taking_over(&ep.world).expert;
    let infractions = w.infractions.len();
    let mut positions = Vec::with_capacity(points);
    for tick in 1..=ticks_per_point * points {
        let c = expert.step(&w.ego, &w.ego_situation());
        fire(&mut w, &mut scenarios);
        w.step(c.throttle, c.brake, c.steer, false, DT);
        if tick % ticks_per_point == 0 {
            positions.push([w.ego.x, w.ego.y]);
        }
    }
    let clean = w.infractions.len() == infractions && w.ego_route.criteria.deviated_at.is_none();
    ExpertRollout { positions, clean }
}

impl Agent for ExpertAgent {
    fn needs(&self, _: usize) -> Needs {
        Needs::default()
    }

    fn act(&mut self, ep: &Episode, _: &Observation) -> Result<Decision> {
        let sit = ep.world.ego_situation();
        let c = self.expert.step(&ep.world.ego, &sit);
        Ok(Decision { control: Control { throttle: c.throttle, brake: c.brake, steer: c.steer, reverse: false }, expert: Some((sit, c)), perturbed: false })
    }
}


/// The expert, steering hard right for 0.75 s every 4 s once moving (a DART-like burst), and reporting no expert
/// labels, as a model agent does: someone else's drive, for the DAgger tests.
#[cfg(test)]
pub(crate) struct Weaver(pub ExpertAgent);

#[cfg(test)]
impl Agent for Weaver {
    fn needs(&self, _: usize) -> Needs {
        Needs::default()
    }
    fn act(&mut self, ep: &Episode, obs: &Observation) -> Result<Decision> {
        let mut d = self.0.act(ep, obs)?;
        if ep.tick >= 60 && ep.tick % 80 < 15 {
            d.control.steer = 0.3;
        }
        d.expert = None;
        Ok(d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::episode::{drive, EpisodeConfig};
    use crate::sim::scenarios::ScenarioKind;

    fn off_route(route: &[[f64; 2]], p: [f64; 2]) -> f64 {
        route.windows(2).map(|w| crate::sim::town::seg_dist(p, w[0], w[1]).0).fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn the_experts_rollout_is_its_own_future_and_brings_a_drifted_car_back() {
        let cfg = EpisodeConfig { max_seconds: 40.0, ..EpisodeConfig::evaluation(3, 3003, vec![ScenarioKind::ALL[0], ScenarioKind::ALL[2]]) };
        // 1. The expert drives: a rollout from a copy of the world at any tick is exactly what then happened.
        let mut ep = Episode::new(cfg.clone());
        let (mut rollouts, mut path) = (vec![], vec![]);
        let mut expert = ExpertAgent::new(&ep);
        drive(&mut ep, &mut expert, &|_| Needs::default(), &mut |ep, _, _| {
            if ep.tick % 5 == 0 {
                rollouts.push((ep.tick, expert_rollout(&ep, 5, 8)));
            }
            path.push([ep.world.ego.x, ep.world.ego.y]);
            Ok(())
        })
        .unwrap();
        path.push([ep.world.ego.x, ep.world.ego.y]);
        let mut compared = 0;
        for (t, r) in rollouts.iter().filter(|(t, _)| t + 40 < path.len()) {
            let future: Vec<[f64; 2]> = (1..=8).map(|k| path[t + 5 * k]).collect();
            assert_eq!(r.positions, future, "tick {t}");
            assert!(r.clean, "tick {t}: the expert's own drive has no infraction");
            compared += 1;
        }
        assert!(compared > 100, "{compared} rollouts compared");
        // 2. Someone else drives and knocks the car off its lane: the expert's rollout from there steers back.
        let mut ep = Episode::new(cfg);
        let mut drifted = vec![];
        let mut agent = Weaver(ExpertAgent::new(&ep));
        drive(&mut ep, &mut agent, &|_| Needs::default(), &mut |ep, _, _| {
            let route = &ep.world.ego_route.route;
            let off = off_route(route, [ep.world.ego.x, ep.world.ego.y]);
            if ep.tick % 5 == 0 && off > 0.7 && ep.world.ego.v > 3.0 {
                let r = expert_rollout(&ep, 5, 8);
                drifted.push((ep.tick, off, off_route(route, *r.positions.last().unwrap()), r.clean));
            }
            Ok(())
        })
        .unwrap();
        assert!(drifted.len() >= 5, "{} drifted frames", drifted.len());
        for (t, off, back, clean) in &drifted {
            assert!(*clean && *back < 0.5 * off, "tick {t}: {off:.2} m off the route, {back:.2} m after the expert's 2 s (clean: {clean})");
        }
    }
}
