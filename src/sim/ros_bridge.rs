//! `endfuser sim drive`: the synthetic world as a ROS 2 node, standing in for CARLA + carla-ros-bridge in
//! synchronous mode. Each 20 Hz tick it publishes `/clock`, the speedometer, odometry, the LiDAR sweep and the
//! camera image (bgra8) on the bridge's topics, all stamped with the tick's sim time, then waits for a
//! CarlaEgoVehicleControl stamped at or after that time (the endfuser node stamps its control with the sensor stamp) and
//! steps the world with it. A tick not answered within a second is published again (an agent that joined late,
//! a lost message); one not answered within `control_timeout_s` brakes and counts as missed. The route goes out
//! once, latched, on `/carla/ego_vehicle/waypoints`. Playing the route follower that knows the global plan, it also
//! publishes TF++'s driving command, latched, whenever it changes (`topic_command`). At the end the leaderboard
//! score is written as JSON.
use super::episode::{Control, Episode, EpisodeConfig, Needs, SensorNoise};
use super::geometry::EgoPose;
use super::scenarios::ScenarioKind;
use super::town::TownConfig;
use crate::ros::args::{resolve_topic, RosArgs};
use crate::ros::msgs as M;
use crate::ros::node::ros_context;
use crate::ros::params::{load_params, ParamsError};
use anyhow::{Context as _, Result};
use futures::StreamExt;
use ros2_client::dds::Node;
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::{MessageTypeName, Name, NodeName, NodeOptions, QosProfile};
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimNodeParams {
    pub town_seed: i64,
    pub route_seed: i64,
    pub vehicles: i64,
    pub walkers: i64,
    /// Comma-separated scenario kinds (`red-light-runner,cut-in,...`), empty for none.
    pub scenarios: String,
    /// Sim-time limit; 0 = the leaderboard's route timeout for the route's length.
    pub max_seconds: f64,
    /// Wall seconds to wait for the agent's control each tick; then the tick brakes and counts as missed.
    pub control_timeout_s: f64,
    /// Wall seconds to wait at start-up for the agent to subscribe.
    pub startup_timeout_s: f64,
    pub lidar_noise: f64,
    pub camera_noise: f64,
    /// Where to write the score JSON at the end (empty: don't).
    pub result_file: String,
    pub topic_control: String,
    /// TF++'s driving command (std_msgs/Int8, a CARLA road-option code), the planning node's `~/command`.
    pub topic_command: String,
}

impl Default for SimNodeParams {
    fn default() -> Self {
        Self {
            town_seed: 100,
            route_seed: 100_001,
            vehicles: EpisodeConfig::EVAL_VEHICLES as i64,
            walkers: EpisodeConfig::EVAL_WALKERS as i64,
            scenarios: String::new(),
            max_seconds: 0.0,
            control_timeout_s: 5.0,
            startup_timeout_s: 60.0,
            lidar_noise: 0.0,
            camera_noise: 0.0,
            result_file: String::new(),
            // The planning node's default, so that the two meet without remapping.
            topic_control: crate::ros::params::NodeParams::default().topic_control,
            topic_command: "/endfuser/command".into(),
        }
    }
}

impl SimNodeParams {
    fn validate(&self) -> Result<(), ParamsError> {
        if self.town_seed < 0 || self.route_seed < 0 || self.vehicles < 0 || self.walkers < 0 {
            return Err(ParamsError::Invalid("seeds and counts must be ≥ 0".into()));
        }
        if !(self.max_seconds >= 0.0 && self.control_timeout_s > 0.0) {
            return Err(ParamsError::Invalid("max_seconds must be ≥ 0 and control_timeout_s > 0".into()));
        }
        self.scenario_kinds().map(|_| ())
    }

    fn scenario_kinds(&self) -> Result<Vec<ScenarioKind>, ParamsError> {
        use clap::ValueEnum;
        self.scenarios.split(',').map(str::trim).filter(|s| !s.is_empty()).map(|s| ScenarioKind::from_str(s, true).map_err(|_| ParamsError::Invalid(format!("scenarios: unknown kind `{s}`")))).collect()
    }
}

fn qos(reliable: bool, depth: usize) -> QosProfile {
    let q = QosProfile::publisher_default().history(History::KeepLast { depth });
    if reliable {
        q.reliability(Reliability::Reliable { when_full: WhenFull::Wait(Duration::from_millis(50)) })
    } else {
        q.reliability(Reliability::BestEffort)
    }
}

