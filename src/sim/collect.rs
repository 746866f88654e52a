//! Expert (or model) drives saved in the TF++ dataset layout ([`crate::dataset`]): 20 Hz simulation, saved every
//! 5th tick (4 Hz), with TF++'s camera-shift twin, DART-style perturbations and DAgger rollout labels on request.
//! Everything written is moved into TF++'s CARLA conventions here, through [`crate::frames`].
use super::dynamics::ExpertConfig;
use super::agents::expert::expert_rollout;
use super::agents::perturb::{PerturbConfig, PerturbedExpert};
use super::agents::ExpertAgent;
use super::episode::{drive, Agent, Episode, EpisodeConfig, Needs, SensorNoise};
use super::scenarios::ScenarioKind;
use super::scoring::RouteSummary;
use crate::dataset::writer::{write_bev_png, write_gz, write_jpg, write_laz};
use crate::dataset::{route_dir, PRED_LEN, ROLLOUT_LABELS};
use crate::frames::{ros_xy_to_carla_f64, ros_xyz_to_carla_f64, yaw_ros_to_carla};
use super::geometry::EgoPose;
use super::town::TownConfig;
use super::world::{CAR_HALF, EGO_HALF, WALKER_HALF};
use anyhow::Result;
use rand::{Rng, SeedableRng};
use serde_json::json;
use std::path::PathBuf;

#[derive(Debug, Clone)]
pub struct CollectConfig {
    pub out: PathBuf,
    pub episode: EpisodeConfig,
    /// Simulation ticks per saved frame (5 → 4 Hz at 20 Hz).
    pub save_every: usize,
    /// Also export the drive as a rosbag2 (MCAP) with carla-ros-bridge topics, in `<route>/bag/`.
    pub bag: bool,
    /// TF++'s camera-shift augmentation: also render `rgb_augmented/` from a camera moved sideways and turned
    /// ([`CameraShift::TFPP`]: U[−1, 1] m and U[−5, 5]°, `tfpp.md` §7), recorded as `augmentation_translation` /
    /// `augmentation_rotation`.
    pub shift_camera: Option<CameraShift>,
    /// DART-style steering bursts (`perturb.rs`); frames then carry `expert_perturbed` (the control after the frame
    /// was disturbed), and the trainer skips samples whose label window holds one.
    pub perturb: Option<PerturbConfig>,
    /// DAgger labels: at every saved frame, roll the expert out from a copy of the world ([`expert_rollout`]) and
    /// store its 8 future waypoints as `expert_waypoints` (CARLA ego frame; `null` when that rollout was not
    /// clean), which the trainer prefers to the driven future. Needed whenever someone other than the expert drives.
    pub rollout_labels: bool,
}

/// The range of the camera-shift twin: a sideways move drawn from U[−max_m, max_m] and a turn from U[−max_deg, max_deg].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraShift {
    pub max_m: f64,
    pub max_deg: f64,
}

impl CameraShift {
    /// TF++ `camera_translation_augmentation_min/max` (m) and `camera_rotation_augmentation_min/max` (degrees).
    pub const TFPP: Self = Self { max_m: 1.0, max_deg: 5.0 };
}

/// The virtual ego of a camera-shift augmentation: moved `shift_m` to the right (CARLA y) and turned `rot_deg`
/// clockwise (CARLA yaw), so that TF++'s label transform p' = R(rot)ᵀ · (p − [0, shift]) is exactly the move into
/// its frame. The camera keeps its usual mount on it.
pub fn shifted_pose(pose: &EgoPose, shift_m: f64, rot_deg: f64) -> EgoPose {
    let p = pose.to_world([0.0, -shift_m, 0.0]);
    EgoPose { x: p.x, y: p.y, yaw: pose.yaw - rot_deg.to_radians() }
}

/// Bag time of sim time 0 (1 s, so no stamp is zero).
const BAG_T0: u64 = 1_000_000_000;

use crate::ros::msgs as M;

fn stamp(t: f64) -> M::Time {
    M::Time::from_secs_f64(1.0 + t)
}



