//! Expert drives saved in the TF++ dataset layout (`tfpp.md` §7): `rgb/%04d.jpg`, `lidar/%04d.laz` (CARLA ego
//! frame, both half sweeps), `measurements/%04d.json.gz`, `boxes/%04d.json.gz`, `results.json.gz`; 20 Hz simulation,
//! saved every 5th tick (4 Hz). Conversions into TF++'s CARLA conventions (y right, yaw clockwise-positive,
//! left-handed world) happen here, once, for everything written.
use super::dynamics::{Bicycle, Expert, ExpertConfig};
use super::geometry::EgoPose;
use super::sensors::{Camera, Lidar};
use super::town::{Town, TownConfig};
use super::world::{World, CAR_HALF, EGO_HALF, WALKER_HALF};
use crate::planning::route_target;
use anyhow::{Context, Result};
use rand::SeedableRng;
use serde_json::json;
use std::collections::VecDeque;
use std::io::Write;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone)]
pub struct CollectConfig {
    pub out: PathBuf,
    pub town: TownConfig,
    pub route_seed: u64,
    pub vehicles: usize,
    pub walkers: usize,
    pub max_seconds: f64,
    /// Simulation ticks per saved frame (5 → 4 Hz at 20 Hz).
    pub save_every: usize,
    /// Write sensors and labels (false: drive and score only, as the evaluation does).
    pub write: bool,
    /// Also export the drive as a rosbag2 (MCAP) with carla-ros-bridge topics, in `<route>/bag/`.
    pub bag: bool,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct RouteSummary {
    pub dir: PathBuf,
    pub frames: usize,
    pub route_completion: f64,
    pub infraction_score: f64,
    pub driving_score: f64,
    pub infractions: Vec<String>,
    pub seconds: f64,
    /// Distance the ego drove, km.
    pub km: f64,
    pub route_km: f64,
    pub timeout: bool,
    pub blocked: bool,
    pub collisions_pedestrian: usize,
    pub collisions_vehicle: usize,
    pub collisions_static: usize,
    pub red_lights: usize,
}

const DT: f64 = 0.05;
/// Bag time of sim time 0 (1 s, so no stamp is zero).
const BAG_T0: u64 = 1_000_000_000;

use crate::ros::msgs as M;

fn stamp(t: f64) -> M::Time {
    M::Time::from_secs_f64(1.0 + t)
}

fn write_gz(path: &Path, v: &serde_json::Value) -> Result<()> {
    let f = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut gz = flate2::write::GzEncoder::new(f, flate2::Compression::fast());
    gz.write_all(serde_json::to_string(v)?.as_bytes())?;
    gz.finish()?;
    Ok(())
}

/// World (REP-103-like) → CARLA world: y flips.
fn carla_xy(p: [f64; 2]) -> [f64; 2] {
    [p[0], -p[1]]
}

/// A world point in the ego's CARLA frame (x forward, y right).
fn ego_carla(ego: &EgoPose, p: [f64; 2], z: f64) -> [f64; 3] {
    let q = ego.to_ego(&nalgebra::Point3::new(p[0], p[1], z));
    [q[0], -q[1], q[2]]
}

fn write_laz(path: &Path, pts: &[[f64; 3]]) -> Result<()> {
    let mut b = las::Builder::default();
    b.point_format = las::point::Format::new(0)?;
    let min = |k: usize| pts.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min);
    let off = [min(0), min(1), min(2)].map(|m| if m.is_finite() { m } else { 0.0 });
    b.transforms = las::Vector {
        x: las::Transform { scale: 0.001, offset: off[0] },
        y: las::Transform { scale: 0.001, offset: off[1] },
        z: las::Transform { scale: 0.001, offset: off[2] },
    };
    let mut w = las::Writer::from_path(path, b.into_header()?).with_context(|| format!("creating {}", path.display()))?;
    for p in pts {
        w.write_point(las::Point { x: p[0], y: p[1], z: p[2], ..Default::default() })?;
    }
    w.close()?;
    Ok(())
}