pub fn run(argv: Vec<String>) -> Result<()> {
    let ros = RosArgs::parse(argv).context("--ros-args")?;
    let node_name = ros.node_name.clone().unwrap_or_else(|| "carla_sim".into());
    let namespace = ros.namespace.clone().unwrap_or_else(|| "/".into());
    let fq = format!("{}/{}", namespace.trim_end_matches('/'), node_name);
    let p: SimNodeParams = load_params(&ros, &node_name, &fq, SimNodeParams::validate)?;
    let cfg = EpisodeConfig {
        town: TownConfig { seed: p.town_seed as u64, ..Default::default() },
        route_seed: p.route_seed as u64,
        vehicles: p.vehicles as usize,
        walkers: p.walkers as usize,
        max_seconds: p.max_seconds,
        scenarios: p.scenario_kinds()?,
        noise: SensorNoise { lidar_range_m: p.lidar_noise, camera_levels: p.camera_noise, ..Default::default() },
        route_targets: Default::default(),
    };
    let mut ep = Episode::new(cfg);

    let ctx = ros_context()?;
    let mut node = ctx.new_node(NodeName::new(&namespace, &node_name).map_err(|e| anyhow::anyhow!("node name: {e:?}"))?, NodeOptions::new().enable_rosout(true)).map_err(|e| anyhow::anyhow!("creating node: {e:?}"))?;
    let topic = |node: &Node, name: &str, pkg: &str, ty: &str, q: &QosProfile| -> Result<ros2_client::dds::rustdds::Topic> {
        let full = resolve_topic(name, &namespace, &node_name, &ros.remaps);
        let n = Name::parse(&full).map_err(|e| anyhow::anyhow!("topic `{full}`: {e:?}"))?;
        log::info!("{name} → {full} ({pkg}/{ty})");
        Ok(node.create_topic(&n, MessageTypeName::new(pkg, ty), q)?)
    };
    let sensor = qos(true, 2);
    let clock_pub = node.create_publisher::<M::Clock>(&topic(&node, "/clock", "rosgraph_msgs", "Clock", &qos(false, 1))?, None)?;
    let speed_pub = node.create_publisher::<M::Float32>(&topic(&node, "/carla/ego_vehicle/speedometer", "std_msgs", "Float32", &sensor)?, None)?;
    let odom_pub = node.create_publisher::<M::Odometry>(&topic(&node, "/carla/ego_vehicle/odometry", "nav_msgs", "Odometry", &sensor)?, None)?;
    let lidar_pub = node.create_publisher::<M::PointCloud2>(&topic(&node, "/carla/ego_vehicle/lidar", "sensor_msgs", "PointCloud2", &sensor)?, None)?;
    let cam_pub = node.create_publisher::<M::Image>(&topic(&node, "/carla/ego_vehicle/rgb_front/image", "sensor_msgs", "Image", &sensor)?, None)?;
    let latched = qos(true, 1).durability(Durability::TransientLocal);
    let route_pub = node.create_publisher::<M::Path>(&topic(&node, "/carla/ego_vehicle/waypoints", "nav_msgs", "Path", &latched)?, None)?;
    let command_pub = node.create_publisher::<M::Int8>(&topic(&node, &p.topic_command, "std_msgs", "Int8", &latched)?, None)?;
    let mut command_sent = None;
    let control_sub = node.create_subscription::<M::CarlaEgoVehicleControl>(&topic(&node, &p.topic_control, "carla_msgs", "CarlaEgoVehicleControl", &qos(true, 10))?, None)?;

    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let (summary, stats) = rt.block_on(async {
        tokio::spawn(node.spinner().map_err(|e| anyhow::anyhow!("{e:?}"))?.spin());
        let stamp = |t: f64| M::Time::from_secs_f64(1.0 + t); // sim time 0 is stamped 1 s, so no stamp is zero
        let poses = ep.targets.iter().map(|q| M::PoseStamped { header: M::Header { stamp: stamp(0.0), frame_id: "map".into() }, pose: M::Pose { position: M::Point { x: q[0], y: q[1], z: 0.0 }, ..Default::default() } }).collect();
        route_pub.publish(M::Path { header: M::Header { stamp: stamp(0.0), frame_id: "map".into() }, poses })?;
        let mut controls = std::pin::pin!(control_sub.async_stream());
        // Start once the agent is there: its first control (a watchdog brake while it has no inputs) or a timeout.
        let t_start = Instant::now();
        log::info!("waiting up to {:.0} s for an agent on {}", p.startup_timeout_s, p.topic_control);
        let (mut received, mut missed, mut undecodable, mut republished) = (0usize, 0usize, 0usize, 0usize);
        let mut waited = 0.0f64;
        while !ep.finished() {
            let t = ep.world.time;
            let now = stamp(t);
            let h = |f: &str| M::Header { stamp: now, frame_id: f.into() };
            let obs = ep.observe(Needs { lidar: true, camera: true });
            if command_sent != Some(obs.command) {
                command_pub.publish(M::Int8 { data: obs.command.code() as i8 })?;
                command_sent = Some(obs.command);
            }
            let publish = || -> Result<()> {
                clock_pub.publish(M::Clock { clock: now })?;
                speed_pub.publish(M::Float32 { data: obs.speed as f32 })?;
                odom_pub.publish(odometry(&obs.pose, obs.speed, h("map")))?;
                if let Some(s) = &obs.sweep {
                    lidar_pub.publish(point_cloud(s, h("ego_vehicle/lidar")))?;
                }
                if let Some(rgb) = &obs.rgb {
                    cam_pub.publish(bgra_image(rgb, ep.camera.width, ep.camera.height, h("ego_vehicle/rgb_front")))?;
                }
                Ok(())
            };
            publish()?;
            // Wait for this tick's control (stamped ≥ the tick; older ones answer earlier ticks). While waiting,
            // the tick is published again every second, for an agent that joined late or lost a message.
            let timeout = if ep.tick == 0 { p.startup_timeout_s } else { p.control_timeout_s };
            let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(timeout);
            let t_wait = Instant::now();
            let got = loop {
                let resend = (tokio::time::Instant::now() + Duration::from_secs(1)).min(deadline);
                match tokio::time::timeout_at(resend, controls.next()).await {
                    Ok(Some(Ok((c, _)))) => {
                        let cs = c.header.stamp.sec as f64 + c.header.stamp.nanosec as f64 * 1e-9;
                        if cs + 1e-6 >= 1.0 + t {
                            break Some(c);
                        }
                    }
                    Ok(Some(Err(e))) => {
                        undecodable += 1;
                        log::warn!("undecodable control: {e:?}");
                    }
                    Ok(None) => break None,
                    Err(_) if tokio::time::Instant::now() >= deadline => break None,
                    Err(_) => {
                        republished += 1;
                        publish()?;
                    }
                }
            };
            waited += t_wait.elapsed().as_secs_f64();
            let control = match got {
                Some(c) => {
                    received += 1;
                    Control { throttle: c.throttle as f64, brake: c.brake as f64, steer: c.steer as f64, reverse: c.reverse }
                }
                None => {
                    missed += 1;
                    log::warn!("no control for tick {} within {timeout:.1} s: braking", ep.tick);
                    Control { brake: 1.0, ..Default::default() }
                }
            };
            ep.step(control);
            if ep.tick % 100 == 0 {
                log::info!("t = {:.1} s, route {:.1} %, {received} controls, {missed} missed", ep.world.time, ep.world.ego_route.completion());
            }
        }
        let wall = t_start.elapsed().as_secs_f64();
        let stats = serde_json::json!({"ticks": ep.tick, "controls_received": received, "ticks_missed": missed, "undecodable_controls": undecodable, "ticks_republished": republished,
            "wall_s": wall, "agent_wait_s": waited, "realtime_factor": ep.world.time / wall});
        Ok::<_, anyhow::Error>((ep.summary(format!("town{}_route{}", p.town_seed, p.route_seed), ep.tick), stats))
    })?;
    log::info!("done: DS {:.1} (RC {:.1}, IS {:.3}); {stats}", summary.driving_score, summary.route_completion, summary.infraction_score);
    if !p.result_file.is_empty() {
        let mut v = super::scoring::aggregate(std::slice::from_ref(&summary));
        v["sim"] = stats;
        std::fs::write(&p.result_file, serde_json::to_string_pretty(&v)?).with_context(|| format!("writing {}", p.result_file))?;
        log::info!("wrote {}", p.result_file);
    }
    Ok(())
}