/// A world point in the ego's CARLA frame (x forward, y right).
fn ego_carla(ego: &EgoPose, p: [f64; 2], z: f64) -> [f64; 3] {
    let q = ego.to_ego(&nalgebra::Point3::new(p[0], p[1], z));
    ros_xyz_to_carla_f64([q[0], q[1], q[2]])
}



/// Drive one route with the expert and write it; returns the summary (also written as results.json.gz).
pub fn collect_route(cfg: &CollectConfig, route_index: usize) -> Result<RouteSummary> {
    collect_route_driven(cfg, route_index, None)
}

/// [`collect_route`] with `driver` at the wheel instead of the expert (DAgger: the model drives, the expert labels
/// through `rollout_labels`). The measurements' expert fields (target speed, brake, hazards) are then what the
/// expert would do in the driver's state.
pub fn collect_route_driven(cfg: &CollectConfig, route_index: usize, driver: Option<Box<dyn Agent>>) -> Result<RouteSummary> {
    if driver.is_some() && !cfg.rollout_labels {
        anyhow::bail!("a collection driven by another agent needs rollout labels (the driven future is not the expert's)");
    }
    let mut ep = Episode::new(cfg.episode.clone());
    let town_seed = cfg.episode.town.seed;
    let dir = route_dir(&cfg.out, town_seed, route_index);
    let stem = dir.file_name().unwrap().to_string_lossy().to_string();
    for sub in ["rgb", "lidar", "measurements", "boxes", "bev_semantics"] {
        std::fs::create_dir_all(dir.join(sub))?;
    }
    if cfg.shift_camera.is_some() {
        std::fs::create_dir_all(dir.join("rgb_augmented"))?;
        std::fs::create_dir_all(dir.join("bev_semantics_augmented"))?;
    }
    let mut aug_rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.episode.route_seed ^ 0x5a17_cafe);
    let mut bag = if cfg.bag { Some(crate::bag::BagWriter::create(&dir.join("bag"))?) } else { None };
    if let Some(b) = bag.as_mut() {
        let poses = ep.targets.iter().map(|p| M::PoseStamped { header: M::Header { stamp: M::Time::default(), frame_id: "map".into() }, pose: M::Pose { position: M::Point { x: p[0], y: p[1], z: 0.0 }, ..Default::default() } }).collect();
        b.write("/carla/ego_vehicle/waypoints", "nav_msgs/msg/Path", BAG_T0, &M::Path { header: M::Header { stamp: stamp(0.0), frame_id: "map".into() }, poses })?;
    }
    let save_every = cfg.save_every;
    let mut agent: Box<dyn Agent> = match (driver, cfg.perturb) {
        (Some(d), _) => d,
        (None, Some(p)) => Box::new(PerturbedExpert::new(&ep, p, save_every, cfg.episode.route_seed)),
        (None, None) => Box::new(ExpertAgent::new(&ep)),
    };
    let mut frame = 0usize;
    // A saved frame needs this tick's half sweep and the previous tick's; no other tick is sensed.
    let needs = |tick: usize| Needs { lidar: tick % save_every == 0 || (tick + 1) % save_every == 0, camera: tick % save_every == 0 };
    drive(&mut ep, agent.as_mut(), &needs, &mut |ep, obs, d| {
        let world = &ep.world;
        let time = world.time;
        let pose = obs.pose;
        let t_ns = BAG_T0 + (time * 1e9) as u64;
        let h = |f: &str| M::Header { stamp: stamp(time), frame_id: f.into() };
        if let Some(b) = bag.as_mut() {
            b.write("/clock", "rosgraph_msgs/msg/Clock", t_ns, &M::Clock { clock: stamp(time) })?;
            b.write("/carla/ego_vehicle/speedometer", "std_msgs/msg/Float32", t_ns, &M::Float32 { data: obs.speed as f32 })?;
            b.write("/carla/ego_vehicle/odometry", "nav_msgs/msg/Odometry", t_ns, &super::ros_bridge::odometry(&pose, obs.speed, h("map")))?;
        }
        // A driver may sense other ticks too; frames are saved only every `save_every`.
        let (Some(rgb), Some(sweep)) = (&obs.rgb, &obs.sweep) else { return Ok(()) };
        if ep.tick % save_every != 0 {
            return Ok(());
        }
        let (sit, ctl) = match &d.expert {
            Some(e) => e.clone(),
            None => {
                let sit = world.ego_situation();
                let ctl = ExpertAgent::taking_over(world).expert.step(&world.ego, &sit);
                (sit, ctl)
            }
        };
        let m = ep.lidar.pos;
        let pts: Vec<[f64; 3]> = sweep.iter().map(|p| ros_xyz_to_carla_f64([p[0] as f64 + m[0], p[1] as f64 + m[1], p[2] as f64 + m[2]])).collect();
        write_laz(&dir.join(format!("lidar/{frame:04}.laz")), &pts)?;
        if let Some(b) = bag.as_mut() {
            let cam = &ep.camera;
            b.write("/carla/ego_vehicle/rgb_front/image", "sensor_msgs/msg/Image", t_ns, &super::ros_bridge::bgra_image(rgb, cam.width, cam.height, h("ego_vehicle/rgb_front")))?;
            b.write("/carla/ego_vehicle/lidar", "sensor_msgs/msg/PointCloud2", t_ns, &super::ros_bridge::point_cloud(sweep, h("ego_vehicle/lidar")))?;
        }
        let save_jpg = |rgb: Vec<u8>, sub: &str| write_jpg(&dir.join(format!("{sub}/{frame:04}.jpg")), rgb, ep.camera.width, ep.camera.height);
        save_jpg(rgb.clone(), "rgb")?;
        // BEV semantic labels draw no random numbers, so every other file stays as it was without them.
        let save_bev = |p: &EgoPose, sub: &str| write_bev_png(&dir.join(format!("{sub}/{frame:04}.png")), super::bev::bev_semantics(world, p));
        save_bev(&pose, "bev_semantics")?;
        let (mut aug_t, mut aug_r) = (0.0, 0.0);
        if let Some(range) = cfg.shift_camera {
            aug_t = aug_rng.gen_range(-range.max_m..=range.max_m);
            aug_r = aug_rng.gen_range(-range.max_deg..=range.max_deg);
            let shifted_ego = shifted_pose(&pose, aug_t, aug_r);
            let mut shifted = ep.camera.render(&world.scene(), &shifted_ego);
            super::episode::add_camera_noise(&mut shifted, ep.cfg.noise.camera_levels, &mut aug_rng);
            save_jpg(shifted, "rgb_augmented")?;
            save_bev(&shifted_ego, "bev_semantics_augmented")?;
        }
        let er = &world.ego_route;
        let progress = er.progress;
        let route = &er.route;
        let la = (ExpertConfig::default().lookahead + 0.3 * obs.speed).round() as usize;
        let aim = ego_carla(&pose, route[(progress + la).min(route.len() - 1)], 0.0);
        let dense: Vec<[f64; 2]> = route[progress..(progress + 20).min(route.len())].iter().map(|p| { let q = ego_carla(&pose, *p, 0.0); [q[0], q[1]] }).collect();
        let (cy, sy) = (yaw_ros_to_carla(pose.yaw).cos(), yaw_ros_to_carla(pose.yaw).sin());
        let g = ros_xy_to_carla_f64([pose.x, pose.y]);
        let in_junction = er.junctions.iter().any(|&n| { let jn = world.town.nodes[n]; (jn[0] - pose.x).hypot(jn[1] - pose.y) < ExpertConfig::default().junction_radius });
        let tp_e = ego_carla(&pose, obs.target_world, 0.0);
        let tpn_e = ego_carla(&pose, obs.target_next_world, 0.0);
        let angle = aim[1].atan2(aim[0]).to_degrees() / 90.0;
        let mut meas = json!({
            "pos_global": g, "theta": yaw_ros_to_carla(pose.yaw), "speed": obs.speed,
            "ego_matrix": [[cy, -sy, 0.0, g[0]], [sy, cy, 0.0, g[1]], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
            "target_point": [tp_e[0], tp_e[1]],
            "target_point_next": [tpn_e[0], tpn_e[1]],
            "aim_wp": [aim[0], aim[1]], "route": dense,
            "command": obs.command.code(), "next_command": obs.next_command.code(),
            "target_speed": ctl.target_speed, "steer": ctl.steer, "throttle": ctl.throttle, "brake": ctl.hazard_brake,
            "control_brake": ctl.brake > 0.0, "angle": angle,
            "junction": in_junction, "vehicle_hazard": sit.leader.is_some_and(|l| l.0 < 8.0) || sit.hazard_in.is_some_and(|d| d < 8.0),
            "light_hazard": sit.red_light_in.is_some_and(|d| d < 10.0), "walker_hazard": sit.pedestrian_close,
            "stop_sign_hazard": sit.stop_in.is_some_and(|d| d < 10.0), "stop_sign_close": sit.stop_in.is_some(), "walker_close": sit.pedestrian_close,
            "augmentation_translation": aug_t, "augmentation_rotation": aug_r
        });
        if cfg.rollout_labels {
            let r = expert_rollout(ep, save_every, PRED_LEN);
            meas["expert_waypoints"] = if r.clean {
                json!(r.positions.iter().map(|p| { let q = ego_carla(&pose, *p, 0.0); [q[0], q[1]] }).collect::<Vec<_>>())
            } else {
                serde_json::Value::Null
            };
        }
        if cfg.perturb.is_some() {
            // Only when perturbing, so that plain collections stay byte-identical to earlier ones.
            meas["expert_perturbed"] = json!(d.perturbed);
        }
        write_gz(&dir.join(format!("measurements/{frame:04}.json.gz")), &meas)?;
        write_gz(&dir.join(format!("boxes/{frame:04}.json.gz")), &boxes(ep, &pose, &pts, obs.speed))?;
        frame += 1;
        Ok(())
    })?;
    if let Some(b) = bag {
        b.finish()?;
    }
    let summary = ep.summary(stem, frame);
    let mut results = json!({
        "scores": {"score_composed": summary.driving_score, "score_route": summary.route_completion, "score_penalty": summary.infraction_score},
        "infractions": summary.infractions, "meta": {"duration_game": summary.seconds, "town_seed": town_seed, "route_seed": cfg.episode.route_seed, "scenarios": summary.scenarios},
    });
    if cfg.rollout_labels {
        // The score is the driver's, the labels the expert's: the trainer keeps such a route at any score.
        results["meta"]["labels"] = json!(ROLLOUT_LABELS);
    }
    if cfg.episode.noise != SensorNoise::default() {
        // Noise or hidden heads change only what the data shows, so the data says so itself.
        results["meta"]["sensors"] = json!(cfg.episode.noise);
    }
    write_gz(&dir.join("results.json.gz"), &results)?;
    Ok(summary)
}




