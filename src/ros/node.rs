//! The `endfuser` ROS 2 node: subscriptions → validation → approximate-time camera/LiDAR pairing → a latest-wins
//! slot → the inference thread (owns the model; tch tensors are not `Sync`) → publishers. A watchdog brakes when an
//! input goes stale; diagnostics go out at 1 Hz.
use super::args::{resolve_topic, RosArgs};
use super::msgs::*;
use super::params::NodeParams;
use super::state::Shared;
use crate::frames::carla_xy_to_ros;
use crate::model::Model;
use crate::pipeline::{Pipeline, SamplingConfig, SensorFrame};
use crate::planning::{PlanningConfig, Selection};
use crate::preprocess::lidar::Extrinsics;
use crate::preprocess::{CloudView, ImageView, LidarConfig};
use anyhow::{bail, Context as _, Result};
use futures::StreamExt;
use ros2_client::dds::{Context, Node, Publisher};
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::{MessageTypeName, Name, NodeName, NodeOptions, ParameterValue, QosProfile};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Sensor subscriptions: best-effort (matches both reliable and best-effort publishers), keep-last 5 (SensorDataQoS).
const SENSOR_QOS: QosProfile = QosProfile::subscription_default().history(History::KeepLast { depth: 5 });

fn reliable(depth: usize) -> QosProfile {
    QosProfile::publisher_default().reliability(Reliability::Reliable { when_full: WhenFull::Wait(Duration::from_millis(20)) }).history(History::KeepLast { depth })
}

/// `ROS_DOMAIN_ID`, and localhost-only discovery from `ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST` or the older
/// `ROS_LOCALHOST_ONLY=1`.
pub fn ros_context() -> Result<Context> {
    let domain: u16 = match std::env::var("ROS_DOMAIN_ID") {
        Ok(s) if !s.trim().is_empty() => s.trim().parse().with_context(|| format!("ROS_DOMAIN_ID=`{s}` is not a domain id"))?,
        _ => 0,
    };
    let range = std::env::var("ROS_AUTOMATIC_DISCOVERY_RANGE").unwrap_or_default().to_ascii_uppercase();
    let localhost = range == "LOCALHOST" || (range.is_empty() && std::env::var("ROS_LOCALHOST_ONLY").map(|v| v == "1").unwrap_or(false));
    if range == "OFF" {
        bail!("ROS_AUTOMATIC_DISCOVERY_RANGE=OFF is not supported (no static peers in ros2-client)");
    }
    let mut b = rustdds::DomainParticipantBuilder::new(domain);
    if localhost {
        b = b.with_only_networks([std::net::Ipv4Addr::LOCALHOST]);
    }
    log::info!("DDS domain {domain}, discovery {}", if localhost { "localhost only" } else { "all interfaces" });
    Ok(Context::from_domain_participant(b.build()?)?)
}

/// The node's clock: wall time, or the latest `/clock` (rosgraph_msgs/Clock) under `use_sim_time`.
/// (ros2-client's own sim time listens to `/clock` typed builtin_interfaces/Time, which a ROS 2 publisher of
/// rosgraph_msgs/Clock does not match, so the node keeps its own.)
struct NodeClock {
    sim: bool,
    sim_ns: std::sync::atomic::AtomicI64,
}

impl NodeClock {
    fn nanos(&self) -> i64 {
        if self.sim {
            self.sim_ns.load(std::sync::atomic::Ordering::Relaxed)
        } else {
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as i64).unwrap_or(0)
        }
    }

    fn now(&self) -> Time {
        let ns = self.nanos();
        Time { sec: ns.div_euclid(1_000_000_000) as i32, nanosec: ns.rem_euclid(1_000_000_000) as u32 }
    }
}

/// Parameters that can change at run time; the inference thread applies them between frames.
#[derive(Debug, Clone, PartialEq)]
struct Dynamic {
    safety_rule: bool,
    safety_lambda: f64,
    selection: Selection,
    num_candidates: i64,
    ddim_steps: i64,
    eta: f64,
    input_timeout_s: f64,
}