/// carla-ros-bridge's odometry of the ego: pose in `map`, speed along the body x axis.
pub fn odometry(pose: &EgoPose, speed: f64, header: M::Header) -> M::Odometry {
    let pose_msg = M::Pose { position: M::Point { x: pose.x, y: pose.y, z: 0.0 }, orientation: M::Quaternion::from_yaw(pose.yaw) };
    let twist = M::Twist { linear: M::Vector3 { x: speed, ..Default::default() }, ..Default::default() };
    M::Odometry { header, child_frame_id: "ego_vehicle".into(), pose: M::PoseWithCovariance { pose: pose_msg, covariance: [0.0; 36] }, twist: M::TwistWithCovariance { twist, covariance: [0.0; 36] } }
}

/// carla-ros-bridge's camera message: bgra8.
pub fn bgra_image(rgb: &[u8], width: u32, height: u32, header: M::Header) -> M::Image {
    let data: Vec<u8> = rgb.chunks_exact(3).flat_map(|p| [p[2], p[1], p[0], 255]).collect();
    M::Image { header, height, width, encoding: "bgra8".into(), is_bigendian: 0, step: width * 4, data }
}

/// carla-ros-bridge's LiDAR message: x, y, z, intensity float32 in the sensor's own (REP-103) frame.
pub fn point_cloud(sweep: &[[f32; 4]], header: M::Header) -> M::PointCloud2 {
    let data: Vec<u8> = sweep.iter().flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())).collect();
    let n = sweep.len() as u32;
    let fields = ["x", "y", "z", "intensity"].iter().enumerate().map(|(i, f)| M::PointField { name: f.to_string(), offset: 4 * i as u32, datatype: 7, count: 1 }).collect();
    M::PointCloud2 { header, height: 1, width: n, fields, is_bigendian: false, point_step: 16, row_step: 16 * n, data, is_dense: true }
}