/// TF++ `boxes/*.json.gz`: the ego, cars and walkers within 40 m (with LiDAR hit counts), lights and stop signs.
fn boxes(ep: &Episode, pose: &EgoPose, pts: &[[f64; 3]], speed: f64) -> serde_json::Value {
    let world = &ep.world;
    let count_in = |c: [f64; 3], h: [f64; 3], yaw_rel: f64| pts.iter().filter(|p| {
        let (s, co) = yaw_rel.sin_cos();
        let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
        (co * dx + s * dy).abs() <= h[0] && (-s * dx + co * dy).abs() <= h[1] && (p[2] - c[2]).abs() <= h[2]
    }).count();
    let mut boxes = vec![json!({"class": "ego_car", "extent": EGO_HALF, "position": [0.0, 0.0, 0.0], "yaw": 0.0, "distance": 0.0, "id": 0, "speed": speed})];
    for v in &world.vehicles {
        let (p, yaw) = v.pose();
        let c = ego_carla(pose, p, CAR_HALF[2]);
        let d = c[0].hypot(c[1]);
        if d < 40.0 {
            let yaw_rel = -(yaw - pose.yaw);
            boxes.push(json!({"class": "car", "extent": CAR_HALF, "position": c, "yaw": yaw_rel, "distance": d, "id": v.id,
                "num_points": count_in(c, CAR_HALF, yaw_rel), "speed": v.v, "brake": false}));
        }
    }
    for (i, w) in world.walkers.iter().enumerate() {
        let c = ego_carla(pose, w.position(), WALKER_HALF[2]);
        let d = c[0].hypot(c[1]);
        if d < 40.0 {
            boxes.push(json!({"class": "walker", "extent": WALKER_HALF, "position": c, "yaw": 0.0, "distance": d, "id": 1000 + i,
                "num_points": count_in(c, WALKER_HALF, 0.0), "speed": w.speed}));
        }
    }
    let progress = world.ego_route.progress;
    let affects = |n: usize, k: usize| world.ego_route.entries.iter().any(|e| e.node == n && e.link == k && e.line + 1 >= progress);
    for (i, &(n, p, k)) in world.town.lights.iter().enumerate() {
        let c = ego_carla(pose, p, 2.5);
        let d = c[0].hypot(c[1]);
        if d < 40.0 {
            boxes.push(json!({"class": "traffic_light", "extent": [0.15, 0.15, 2.5], "position": c, "yaw": 0.0, "distance": d, "id": 2000 + i,
                "state": format!("{:?}", world.light(n, k)), "affects_ego": affects(n, k)}));
        }
    }
    for (i, &(n, p, k)) in world.town.stop_signs.iter().enumerate() {
        let c = ego_carla(pose, p, 2.5);
        let d = c[0].hypot(c[1]);
        if d < 40.0 {
            boxes.push(json!({"class": "stop_sign", "extent": [0.04, 0.38, 0.38], "position": c, "yaw": 0.0, "distance": d, "id": 3000 + i, "affects_ego": affects(n, k)}));
        }
    }
    serde_json::Value::Array(boxes)
}