fn apply_dynamic(d: &mut Dynamic, name: &str, v: &ParameterValue) -> Result<(), String> {
    let f = |v: &ParameterValue| match v {
        ParameterValue::Double(x) => Ok(*x),
        ParameterValue::Integer(i) => Ok(*i as f64),
        _ => Err(format!("{name} must be a number")),
    };
    let i = |v: &ParameterValue| match v {
        ParameterValue::Integer(i) => Ok(*i),
        _ => Err(format!("{name} must be an integer")),
    };
    match name {
        "safety_rule" => match v {
            ParameterValue::Boolean(b) => d.safety_rule = *b,
            _ => return Err("safety_rule must be a bool".into()),
        },
        "safety_lambda" => d.safety_lambda = f(v).and_then(|x| if x >= 0.0 { Ok(x) } else { Err("safety_lambda must be ≥ 0".into()) })?,
        "selection" => match v {
            ParameterValue::String(s) => d.selection = s.parse()?,
            _ => return Err("selection must be a string".into()),
        },
        "num_candidates" => d.num_candidates = i(v).and_then(|n| if n >= 2 { Ok(n) } else { Err("num_candidates must be ≥ 2".into()) })?,
        "ddim_steps" => d.ddim_steps = i(v).and_then(|n| if (1..=100).contains(&n) { Ok(n) } else { Err("ddim_steps must be in 1..=100".into()) })?,
        "eta" => d.eta = f(v).and_then(|x| if x >= 0.0 { Ok(x) } else { Err("eta must be ≥ 0".into()) })?,
        "input_timeout_s" => d.input_timeout_s = f(v).and_then(|x| if x > 0.0 { Ok(x) } else { Err("input_timeout_s must be > 0".into()) })?,
        _ => {} // static parameters: stored by ros2-client, read at start-up only
    }
    Ok(())
}

fn pv(v: &serde_yaml::Value) -> ParameterValue {
    use serde_yaml::Value as Y;
    match v {
        Y::Bool(b) => ParameterValue::Boolean(*b),
        Y::Number(n) if n.is_i64() => ParameterValue::Integer(n.as_i64().unwrap()),
        Y::Number(n) => ParameterValue::Double(n.as_f64().unwrap_or(f64::NAN)),
        Y::String(s) => ParameterValue::String(s.clone()),
        Y::Sequence(s) if s.iter().all(|x| x.is_f64() || x.is_i64()) => ParameterValue::DoubleArray(s.iter().map(|x| x.as_f64().unwrap()).collect()),
        Y::Sequence(s) => ParameterValue::StringArray(s.iter().map(|x| x.as_str().unwrap_or_default().to_string()).collect()),
        _ => ParameterValue::NotSet,
    }
}

/// Publishers of every output, shared by the inference thread and the watchdog.
struct Outputs {
    candidates: Publisher<TrajectoryCandidates>,
    trajectory: Publisher<Path>,
    cmd_vel: Publisher<Twist>,
    vehicle_control: Publisher<VehicleControl>,
    speed_variance: Publisher<Float32>,
    markers: Publisher<MarkerArray>,
    diagnostics: Publisher<DiagnosticArray>,
}

impl Outputs {
    fn brake(&self, stamp: Time, frame: &str) {
        let _ = self.vehicle_control.publish(VehicleControl { header: Header { stamp, frame_id: frame.into() }, brake: 1.0, ..Default::default() });
        let _ = self.cmd_vel.publish(Twist::default());
    }
}