/// Drive one route with the expert and write it; returns the summary (also written as results.json.gz).
pub fn collect_route(cfg: &CollectConfig, route_index: usize) -> Result<RouteSummary> {
    let town = Town::generate(cfg.town.clone());
    let j = town.random_route(cfg.route_seed, 3);
    let route = town.lane_route(&j);
    let tps: Vec<[f64; 2]> = Town::target_points(&route, 30.0);
    let junctions: Vec<[f64; 2]> = j.iter().map(|&n| town.nodes[n]).collect();
    let yaw = (route[1][1] - route[0][1]).atan2(route[1][0] - route[0][0]);
    let ego0 = Bicycle { x: route[0][0], y: route[0][1], yaw, v: 0.0 };
    let stem = format!("town{:02}_route{:03}", cfg.town.seed, route_index);
    let dir = cfg.out.join("synth").join(format!("Routes_town{:02}_Repetition0", cfg.town.seed)).join(&stem);
    if cfg.write {
        for sub in ["rgb", "lidar", "measurements", "boxes"] {
            std::fs::create_dir_all(dir.join(sub))?;
        }
    }
    let mut world = World::new(town, cfg.vehicles, cfg.walkers, ego0, cfg.route_seed ^ 0x5eed);
    let stops = world.stops_on(&route, &j);
    // Gap acceptance sampled per decision (each unprotected left turn): 2–7 s, so the same kind of situation is
    // resolved both ways across the data.
    let mut gap_rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.route_seed ^ 0x9a9);
    let lefts: Vec<_> = world.left_turns_on(&route, &j).into_iter().map(|(i, n, d)| (i, n, d, rand::Rng::gen_range(&mut gap_rng, 2.0..7.0))).collect();
    let mut expert = Expert::new(ExpertConfig::default(), route.clone(), junctions.clone());
    let camera = Camera::default();
    let lidar = Lidar::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.route_seed);
    let mut planner: VecDeque<[f64; 2]> = tps.iter().copied().collect();
    // The previous half sweep, in world coordinates (so it can be moved into any later ego frame).
    let mut prev_half: Vec<nalgebra::Point3<f64>> = vec![];
    let mut bag = if cfg.write && cfg.bag { Some(crate::bag::BagWriter::create(&dir.join("bag"))?) } else { None };
    if let Some(b) = bag.as_mut() {
        let poses = tps.iter().map(|p| M::PoseStamped { header: M::Header { stamp: M::Time::default(), frame_id: "map".into() }, pose: M::Pose { position: M::Point { x: p[0], y: p[1], z: 0.0 }, ..Default::default() } }).collect();
        b.write("/carla/ego_vehicle/waypoints", "nav_msgs/msg/Path", BAG_T0, &M::Path { header: M::Header { stamp: stamp(0.0), frame_id: "map".into() }, poses })?;
    }
    let mut frame = 0usize;
    let ticks = (cfg.max_seconds / DT) as usize;
    let (mut km, mut still_since, mut blocked) = (0.0, 0.0, false);
    for tick in 0..ticks {
        let sit = world.ego_situation(&route, expert.progress, &stops, &lefts);
        let ctl = expert.step(&world.ego, &sit);
        let pose = EgoPose { x: world.ego.x, y: world.ego.y, yaw: world.ego.yaw };
        km += world.ego.v * DT / 1000.0;
        // CARLA's "agent blocked": no motion for 90 s.
        if world.ego.v > 0.1 {
            still_since = world.time;
        } else if world.time - still_since > 90.0 {
            blocked = true;
            break;
        }
        if !cfg.write {
            world.step(ctl.throttle, ctl.brake, ctl.steer, DT, &stops, &route, expert.progress);
            if expert.done() {
                break;
            }
            continue;
        }
        if let Some(b) = bag.as_mut() {
            let t_ns = BAG_T0 + (world.time * 1e9) as u64;
            let h = |f: &str| M::Header { stamp: stamp(world.time), frame_id: f.into() };
            b.write("/clock", "rosgraph_msgs/msg/Clock", t_ns, &M::Clock { clock: stamp(world.time) })?;
            b.write("/carla/ego_vehicle/speedometer", "std_msgs/msg/Float32", t_ns, &M::Float32 { data: world.ego.v as f32 })?;
            let pose_msg = M::Pose { position: M::Point { x: pose.x, y: pose.y, z: 0.0 }, orientation: M::Quaternion::from_yaw(pose.yaw) };
            let twist = M::Twist { linear: M::Vector3 { x: world.ego.v, ..Default::default() }, ..Default::default() };
            b.write("/carla/ego_vehicle/odometry", "nav_msgs/msg/Odometry", t_ns, &M::Odometry {
                header: h("map"),
                child_frame_id: "ego_vehicle".into(),
                pose: M::PoseWithCovariance { pose: pose_msg, covariance: [0.0; 36] },
                twist: M::TwistWithCovariance { twist, covariance: [0.0; 36] },
            })?;
        }
        // Half a LiDAR turn per 20 Hz tick.
        let scene = world.scene();
        let az0 = (tick % 2) as f64 * std::f64::consts::PI;
        let half = lidar.scan(&scene, &pose, az0, az0 + std::f64::consts::PI, &mut rng);
        let half_world: Vec<nalgebra::Point3<f64>> = half.iter().map(|p| pose.to_world([p[0] as f64 + lidar.pos[0], p[1] as f64 + lidar.pos[1], p[2] as f64 + lidar.pos[2]])).collect();
        if tick % cfg.save_every == 0 {
            let pts: Vec<[f64; 3]> = half_world.iter().chain(prev_half.iter()).map(|w| {
                let q = pose.to_ego(w);
                [q[0], -q[1], q[2]]
            }).collect();
            write_laz(&dir.join(format!("lidar/{frame:04}.laz")), &pts)?;
            let rgb = camera.render(&scene, &pose);
            if let Some(b) = bag.as_mut() {
                // carla-ros-bridge: bgra8 camera; LiDAR x, y, z, intensity float32 in its own (REP-103) frame.
                let t_ns = BAG_T0 + (world.time * 1e9) as u64;
                let h = |f: &str| M::Header { stamp: stamp(world.time), frame_id: f.into() };
                let bgra: Vec<u8> = rgb.chunks_exact(3).flat_map(|p| [p[2], p[1], p[0], 255]).collect();
                b.write("/carla/ego_vehicle/rgb_front/image", "sensor_msgs/msg/Image", t_ns, &M::Image { header: h("ego_vehicle/rgb_front"), height: camera.height, width: camera.width, encoding: "bgra8".into(), is_bigendian: 0, step: camera.width * 4, data: bgra })?;
                let sensor_pts: Vec<u8> = half_world.iter().chain(prev_half.iter()).flat_map(|w| {
                    let q = pose.to_ego(w);
                    [q[0] - lidar.pos[0], q[1] - lidar.pos[1], q[2] - lidar.pos[2], 1.0].map(|v| v as f32).into_iter().flat_map(|v| v.to_le_bytes())
                }).collect();
                let n = (sensor_pts.len() / 16) as u32;
                let fields = ["x", "y", "z", "intensity"].iter().enumerate().map(|(i, f)| M::PointField { name: f.to_string(), offset: 4 * i as u32, datatype: 7, count: 1 }).collect();
                b.write("/carla/ego_vehicle/lidar", "sensor_msgs/msg/PointCloud2", t_ns, &M::PointCloud2 { header: h("ego_vehicle/lidar"), height: 1, width: n, fields, is_bigendian: false, point_step: 16, row_step: 16 * n, data: sensor_pts, is_dense: true })?;
            }
            image::RgbImage::from_raw(camera.width, camera.height, rgb).context("camera buffer")?.save_with_format(dir.join(format!("rgb/{frame:04}.jpg")), image::ImageFormat::Jpeg)?;
            let tp = route_target(&mut planner, [pose.x, pose.y], 7.5, 50.0).unwrap_or(*route.last().unwrap());
            let tp_next = planner.get(2).copied().unwrap_or(tp);
            let la = (expert.cfg.lookahead + 0.3 * world.ego.v).round() as usize;
            let aim = ego_carla(&pose, route[(expert.progress + la).min(route.len() - 1)], 0.0);
            let dense: Vec<[f64; 2]> = route[expert.progress..(expert.progress + 20).min(route.len())].iter().map(|p| { let q = ego_carla(&pose, *p, 0.0); [q[0], q[1]] }).collect();
            let (cy, sy) = ((-pose.yaw).cos(), (-pose.yaw).sin());
            let g = carla_xy([pose.x, pose.y]);
            let in_junction = junctions.iter().any(|jn| (jn[0] - pose.x).hypot(jn[1] - pose.y) < expert.cfg.junction_radius);
            let tp_e = ego_carla(&pose, tp, 0.0);
            let tpn_e = ego_carla(&pose, tp_next, 0.0);
            let vehicle_hazard = sit.leader.is_some_and(|l| l.0 < 8.0);
            let light_hazard = sit.red_light_in.is_some_and(|d| d < 10.0);
            let control_brake = ctl.brake > 0.0;
            let angle = aim[1].atan2(aim[0]).to_degrees() / 90.0;
            let meas = json!({
                "pos_global": g, "theta": -pose.yaw, "speed": world.ego.v,
                "ego_matrix": [[cy, -sy, 0.0, g[0]], [sy, cy, 0.0, g[1]], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
                "target_point": [tp_e[0], tp_e[1]],
                "target_point_next": [tpn_e[0], tpn_e[1]],
                "aim_wp": [aim[0], aim[1]], "route": dense,
                "command": 4, "next_command": 4,
                "target_speed": ctl.target_speed, "steer": ctl.steer, "throttle": ctl.throttle, "brake": ctl.hazard_brake,
                "control_brake": control_brake, "angle": angle,
                "junction": in_junction, "vehicle_hazard": vehicle_hazard,
                "light_hazard": light_hazard, "walker_hazard": sit.pedestrian_close,
                "stop_sign_hazard": false, "stop_sign_close": false, "walker_close": sit.pedestrian_close,
                "augmentation_translation": 0.0, "augmentation_rotation": 0.0
            });
            write_gz(&dir.join(format!("measurements/{frame:04}.json.gz")), &meas)?;
            let count_in = |c: [f64; 3], h: [f64; 3], yaw_rel: f64| pts.iter().filter(|p| {
                let (s, co) = yaw_rel.sin_cos();
                let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
                (co * dx + s * dy).abs() <= h[0] && (-s * dx + co * dy).abs() <= h[1] && (p[2] - c[2]).abs() <= h[2]
            }).count();
            let mut boxes = vec![json!({"class": "ego_car", "extent": EGO_HALF, "position": [0.0, 0.0, 0.0], "yaw": 0.0, "distance": 0.0, "id": 0, "speed": world.ego.v})];
            for (i, v) in world.vehicles.iter().enumerate() {
                let (p, yaw) = v.pose();
                let c = ego_carla(&pose, p, CAR_HALF[2]);
                let d = c[0].hypot(c[1]);
                if d < 40.0 {
                    let yaw_rel = -(yaw - pose.yaw);
                    boxes.push(json!({"class": "car", "extent": CAR_HALF, "position": c, "yaw": yaw_rel, "distance": d, "id": 1 + i,
                        "num_points": count_in(c, CAR_HALF, yaw_rel), "speed": v.v, "brake": false}));
                }
            }
            for (i, w) in world.walkers.iter().enumerate() {
                let c = ego_carla(&pose, w.position(), WALKER_HALF[2]);
                let d = c[0].hypot(c[1]);
                if d < 40.0 {
                    boxes.push(json!({"class": "walker", "extent": WALKER_HALF, "position": c, "yaw": 0.0, "distance": d, "id": 1000 + i,
                        "num_points": count_in(c, WALKER_HALF, 0.0), "speed": w.speed}));
                }
            }
            for (i, &(n, p, k)) in world.town.lights.iter().enumerate() {
                let c = ego_carla(&pose, p, 2.5);
                let d = c[0].hypot(c[1]);
                if d < 40.0 {
                    let affects = stops.iter().any(|&(si, sn, sk)| sn == n && sk == k && si + 1 >= expert.progress);
                    boxes.push(json!({"class": "traffic_light", "extent": [0.15, 0.15, 2.5], "position": c, "yaw": 0.0, "distance": d, "id": 2000 + i,
                        "state": format!("{:?}", world.light(n, k)), "affects_ego": affects}));
                }
            }
            write_gz(&dir.join(format!("boxes/{frame:04}.json.gz")), &serde_json::Value::Array(boxes))?;
            frame += 1;
        }
        prev_half = half_world;
        world.step(ctl.throttle, ctl.brake, ctl.steer, DT, &stops, &route, expert.progress);
        if expert.done() {
            break;
        }
    }
    if let Some(b) = bag {
        b.finish()?;
    }
    // CARLA leaderboard 1.0 penalties.
    let penalty = |k: &super::world::Infraction| match k {
        super::world::Infraction::CollisionPedestrian => 0.5,
        super::world::Infraction::CollisionVehicle => 0.6,
        super::world::Infraction::CollisionStatic => 0.65,
        super::world::Infraction::RedLight => 0.7,
    };
    let is: f64 = world.infractions.iter().map(|(_, k)| penalty(k)).product();
    let rc = 100.0 * (expert.progress + 2).min(route.len()) as f64 / route.len() as f64;
    let count = |k: super::world::Infraction| world.infractions.iter().filter(|(_, x)| *x == k).count();
    let summary = RouteSummary {
        km,
        route_km: route.windows(2).map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1])).sum::<f64>() / 1000.0,
        timeout: !expert.done() && !blocked,
        blocked,
        collisions_pedestrian: count(super::world::Infraction::CollisionPedestrian),
        collisions_vehicle: count(super::world::Infraction::CollisionVehicle),
        collisions_static: count(super::world::Infraction::CollisionStatic),
        red_lights: count(super::world::Infraction::RedLight),
        dir: dir.clone(),
        frames: frame,
        route_completion: rc,
        infraction_score: is,
        driving_score: rc * is,
        infractions: world.infractions.iter().map(|(t, k)| format!("{k:?} at {t:.1} s")).collect(),
        seconds: world.time,
    };
    if cfg.write {
        write_gz(&dir.join("results.json.gz"), &json!({
            "scores": {"score_composed": summary.driving_score, "score_route": rc, "score_penalty": is},
            "infractions": summary.infractions, "meta": {"duration_game": world.time, "town_seed": cfg.town.seed, "route_seed": cfg.route_seed},
        }))?;
    }
    Ok(summary)
}