/// A whole collection: `routes` routes, town seeds round-robin over 0..`towns`, driven in parallel.
#[derive(Debug, Clone)]
pub struct CollectPlan {
    pub out: PathBuf,
    pub routes: usize,
    /// Town seeds are taken round-robin from 0..towns (below the evaluation towns, 100 and up).
    pub towns: u64,
    pub seed: u64,
    pub seconds: f64,
    pub vehicles: usize,
    pub walkers: usize,
    /// Adversarial scenarios per route, kinds drawn at random (seeded).
    pub scenarios_per_route: usize,
    pub jobs: usize,
    pub bag: bool,
    pub shift_camera: Option<CameraShift>,
    pub perturb: bool,
    /// DAgger: these weights drive (without the safety rule) and the expert labels every frame by its rollout.
    pub model: Option<crate::model::LoadOptions>,
    pub rollout_labels: bool,
    /// With a model driving: infer every this many 20 Hz ticks, holding the control in between.
    pub infer_every: usize,
    pub noise: SensorNoise,
    pub route_targets: super::episode::RouteTargets,
}

/// Run a [`CollectPlan`]; writes every route and `collect_summary.json`, returns the routes' summaries.
pub fn collect_routes(plan: &CollectPlan) -> Result<Vec<RouteSummary>> {
    if plan.towns > 100 {
        anyhow::bail!("towns {}: town seeds 100 and up are the held-out evaluation towns", plan.towns);
    }
    if plan.model.is_some() && plan.perturb {
        anyhow::bail!("perturbing disturbs the expert; with a model policy the model drives");
    }
    if let Some(m) = &plan.model {
        m.load()?; // a bad weights file stops here, before any route starts
    }
    let seed = plan.seed;
    let results = super::parallel(plan.routes, plan.jobs, "routes", |i| {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed * 100_000 + i as u64);
        let kinds: Vec<ScenarioKind> = (0..plan.scenarios_per_route).map(|_| ScenarioKind::ALL[rng.gen_range(0..5)]).collect();
        let episode = EpisodeConfig {
            town: TownConfig { seed: i as u64 % plan.towns.max(1), ..Default::default() },
            route_seed: seed * 100_000 + i as u64,
            vehicles: plan.vehicles,
            walkers: plan.walkers,
            max_seconds: plan.seconds,
            scenarios: kinds,
            noise: plan.noise,
            route_targets: plan.route_targets,
        };
        let driver: Option<Box<dyn Agent>> = match &plan.model {
            Some(load) => {
                let (m, _) = load.load()?;
                // The policy as `sim eval --lambda none` drives it: the config's sampling, a random candidate and
                // its own speed, seeded per route.
                let route_seed = seed as i64 * 1_000_003 + i as i64;
                let sampling = crate::pipeline::SamplingOverrides { seed: route_seed, ..Default::default() }.resolve(&m);
                let planning = crate::planning::PlanningConfig { lambda: None, seed: route_seed as u64, ..Default::default() };
                let pipe = crate::pipeline::Pipeline::new(m, sampling, Default::default(), planning)?;
                Some(Box::new(super::agents::model::ModelAgent::new(pipe, plan.infer_every, format!("route{i}"))))
            }
            None => None,
        };
        let cfg = CollectConfig { out: plan.out.clone(), episode, save_every: 5, bag: plan.bag, shift_camera: plan.shift_camera, perturb: plan.perturb.then(Default::default), rollout_labels: plan.rollout_labels || plan.model.is_some() };
        collect_route_driven(&cfg, i, driver)
    })?;
    std::fs::create_dir_all(&plan.out)?;
    std::fs::write(plan.out.join("collect_summary.json"), serde_json::to_string_pretty(&results)?)?;
    Ok(results)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::scenarios::ScenarioKind;

    /// Centroid (u, v) of the pure-red pixels.
    fn red_centroid(img: &[u8], w: usize) -> (f64, f64, f64) {
        let (mut su, mut sv, mut n) = (0.0, 0.0, 0.0);
        for (i, p) in img.chunks_exact(3).enumerate() {
            if p[0] > 100 && p[1] < 30 && p[2] < 30 {
                su += (i % w) as f64 + 0.5;
                sv += (i / w) as f64 + 0.5;
                n += 1.0;
            }
        }
        (su / n, sv / n, n)
    }

    #[test]
    fn the_shifted_camera_sees_what_the_trainers_label_transform_predicts() {
        use crate::sim::geometry::{Box3, Class, Scene};
        // A thin red post 15 m ahead and 2 m to the right (CARLA y = +2) of an ego at a non-trivial world pose.
        let pose = EgoPose { x: 40.0, y: -12.0, yaw: 2.2 };
        let c = pose.to_world([15.0, -2.0, 1.0]);
        let mut scene = Scene::new(Box::new(|_, _| [80, 80, 80]));
        scene.boxes.push(Box3 { center: [c.x, c.y, c.z], half: [0.1, 0.1, 1.0], yaw: 0.0, color: [255, 0, 0], class: Class::Pole });
        let cam = super::super::sensors::Camera::default();
        let (shift, rot) = (0.8, 4.0);
        let img = cam.render(&scene, &shifted_pose(&pose, shift, rot));
        let (u, v, n) = red_centroid(&img, 1024);
        assert!(n > 20.0, "post visible ({n} px)");
        // The trainer moves the post into the shifted frame; the camera model projects it (REP-103: y = −CARLA y).
        let p = crate::dataset::reader::into_shifted_frame([15.0, 2.0], shift as f32, rot as f32);
        let (pu, pv) = cam.project([p[0] as f64, -p[1] as f64, 1.0]).unwrap();
        assert!((u - pu).abs() < 1.5 && (v - pv).abs() < 1.5, "seen at ({u:.1}, {v:.1}), predicted ({pu:.1}, {pv:.1})");
        // Without the shift the post is elsewhere, so the check above can fail.
        let (u0, _, _) = red_centroid(&cam.render(&scene, &pose), 1024);
        assert!((u0 - u).abs() > 20.0, "unshifted {u0:.1} vs shifted {u:.1}");
    }

    #[test]
    fn rollout_labels_are_the_experts_future_and_keep_a_route_someone_else_drove() {
        use crate::dataset::reader::{find_routes, frame_labels, read_measurements, sample_indices, waypoint_labels};
        let out = std::env::temp_dir().join(format!("endfuser_rollout_{}", std::process::id()));
        let episode = EpisodeConfig { town: TownConfig { seed: 3, ..Default::default() }, route_seed: 3003, vehicles: 6, walkers: 3, max_seconds: 16.0, scenarios: vec![], noise: Default::default(), route_targets: Default::default() };
        let cfg = CollectConfig { out: out.clone(), episode, save_every: 5, bag: false, shift_camera: None, perturb: None, rollout_labels: true };
        // The expert drives: its stored rollouts are the driven future that TF++'s label computes from ego_matrix.
        collect_route(&cfg, 0).unwrap();
        let expert_route = crate::dataset::reader::Route { dir: route_dir(&out, 3, 0), frames: 64, stride: 1 };
        let ms = read_measurements(&expert_route).unwrap();
        let idx = sample_indices(&ms);
        assert_eq!(idx.len(), crate::dataset::reader::sample_range(64).len(), "every rollout of the expert's own drive is clean");
        for &i in &idx {
            let (stored, driven) = (frame_labels(&ms, i, &expert_route.dir).unwrap(), waypoint_labels(&ms, i, &expert_route.dir).unwrap());
            for (a, b) in stored.iter().zip(&driven) {
                assert!((a[0] - b[0]).abs() < 1e-4 && (a[1] - b[1]).abs() < 1e-4, "frame {i}: rollout {stored:?}, driven {driven:?}");
            }
        }
        // Someone else drives: the labels are the expert's, not the driven future, and the route is trained on
        // although its score is not 100.
        let probe = Episode::new(cfg.episode.clone());
        let s = collect_route_driven(&cfg, 1, Some(Box::new(crate::sim::agents::expert::Weaver(ExpertAgent::new(&probe))))).unwrap();
        assert!(s.driving_score < 100.0, "the weaving drive scores {}", s.driving_score);
        let routes = find_routes(std::slice::from_ref(&out), false).unwrap();
        assert_eq!(routes.len(), 2, "{routes:?}");
        let weaved = &routes[1];
        let ms = read_measurements(weaved).unwrap();
        let apart = sample_indices(&ms).into_iter().filter(|&i| {
            let (stored, driven) = (frame_labels(&ms, i, &weaved.dir).unwrap(), waypoint_labels(&ms, i, &weaved.dir).unwrap());
            (stored[7][0] - driven[7][0]).hypot(stored[7][1] - driven[7][1]) > 0.5
        });
        assert!(apart.count() >= 5, "the expert's labels differ from the weaving drive");
        std::fs::remove_dir_all(&out).ok();
    }

    #[test]
    fn results_record_sensor_settings_that_are_not_the_default() {
        let out = std::env::temp_dir().join(format!("endfuser_sensors_{}", std::process::id()));
        let meta = |noise: SensorNoise, i: usize| {
            let episode = EpisodeConfig { town: TownConfig { seed: 5, ..Default::default() }, route_seed: 77, vehicles: 0, walkers: 0, max_seconds: 0.5, scenarios: vec![], noise, route_targets: Default::default() };
            collect_route(&CollectConfig { out: out.clone(), episode, save_every: 5, bag: false, shift_camera: None, perturb: None, rollout_labels: false }, i).unwrap();
            let f = std::fs::File::open(route_dir(&out, 5, i).join("results.json.gz")).unwrap();
            let r: serde_json::Value = serde_json::from_reader(flate2::read::GzDecoder::new(f)).unwrap();
            r["meta"].clone()
        };
        assert!(meta(SensorNoise::default(), 0).get("sensors").is_none(), "a plain collection is written as before");
        let hidden = meta(SensorNoise { hide_light_heads: true, ..Default::default() }, 1);
        assert_eq!(hidden["sensors"]["hide_light_heads"], true, "{hidden}");
        assert_eq!(hidden["sensors"]["camera_levels"], 0.0);
        std::fs::remove_dir_all(&out).ok();
    }

    #[test]
    fn a_collected_route_has_consistent_frames_and_labels() {
        let out = std::env::temp_dir().join(format!("endfuser_collect_{}", std::process::id()));
        let episode = EpisodeConfig { town: TownConfig { seed: 5, ..Default::default() }, route_seed: 77, vehicles: 6, walkers: 3, max_seconds: 6.0, scenarios: vec![ScenarioKind::CutIn], noise: Default::default(), route_targets: Default::default() };
        let s = collect_route(&CollectConfig { out: out.clone(), episode, save_every: 5, bag: false, shift_camera: Some(CameraShift::TFPP), perturb: None, rollout_labels: false }, 0).unwrap();
        // 6 s at 20 Hz saved every 5th tick: 24 frames, each with all four files.
        assert_eq!(s.frames, 24);
        for sub in ["rgb", "rgb_augmented", "lidar", "measurements", "boxes", "bev_semantics", "bev_semantics_augmented"] {
            assert_eq!(std::fs::read_dir(route_dir(&out, 5, 0).join(sub)).unwrap().count(), 24, "{sub}");
        }
        // Camera-shift draws within TF++'s ranges, different per frame; the trainer reads the twins.
        let route = crate::dataset::reader::Route { dir: route_dir(&out, 5, 0), frames: 24, stride: 1 };
        let twins = crate::dataset::reader::load_route_with(&route, true).unwrap();
        assert!(!twins.is_empty());
        let mut shifts = vec![];
        for i in 0..24 {
            let f = std::fs::File::open(route_dir(&out, 5, 0).join(format!("measurements/{i:04}.json.gz"))).unwrap();
            let m: serde_json::Value = serde_json::from_reader(flate2::read::GzDecoder::new(f)).unwrap();
            let (t, r) = (m["augmentation_translation"].as_f64().unwrap(), m["augmentation_rotation"].as_f64().unwrap());
            assert!(t.abs() <= CameraShift::TFPP.max_m && r.abs() <= CameraShift::TFPP.max_deg, "frame {i}: {t} m, {r}°");
            shifts.push(t);
        }
        assert!(shifts.windows(2).any(|w| w[0] != w[1]));
        for (plain, twin) in &twins {
            let twin = twin.as_ref().expect("a twin per frame");
            assert_eq!(plain.points.len(), twin.points.len());
            assert_ne!(plain.target_point, twin.target_point);
        }
        // BEV labels: every car of boxes/ (CARLA ego frame) is class 9 at its centre pixel (tfpp.md §3: row ↔ y,
        // col ↔ x, 4 px/m), and in the twin's label at the centre moved by the trainer's label transform.
        let (mut checked, mut hits, mut twin_hits) = (0, 0, 0);
        let pixel = |p: [f32; 2]| -> Option<usize> {
            let (row, col) = (((p[1] + 32.0) * 4.0).floor(), ((p[0] + 32.0) * 4.0).floor());
            (row >= 0.0 && col >= 0.0 && row < 256.0 && col < 256.0).then(|| row as usize * 256 + col as usize)
        };
        let png = |sub: &str, i: usize| image::open(route_dir(&out, 5, 0).join(format!("{sub}/{i:04}.png"))).unwrap().to_luma8().into_raw();
        for i in 0..24 {
            let f = std::fs::File::open(route_dir(&out, 5, 0).join(format!("boxes/{i:04}.json.gz"))).unwrap();
            let b: serde_json::Value = serde_json::from_reader(flate2::read::GzDecoder::new(f)).unwrap();
            let m = std::fs::File::open(route_dir(&out, 5, 0).join(format!("measurements/{i:04}.json.gz"))).unwrap();
            let m: serde_json::Value = serde_json::from_reader(flate2::read::GzDecoder::new(m)).unwrap();
            let (t, r) = (m["augmentation_translation"].as_f64().unwrap() as f32, m["augmentation_rotation"].as_f64().unwrap() as f32);
            let (bev, bev_twin) = (png("bev_semantics", i), png("bev_semantics_augmented", i));
            for car in b.as_array().unwrap().iter().filter(|c| c["class"] == "car") {
                let c = [car["position"][0].as_f64().unwrap() as f32, car["position"][1].as_f64().unwrap() as f32];
                let (Some(p), Some(q)) = (pixel(c), pixel(crate::dataset::reader::into_shifted_frame(c, t, r))) else { continue };
                checked += 1;
                hits += usize::from(bev[p] == 9);
                twin_hits += usize::from(bev_twin[q] == 9);
            }
        }
        assert!(checked >= 5, "{checked} cars checked");
        assert!(hits == checked && twin_hits == checked, "plain {hits}/{checked}, twin {twin_hits}/{checked}");
        std::fs::remove_dir_all(&out).ok();
    }
}