pub fn run(argv: Vec<String>) -> Result<()> {
    let ros = RosArgs::parse(argv).context("--ros-args")?;
    let node_name = ros.node_name.clone().unwrap_or_else(|| "endfuser".into());
    let namespace = ros.namespace.clone().unwrap_or_else(|| "/".into());
    let fq = format!("{}/{}", namespace.trim_end_matches('/'), node_name);
    let params = NodeParams::load(&ros, &node_name, &fq)?;

    // Model first: a bad weights file or config stops start-up with the file and tensor named.
    let device = crate::cli_device(&params.device)?;
    let model = if params.init_random_preset.is_empty() {
        let p = std::path::Path::new(&params.weights);
        if !p.exists() {
            bail!("weights file {} not found (parameter `weights`; or set init_random_preset for untrained weights)", p.display());
        }
        Model::load(p, device)?
    } else {
        let cfg = crate::model::Config::preset(&params.init_random_preset).with_context(|| format!("init_random_preset `{}` is not a preset", params.init_random_preset))?;
        log::warn!("running preset `{}` with UNTRAINED seeded weights: not a driving policy", params.init_random_preset);
        Model::new_init(&cfg, device, params.seed)?
    };
    let e = &params.lidar_extrinsics;
    let lidar = LidarConfig { extrinsics: Extrinsics { translation: [e[0], e[1], e[2]], rpy: [e[3], e[4], e[5]] }, merge_previous_sweep: params.lidar_merge_previous_sweep, ..Default::default() };
    let dynamic = Dynamic {
        safety_rule: params.safety_rule,
        safety_lambda: params.safety_lambda,
        selection: params.selection.parse().map_err(anyhow::Error::msg)?,
        num_candidates: params.num_candidates,
        ddim_steps: params.ddim_steps,
        eta: params.eta,
        input_timeout_s: params.input_timeout_s,
    };
    let sampling = SamplingConfig { num_candidates: dynamic.num_candidates, ddim_steps: dynamic.ddim_steps, eta: dynamic.eta, seed: Some(params.seed) };
    let planning = PlanningConfig { lambda: dynamic.safety_rule.then_some(dynamic.safety_lambda), selection: dynamic.selection, seed: params.seed as u64, creep: crate::planning::CreepConfig { reset_m: params.creep_reset_m, ..crate::planning::CreepConfig::after(params.creep_after_s) }, ..Default::default() };
    let pipeline = Pipeline::new(model, sampling, lidar, planning)?;
    let device_name = params.device.clone();

    // ROS side.
    let ctx = ros_context()?;
    let dyn_shared = Arc::new(Mutex::new(dynamic));
    let mut opts = NodeOptions::new().enable_rosout(true);
    let flat = serde_yaml::to_value(&params)?;
    for (k, v) in flat.as_mapping().unwrap() {
        opts = opts.declare_parameter(k.as_str().unwrap(), pv(v));
    }
    let d2 = dyn_shared.clone();
    opts = opts.parameter_validator(Box::new(|name, v| {
        let mut probe = Dynamic { safety_rule: true, safety_lambda: 0.0, selection: Selection::Random, num_candidates: 2, ddim_steps: 1, eta: 0.0, input_timeout_s: 1.0 };
        apply_dynamic(&mut probe, name, v)
    }));
    opts = opts.parameter_set_action(Box::new(move |name, v| {
        let mut d = d2.lock().unwrap();
        apply_dynamic(&mut d, name, v)
    }));
    let mut node = ctx.new_node(NodeName::new(&namespace, &node_name).map_err(|e| anyhow::anyhow!("node name: {e:?}"))?, opts).map_err(|e| anyhow::anyhow!("creating node: {e:?}"))?;
    let topic = |node: &Node, name: &str, pkg: &str, ty: &str, qos: &QosProfile| -> Result<ros2_client::dds::rustdds::Topic> {
        let full = resolve_topic(name, &namespace, &node_name, &ros.remaps);
        let n = Name::parse(&full).map_err(|e| anyhow::anyhow!("topic `{full}`: {e:?}"))?;
        log::info!("{name} → {full} ({pkg}/{ty})");
        Ok(node.create_topic(&n, MessageTypeName::new(pkg, ty), qos)?)
    };
    let latched = reliable(1).durability(Durability::TransientLocal);
    let out_qos = reliable(10);
    let outputs = Arc::new(Outputs {
        candidates: node.create_publisher(&topic(&node, "~/candidates", "endfuser_msgs", "TrajectoryCandidates", &out_qos)?, None)?,
        trajectory: node.create_publisher(&topic(&node, "~/trajectory", "nav_msgs", "Path", &out_qos)?, None)?,
        cmd_vel: node.create_publisher(&topic(&node, "~/cmd_vel", "geometry_msgs", "Twist", &out_qos)?, None)?,
        vehicle_control: node.create_publisher(&topic(&node, "~/vehicle_control", "endfuser_msgs", "VehicleControl", &out_qos)?, None)?,
        speed_variance: node.create_publisher(&topic(&node, "~/speed_variance", "std_msgs", "Float32", &out_qos)?, None)?,
        markers: node.create_publisher(&topic(&node, "~/markers", "visualization_msgs", "MarkerArray", &out_qos)?, None)?,
        diagnostics: node.create_publisher(&topic(&node, "/diagnostics", "diagnostic_msgs", "DiagnosticArray", &out_qos)?, None)?,
    });
    let cam_sub = node.create_subscription::<Image>(&topic(&node, &params.topic_camera, "sensor_msgs", "Image", &SENSOR_QOS)?, None)?;
    let lidar_sub = node.create_subscription::<PointCloud2>(&topic(&node, &params.topic_lidar, "sensor_msgs", "PointCloud2", &SENSOR_QOS)?, None)?;
    let tp_sub = node.create_subscription::<PointStamped>(&topic(&node, &params.topic_target_point, "geometry_msgs", "PointStamped", &reliable(5))?, None)?;
    let route_sub = node.create_subscription::<Path>(&topic(&node, &params.topic_route, "nav_msgs", "Path", &latched)?, None)?;
    let speed_sub = node.create_subscription::<Float32>(&topic(&node, &params.topic_speed, "std_msgs", "Float32", &SENSOR_QOS)?, None)?;
    let clock_sub = node.create_subscription::<Clock>(&topic(&node, "/clock", "rosgraph_msgs", "Clock", &SENSOR_QOS)?, None)?;
    let clock = Arc::new(NodeClock { sim: params.use_sim_time, sim_ns: Default::default() });
    let odom_sub = node.create_subscription::<Odometry>(&topic(&node, &params.topic_odometry, "nav_msgs", "Odometry", &SENSOR_QOS)?, None)?;

    let shared = Arc::new(Shared::new(&params));
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.block_on(async move {
        tokio::spawn(node.spinner().map_err(|e| anyhow::anyhow!("{e:?}"))?.spin());
        {
            // Input ages on the node's clock: with use_sim_time they follow /clock.
            let c = clock.clone();
            shared.set_clock(Box::new(move || c.nanos() as f64 * 1e-9));
            let c = clock.clone();
            tokio::spawn(async move {
                let mut stream = std::pin::pin!(clock_sub.async_stream());
                while let Some(Ok((m, _))) = stream.next().await {
                    c.sim_ns.store(m.clock.sec as i64 * 1_000_000_000 + m.clock.nanosec as i64, std::sync::atomic::Ordering::Relaxed);
                }
            });
        }

        macro_rules! subscribe {
            ($sub:expr, $topic:expr, |$msg:ident, $sh:ident| $body:expr) => {{
                let $sh = shared.clone();
                tokio::spawn(async move {
                    let sub = $sub;
                    let mut stream = std::pin::pin!(sub.async_stream());
                    while let Some(r) = stream.next().await {
                        match r {
                            Ok(($msg, _info)) => $body,
                            Err(e) => $sh.malformed($topic, &format!("undecodable message: {e:?}")),
                        }
                    }
                });
            }};
        }
        subscribe!(cam_sub, "camera", |m, sh| sh.on_camera(m));
        subscribe!(lidar_sub, "lidar", |m, sh| sh.on_lidar(m));
        subscribe!(tp_sub, "target_point", |m, sh| sh.on_target(m));
        subscribe!(route_sub, "route", |m, sh| sh.on_route(m));
        subscribe!(speed_sub, "speed", |m, sh| sh.on_speed(m));
        subscribe!(odom_sub, "odometry", |m, sh| sh.on_odometry(m));

        // Inference thread: owns the pipeline.
        {
            let (sh, out, dy) = (shared.clone(), outputs.clone(), dyn_shared.clone());
            let base = params.base_frame.clone();
            let threads = params.torch_threads;
            std::thread::Builder::new().name("inference".into()).spawn(move || {
                if threads > 0 {
                    tch::set_num_threads(threads as i32); // OpenMP settings are per calling thread
                }
                inference_loop(pipeline, sh, out, dy, base)
            })?;
        }
        // Watchdog: brake within one control period of an input going stale.
        {
            let (sh, out, dy, clock) = (shared.clone(), outputs.clone(), dyn_shared.clone(), clock.clone());
            let base = params.base_frame.clone();
            let period = Duration::from_secs_f64(1.0 / params.control_rate_hz);
            tokio::spawn(async move {
                let mut tick = tokio::time::interval(period);
                loop {
                    tick.tick().await;
                    let timeout = dy.lock().unwrap().input_timeout_s;
                    if !sh.stale_inputs(timeout).is_empty() {
                        out.brake(clock.now(), &base);
                        sh.stats.lock().unwrap().failsafe_ticks += 1;
                    }
                }
            });
        }
        // Diagnostics at 1 Hz, named the diagnostic_updater way.
        {
            let (sh, out, dy, clock) = (shared.clone(), outputs.clone(), dyn_shared.clone(), clock.clone());
            let hw = params.hardware_id.clone();
            let fq = fq.trim_start_matches('/').to_string();
            let expected = params.expected_rate_hz;
            tokio::spawn(async move {
                let mut tick = tokio::time::interval(Duration::from_secs(1));
                loop {
                    tick.tick().await;
                    let d = dy.lock().unwrap().clone();
                    let status = sh.diagnostics(&fq, &hw, &device_name, expected, d.input_timeout_s, d.safety_rule.then_some(d.safety_lambda));
                    let _ = out.diagnostics.publish(DiagnosticArray { header: Header { stamp: clock.now(), frame_id: String::new() }, status });
                }
            });
        }
        log::info!("endfuser node `{fq}` running");
        tokio::signal::ctrl_c().await?;
        log::info!("shutting down");
        shared.shutdown();
        Ok::<(), anyhow::Error>(())
    })
}