/// The standard evaluation set: towns never used for training data (seeds 100–103), five fixed routes each.
pub fn eval_set() -> Vec<(u64, u64)> {
    (100..104u64).flat_map(|t| (1..=5).map(move |r| (t, t * 1000 + r))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_expert_drives_the_evaluation_set_with_ds_at_least_90() {
        let rows: Vec<RouteSummary> = eval_set()
            .into_iter()
            .enumerate()
            .map(|(i, (town, route))| {
                let cfg = CollectConfig { out: PathBuf::new(), town: TownConfig { seed: town, ..Default::default() }, route_seed: route, vehicles: 12, walkers: 6, max_seconds: 300.0, save_every: 5, write: false, bag: false };
                collect_route(&cfg, i).unwrap()
            })
            .collect();
        let agg = aggregate(&rows);
        let ds = agg["driving_score"].as_f64().unwrap();
        assert!(ds >= 90.0, "expert DS {ds:.1}: {agg}");
        // The LB 1.0 arithmetic: DS per route = RC · IS, IS = product of penalties.
        for r in &rows {
            let is = 0.5f64.powi(r.collisions_pedestrian as i32) * 0.6f64.powi(r.collisions_vehicle as i32) * 0.65f64.powi(r.collisions_static as i32) * 0.7f64.powi(r.red_lights as i32);
            assert!((r.infraction_score - is).abs() < 1e-12 && (r.driving_score - r.route_completion * is).abs() < 1e-9);
        }
    }
}

/// Aggregate route summaries the CARLA leaderboard way: DS, RC and IS are means over routes; infractions per km.
pub fn aggregate(rows: &[RouteSummary]) -> serde_json::Value {
    let n = rows.len().max(1) as f64;
    let mean = |f: fn(&RouteSummary) -> f64| rows.iter().map(f).sum::<f64>() / n;
    let km: f64 = rows.iter().map(|r| r.km).sum::<f64>().max(1e-9);
    let per_km = |f: fn(&RouteSummary) -> usize| rows.iter().map(f).sum::<usize>() as f64 / km;
    json!({
        "driving_score": mean(|r| r.driving_score),
        "route_completion": mean(|r| r.route_completion),
        "infraction_score": mean(|r| r.infraction_score),
        "km_driven": km,
        "per_km": {
            "collisions_pedestrian": per_km(|r| r.collisions_pedestrian),
            "collisions_vehicle": per_km(|r| r.collisions_vehicle),
            "collisions_static": per_km(|r| r.collisions_static),
            "red_light": per_km(|r| r.red_lights),
            "timeouts": per_km(|r| usize::from(r.timeout)),
            "blocked": per_km(|r| usize::from(r.blocked)),
        },
        "per_route": rows,
    })
}