fn inference_loop(mut pipe: Pipeline, sh: Arc<Shared>, out: Arc<Outputs>, dy: Arc<Mutex<Dynamic>>, base: String) {
    let mut applied: Option<Dynamic> = None;
    while let Some(pf) = sh.wait_frame() {
        let taken = std::time::Instant::now();
        let (img, cloud) = (&pf.image, &pf.cloud);
        let d = dy.lock().unwrap().clone();
        if applied.as_ref() != Some(&d) {
            let s = pipe.sampling().clone();
            if let Err(e) = pipe.set_sampling(SamplingConfig { num_candidates: d.num_candidates, ddim_steps: d.ddim_steps, eta: d.eta, ..s }) {
                log::error!("rejected sampling parameters: {e}");
            }
            pipe.planner.cfg.lambda = d.safety_rule.then_some(d.safety_lambda);
            pipe.planner.cfg.selection = d.selection;
            applied = Some(d.clone());
        }
        let stamp = img.header.stamp.max(cloud.header.stamp);
        let stale = sh.stale_inputs(d.input_timeout_s);
        let (target, speed, pose) = sh.guidance();
        let (Some(target), Some(speed)) = (target, speed) else {
            sh.frame_failed("no target point or speed yet".into());
            out.brake(stamp, &base);
            continue;
        };
        let fields = super::state::fields(cloud);
        let Ok(encoding) = img.encoding.parse() else {
            continue; // rejected at receive time already
        };
        let frame = SensorFrame {
            image: ImageView { width: img.width, height: img.height, step: img.step, encoding, data: &img.data },
            cloud: CloudView { width: cloud.width, height: cloud.height, point_step: cloud.point_step, row_step: cloud.row_step, fields: &fields, is_bigendian: cloud.is_bigendian, data: &cloud.data },
            pose,
            target,
            speed,
            stamp_s: Some(stamp.as_secs_f64()),
        };
        match pipe.run(&frame) {
            Ok(r) => {
                let p = &r.plan;
                let header = Header { stamp, frame_id: base.clone() };
                let n = r.candidates.len();
                let mut wps = Vec::with_capacity(n * 16);
                for c in &r.candidates {
                    for w in c {
                        wps.extend(carla_xy_to_ros(*w));
                    }
                }
                let u = &p.uncertainty;
                let ms = r.times.total_ms() as f32;
                let lambda = pipe.planner.cfg.lambda;
                let _ = out.candidates.publish(TrajectoryCandidates {
                    header: header.clone(),
                    num_candidates: n as u32,
                    num_waypoints: 8,
                    waypoint_dt: 0.25,
                    waypoints: wps,
                    speeds: p.speeds.iter().map(|&s| s as f32).collect(),
                    yaws: p.yaws_deg.iter().map(|&y| -y as f32).collect(),
                    selected_index: p.selected.map(|i| i as i32).unwrap_or(-1),
                    speed_variance: u.speed_var as f32,
                    yaw_variance: u.yaw_var as f32,
                    speed_entropy: u.speed_entropy as f32,
                    speed_modes: u.speed_modes as u32,
                    lateral_variance: u.lateral_var as f32,
                    lateral_arc_length: pipe.planner.cfg.lateral_arc_length as f32,
                    safety_rule_enabled: lambda.is_some(),
                    safety_lambda: lambda.unwrap_or(f64::NAN) as f32,
                    safety_brake: p.safety_brake,
                    desired_speed: p.desired_speed as f32,
                    ddim_steps: pipe.sampling().ddim_steps as u32,
                    inference_time_ms: ms,
                });
                let chosen_ros = p.chosen.map(carla_xy_to_ros);
                let poses = chosen_ros
                    .iter()
                    .enumerate()
                    .map(|(i, w)| {
                        let prev = if i == 0 { [0.0, 0.0] } else { chosen_ros[i - 1] };
                        let yaw = ((w[1] - prev[1]) as f64).atan2((w[0] - prev[0]) as f64);
                        PoseStamped { header: header.clone(), pose: Pose { position: Point { x: w[0] as f64, y: w[1] as f64, z: 0.0 }, orientation: Quaternion::from_yaw(yaw) } }
                    })
                    .collect();
                let _ = out.trajectory.publish(Path { header: header.clone(), poses });
                let _ = out.speed_variance.publish(Float32 { data: u.speed_var as f32 });
                let _ = out.markers.publish(candidate_markers(&header, &r.candidates, &p.speeds, p.selected, &p.chosen));
                if stale.is_empty() {
                    let _ = out.vehicle_control.publish(VehicleControl {
                        header: header.clone(),
                        throttle: p.control.throttle as f32,
                        steer: p.control.steer as f32,
                        brake: p.control.brake as f32,
                        ..Default::default()
                    });
                    let _ = out.cmd_vel.publish(Twist { linear: Vector3 { x: p.twist.linear_x, ..Default::default() }, angular: Vector3 { z: p.twist.angular_z, ..Default::default() } });
                } else {
                    out.brake(stamp, &base);
                }
                let done = std::time::Instant::now();
                let total = (done - pf.ready_at).as_secs_f64() * 1e3;
                let wait = (taken - pf.ready_at).as_secs_f64() * 1e3;
                sh.frame_done(ms as f64, u.speed_var, p.safety_brake, (total, wait, ms as f64));
            }
            Err(e) => {
                sh.frame_failed(e.to_string());
                out.brake(stamp, &base);
            }
        }
    }
}


/// Speed → colour, blue (0 m/s) to red (≥ 10 m/s).
fn speed_color(v: f64) -> ColorRGBA {
    let t = (v / 10.0).clamp(0.0, 1.0) as f32;
    ColorRGBA { r: t, g: 0.2, b: 1.0 - t, a: 0.5 }
}

/// One line strip per candidate coloured by its speed, the followed trajectory wide and green on top.
/// A leading DELETEALL clears the previous frame's set (N may change at run time).
fn candidate_markers(header: &Header, cands: &[crate::planning::Trajectory], speeds: &[f64], selected: Option<usize>, chosen: &crate::planning::Trajectory) -> MarkerArray {
    let strip = |t: &crate::planning::Trajectory| -> Vec<Point> {
        std::iter::once(Point::default()).chain(t.iter().map(|w| carla_xy_to_ros(*w)).map(|w| Point { x: w[0] as f64, y: w[1] as f64, z: 0.0 })).collect()
    };
    let mut markers = Vec::with_capacity(cands.len() + 2);
    markers.push(Marker { header: header.clone(), action: Marker::DELETEALL, ..Default::default() });
    for (i, (t, v)) in cands.iter().zip(speeds).enumerate() {
        markers.push(Marker {
            header: header.clone(),
            ns: "candidates".into(),
            id: i as i32,
            type_: Marker::LINE_STRIP,
            action: Marker::ADD,
            scale: Vector3 { x: 0.05, ..Default::default() },
            color: speed_color(*v),
            points: strip(t),
            ..Default::default()
        });
    }
    markers.push(Marker {
        header: header.clone(),
        ns: "selected".into(),
        id: selected.map(|i| i as i32).unwrap_or(-1),
        type_: Marker::LINE_STRIP,
        action: Marker::ADD,
        scale: Vector3 { x: 0.25, ..Default::default() },
        color: ColorRGBA { r: 0.1, g: 0.9, b: 0.2, a: 1.0 },
        points: strip(chosen),
        ..Default::default()
    });
    MarkerArray { markers }
}
