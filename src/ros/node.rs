//! The `endfuser` ROS 2 node: subscriptions → validation → approximate-time camera/LiDAR pairing → a latest-wins
//! slot → the inference thread (owns the model; tch tensors are not `Sync`) → the control gate, then the other
//! outputs from their own thread. The 20 Hz control loop asks the gate every period, so a stale input, a stale or
//! failed plan, or shutdown is a brake; diagnostics go out at 1 Hz; parameters are served under their contracts.
use super::args::{resolve_topic, unused_remaps, RosArgs};
use super::logging::{self, LogLevels};
use super::msgs::*;
use super::param_server::ParamServer;
use super::params::NodeParams;
use super::safety::{Command, Gate, Planned};
use super::lifecycle;
use super::state::{lock, DiagContext, Shared};
use crate::frames::{carla_xy_to_ros, yaw_carla_to_ros};
use crate::model::{LoadOptions, WeightsSource};
use crate::pipeline::{FrameResult, Pipeline, SamplingConfig, SensorFrame};
use crate::planning::{HORIZON, WAYPOINT_DT};
use crate::planning::{PlanningConfig, Selection};
use crate::preprocess::lidar::Extrinsics;
use crate::preprocess::{ImageView, LidarConfig};
use anyhow::{bail, Context as _, Result};
use futures::StreamExt;
use ros2_client::dds::{Context, Node, Publisher};
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::{MessageTypeName, Name, NodeName, NodeOptions, QosProfile};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Sensor subscriptions: best-effort (matches both reliable and best-effort publishers), keep-last 5 (SensorDataQoS).
const SENSOR_QOS: QosProfile = QosProfile::subscription_default().history(History::KeepLast { depth: 5 });

/// Control: reliable (carla-ros-bridge and rclpy subscribe reliably), keep-last 1 (only the newest command
/// matters), and a short blocking bound so that a stalled control subscriber delays the control loop by at most
/// that much.
const CONTROL_QOS: QosProfile = QosProfile::publisher_default()
    .reliability(Reliability::Reliable { when_full: WhenFull::Wait(Duration::from_millis(5)) })
    .history(History::KeepLast { depth: 1 });

/// How long the node keeps braking after SIGINT / SIGTERM before it exits.
const SHUTDOWN_GRACE: Duration = Duration::from_millis(500);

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

/// Parameters that can change at run time; the inference thread applies them between frames, the control loop
/// reads the timeouts every period.
#[derive(Debug, Clone, PartialEq)]
struct Dynamic {
    safety_rule: bool,
    safety_lambda: f64,
    selection: Selection,
    num_candidates: i64,
    ddim_steps: i64,
    eta: f64,
    input_timeout_s: f64,
    plan_timeout_s: f64,
}

impl Dynamic {
    /// From parameters that passed their contracts (so `selection` parses).
    fn from_params(p: &NodeParams) -> Self {
        Self {
            safety_rule: p.safety_rule,
            safety_lambda: p.safety_lambda,
            selection: p.selection.parse().unwrap_or(Selection::Random),
            num_candidates: p.num_candidates,
            ddim_steps: p.ddim_steps,
            eta: p.eta,
            input_timeout_s: p.input_timeout_s,
            plan_timeout_s: p.plan_timeout_s,
        }
    }
}

/// The control outputs and the gate that decides them. Only this publishes the control and the Twist.
struct ControlOut {
    gate: Mutex<Gate>,
    vehicle_control: Publisher<CarlaEgoVehicleControl>,
    cmd_vel: Publisher<Twist>,
    base: String,
    clock: Arc<NodeClock>,
    /// The lifecycle's active state: only then do plans reach the control.
    active: std::sync::atomic::AtomicBool,
    /// Counts activations, so that the inference thread can start each one afresh.
    activations: std::sync::atomic::AtomicU64,
    /// After a deactivate or a shutdown: brake until then, then leave the control to whoever takes it.
    brake_until: Mutex<Option<std::time::Instant>>,
}

impl ControlOut {
    fn publish(&self, c: &Command, stamp: Time) {
        let header = Header { stamp, frame_id: self.base.clone() };
        if let Err(e) = self.vehicle_control.publish(CarlaEgoVehicleControl { header, throttle: c.throttle, steer: c.steer, brake: c.brake, reverse: c.reverse, ..Default::default() }) {
            log::debug!("vehicle_control publish: {e:?}");
        }
        let _ = self.cmd_vel.publish(Twist { linear: Vector3 { x: c.linear_x, ..Default::default() }, angular: Vector3 { z: c.angular_z, ..Default::default() } });
    }

    /// Decide under the gate's lock and publish: a just-offered plan's command (stamped with its sensor stamp, as
    /// the simulator bridge expects) or a brake (stamped now). Records the fault for diagnostics.
    fn apply(&self, g: &Gate, sh: &Shared, dy: &Dynamic, trigger: Trigger) {
        if !self.is_active() {
            // Not planning: the final brake for its window after a deactivate or shutdown, then silence, so that a
            // fallback controller a manager switches to is not fought by a stream of brakes.
            if lock(&self.brake_until).is_some_and(|t| std::time::Instant::now() < t) {
                self.publish(&Command::BRAKE, self.clock.now());
            }
            lock(&sh.stats).fault = None;
            return;
        }
        let now = sh.now();
        let stale = sh.stale_inputs(dy.input_timeout_s);
        let verdict = g.decide(now, dy.plan_timeout_s, &stale, sh.activity(), sh.valid_since());
        match (&verdict, trigger) {
            (Ok(c), Trigger::Plan(stamp)) => self.publish(c, stamp),
            (Ok(_), _) => {} // the control loop's check of a fresh plan: it went out when it was made
            (Err(_), _) => self.publish(&Command::BRAKE, self.clock.now()),
        }
        let mut s = lock(&sh.stats);
        match verdict {
            Ok(_) => s.fault = None,
            Err(f) => {
                if trigger == Trigger::Tick {
                    s.failsafe_ticks += 1;
                    *s.brakes_by_fault.entry(f.kind()).or_default() += 1;
                }
                s.fault = Some(f.to_string());
            }
        }
    }

    fn on_plan(&self, sh: &Shared, dy: &Dynamic, p: Planned, stamp: Time) {
        let mut g = lock(&self.gate);
        g.on_plan(p);
        self.apply(&g, sh, dy, Trigger::Plan(stamp));
    }

    fn on_failure(&self, sh: &Shared, dy: &Dynamic, why: String) {
        let mut g = lock(&self.gate);
        g.on_failure(why);
        self.apply(&g, sh, dy, Trigger::Failure);
    }

    /// The control loop's check, every period.
    fn tick(&self, sh: &Shared, dy: &Dynamic) {
        let g = lock(&self.gate);
        self.apply(&g, sh, dy, Trigger::Tick);
    }

    fn is_active(&self) -> bool {
        self.active.load(std::sync::atomic::Ordering::SeqCst)
    }

    /// Start passing plans to the control, from a fresh gate: no plan from before counts.
    fn activate(&self) {
        let mut g = lock(&self.gate);
        *g = Gate::default();
        *lock(&self.brake_until) = None;
        self.activations.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        self.active.store(true, std::sync::atomic::Ordering::SeqCst);
    }

    /// Stop passing plans: a brake at once and from every control tick for `brake_for`, then nothing.
    fn deactivate(&self, brake_for: Duration) {
        let mut g = lock(&self.gate);
        g.shut_down();
        self.active.store(false, std::sync::atomic::Ordering::SeqCst);
        *lock(&self.brake_until) = Some(std::time::Instant::now() + brake_for);
        self.publish(&Command::BRAKE, self.clock.now());
    }

    fn plan_age(&self, now: f64) -> Option<f64> {
        lock(&self.gate).newest_sensor_at().map(|t| now - t)
    }
}

/// Why the gate is asked: a finished plan (with its sensor stamp), a failed frame, or the control loop's period.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Trigger {
    Plan(Time),
    Failure,
    Tick,
}

/// What one frame publishes besides control.
struct FrameOut {
    result: FrameResult,
    header: Header,
    lambda: Option<f64>,
    lateral_arc_length: f64,
    ddim_steps: i64,
}

/// Candidates, trajectory, speed variance and markers go out from their own thread, newest frame first: a slow
/// or stalled reliable subscriber on any of them blocks this thread, never inference or control.
struct SideOutputs {
    candidates: Publisher<TrajectoryCandidates>,
    trajectory: Publisher<Path>,
    speed_variance: Publisher<Float32>,
    markers: Publisher<MarkerArray>,
    slot: Mutex<(Option<FrameOut>, bool)>,
    ready: std::sync::Condvar,
}

impl SideOutputs {
    /// Latest wins; returns whether an unpublished frame was replaced.
    fn offer(&self, f: FrameOut) -> bool {
        let mut s = lock(&self.slot);
        let dropped = s.0.replace(f).is_some();
        self.ready.notify_one();
        dropped
    }

    fn stop(&self) {
        lock(&self.slot).1 = true;
        self.ready.notify_all();
    }

    fn run(&self, sh: &Shared) {
        loop {
            let f = {
                let mut s = lock(&self.slot);
                loop {
                    if s.1 {
                        return;
                    }
                    if let Some(f) = s.0.take() {
                        break f;
                    }
                    s = self.ready.wait(s).unwrap_or_else(|e| e.into_inner());
                }
            };
            let t = std::time::Instant::now();
            self.publish(f);
            let ms = t.elapsed().as_secs_f64() * 1e3;
            let mut s = lock(&sh.stats);
            s.side_publish_ms.push_back(ms);
            if s.side_publish_ms.len() > 200 {
                s.side_publish_ms.pop_front();
            }
        }
    }

    fn publish(&self, f: FrameOut) {
        let (r, header) = (&f.result, &f.header);
        let p = &r.plan;
        let n = r.candidates.len();
        let mut wps = Vec::with_capacity(n * 2 * HORIZON);
        for c in &r.candidates {
            for w in c {
                wps.extend(carla_xy_to_ros(*w));
            }
        }
        let u = &p.uncertainty;
        let _ = self.candidates.publish(TrajectoryCandidates {
            header: header.clone(),
            num_candidates: n as u32,
            num_waypoints: HORIZON as u32,
            waypoint_dt: WAYPOINT_DT as f32,
            waypoints: wps,
            speeds: p.speeds.iter().map(|&s| s as f32).collect(),
            yaws: p.yaws_deg.iter().map(|&y| yaw_carla_to_ros(y) as f32).collect(),
            selected_index: p.selected.map(|i| i as i32).unwrap_or(-1),
            speed_variance: u.speed_var as f32,
            yaw_variance: u.yaw_var as f32,
            speed_entropy: u.speed_entropy as f32,
            speed_modes: u.speed_modes as u32,
            lateral_variance: u.lateral_var as f32,
            lateral_arc_length: f.lateral_arc_length as f32,
            safety_rule_enabled: f.lambda.is_some(),
            safety_lambda: f.lambda.unwrap_or(f64::NAN) as f32,
            safety_brake: p.safety_brake,
            desired_speed: p.desired_speed as f32,
            ddim_steps: f.ddim_steps as u32,
            inference_time_ms: r.times.total_ms() as f32,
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
        let _ = self.trajectory.publish(Path { header: header.clone(), poses });
        let _ = self.speed_variance.publish(Float32 { data: u.speed_var as f32 });
        let _ = self.markers.publish(candidate_markers(header, &r.candidates, &p.speeds, p.selected, &p.chosen));
    }
}

/// TEST ONLY faults for the inference thread, from `~/test_only/inject_fault` when `test_only.fault_injection`:
/// `stall S` sleeps S seconds inside the next frame, `error N` fails the next N frames, `panic N` panics inside
/// the next N frames.
#[derive(Debug, Default)]
struct Injected {
    stall_s: f64,
    errors: u32,
    panics: u32,
}

impl Injected {
    fn parse(cmd: &str) -> Option<Injected> {
        let (what, n) = cmd.trim().split_once(' ')?;
        let n: f64 = n.trim().parse().ok().filter(|x: &f64| x.is_finite() && *x >= 0.0 && *x <= 600.0)?;
        match what {
            "stall" => Some(Injected { stall_s: n, ..Default::default() }),
            "error" => Some(Injected { errors: n as u32, ..Default::default() }),
            "panic" => Some(Injected { panics: n as u32, ..Default::default() }),
            _ => None,
        }
    }
}

/// One rcl_interfaces parameter service, answered by `f` in the request/reply format each request came in
/// (ros::services).
fn serve<Req, Resp>(ctx: &Context, fq: &str, name: &str, ty: &str, ps: Arc<ParamServer>, sh: Arc<Shared>, f: fn(&ParamServer, Req) -> Resp) -> Result<()>
where
    Req: serde::de::DeserializeOwned + Send + 'static,
    Resp: serde::Serialize + Send + Sync + 'static,
{
    let qos: ros2_client::dds::rustdds::QosPolicies = (&reliable(10)).into();
    let super::services::RawServer { requests, replies } = super::services::RawServer::new(&ctx.domain_participant(), fq, name, "rcl_interfaces", ty, &qos)?;
    tokio::spawn(async move {
        let mut st = std::pin::pin!(requests.async_sample_stream());
        while let Some(r) = st.next().await {
            let sample = match r {
                Ok(s) => s,
                Err(e) => {
                    sh.undecodable("parameter_services", &format!("{e:?}"));
                    continue;
                }
            };
            let info = sample.sample_info();
            match super::services::decode_request::<Req>(sample.value(), info.related_sample_identity(), info.sample_identity()) {
                Ok((format, req)) => {
                    if let Err(e) = super::services::reply(&replies, format, &f(&ps, req)) {
                        log::warn!("parameter service reply: {e}");
                    }
                }
                Err(e) => sh.undecodable("parameter_services", &e.to_string()),
            }
        }
    });
    Ok(())
}

/// The model and the per-frame pipeline as the parameters ask for them.
fn build_pipeline(params: &NodeParams) -> Result<Pipeline> {
    let device = crate::model::parse_device(&params.device).context("parameter `device`")?;
    let source = if params.init_random_preset.is_empty() {
        WeightsSource::File(params.weights.clone().into())
    } else {
        WeightsSource::InitRandom { preset: params.init_random_preset.clone(), seed: params.seed }
    };
    let (model, origin) = LoadOptions { source, device, force_bf16_on_cpu: false, parallel_on_cpu: Some(params.parallel_on_cpu) }.load().context("parameter `weights` (or `init_random_preset` for untrained weights)")?;
    if !params.init_random_preset.is_empty() {
        log::warn!("running {origin}: not a driving policy");
    }
    let e = &params.lidar_extrinsics;
    let lidar = LidarConfig { extrinsics: Extrinsics { translation: [e[0], e[1], e[2]], rpy: [e[3], e[4], e[5]] }, merge_previous_sweep: params.lidar_merge_previous_sweep, ..Default::default() };
    let dynamic = Dynamic::from_params(params);
    let sampling = SamplingConfig { num_candidates: dynamic.num_candidates, ddim_steps: dynamic.ddim_steps, eta: dynamic.eta, seed: Some(params.seed) };
    let planning = PlanningConfig { lambda: dynamic.safety_rule.then_some(dynamic.safety_lambda), selection: dynamic.selection, seed: params.seed as u64, creep: crate::planning::CreepConfig { reset_m: params.creep_reset_m, pinned_s: params.creep_pinned_s, back_off_s: params.creep_back_off_s, ..crate::planning::CreepConfig::after(params.creep_after_s) }, ..Default::default() };
    Ok(Pipeline::new(model, sampling, lidar, planning)?)
}

/// The parameter server: accepted sets update the dynamic settings and are announced on /parameter_events, as
/// rclcpp does (one event per accepted request, with the changed values).
fn parameter_server(ctx: &Context, node: &mut Node, params: &NodeParams, fq: &str, clock: Arc<NodeClock>, dynamic: Arc<Mutex<Dynamic>>) -> Result<Arc<ParamServer>> {
    let param_events: Publisher<ros2_client::parameters::raw::ParameterEvent> = node.create_publisher(&ctx.get_parameter_events_topic(), None)?;
    let fq = fq.to_string();
    Ok(Arc::new(ParamServer::new(
        params.clone(),
        Box::new(move |p, changes| {
            *lock(&dynamic) = Dynamic::from_params(p);
            for (name, v) in changes {
                log::info!("parameter {name} set to {v:?}");
            }
            let changed = changes.iter().map(|(name, value)| ros2_client::Parameter { name: name.clone(), value: value.clone() }.into()).collect();
            let event = ros2_client::parameters::raw::ParameterEvent {
                stamp: ros2_client::builtin_interfaces::Time::from_nanos(clock.nanos()),
                node: fq.clone(),
                new_parameters: vec![],
                changed_parameters: changed,
                deleted_parameters: vec![],
            };
            if let Err(e) = param_events.publish(event) {
                log::warn!("parameter event: {e:?}");
            }
        }),
    )))
}

/// The six rcl_interfaces parameter services, answered by `ps`.
fn serve_parameters(ctx: &Context, fq: &str, ps: &Arc<ParamServer>, sh: &Arc<Shared>) -> Result<()> {
    use ros2_client::rcl_interfaces::*;
    serve::<ListParametersRequest, ListParametersResponse>(ctx, fq, "list_parameters", "ListParameters", ps.clone(), sh.clone(), |p, r| p.list_parameters(&r))?;
    serve::<GetParametersRequest, GetParametersResponse>(ctx, fq, "get_parameters", "GetParameters", ps.clone(), sh.clone(), |p, r| p.get_parameters(&r))?;
    serve::<GetParameterTypesRequest, GetParameterTypesResponse>(ctx, fq, "get_parameter_types", "GetParameterTypes", ps.clone(), sh.clone(), |p, r| p.get_parameter_types(&r))?;
    serve::<SetParametersRequest, SetParametersResponse>(ctx, fq, "set_parameters", "SetParameters", ps.clone(), sh.clone(), |p, r| p.set_parameters(r))?;
    serve::<SetParametersRequest, SetParametersAtomicallyResponse>(ctx, fq, "set_parameters_atomically", "SetParametersAtomically", ps.clone(), sh.clone(), |p, r| p.set_parameters_atomically(r))?;
    serve::<DescribeParametersRequest, DescribeParametersResponse>(ctx, fq, "describe_parameters", "DescribeParameters", ps.clone(), sh.clone(), |p, r| p.describe_parameters(&r))?;
    Ok(())
}

/// The lifecycle state as the diagnostics and the parameter server see it.
#[derive(Default)]
struct LifecycleStatus {
    state: std::sync::atomic::AtomicU8,
    failure: Mutex<Option<String>>,
}

/// The managed node: rcl_lifecycle's machine over the node's stages. Configure builds the model (or takes the one
/// built at start-up), warms it up and starts the inference thread; activate lets plans reach the control;
/// deactivate brakes for [`SHUTDOWN_GRACE`] and then leaves the control silent; cleanup ends the inference thread,
/// which frees the model; shutdown, from any state, brakes first and then cleans up. One transition at a time.
struct Managed {
    machine: Mutex<lifecycle::Machine>,
    busy: Mutex<()>,
    status: Arc<LifecycleStatus>,
    events: Publisher<lifecycle::TransitionEvent>,
    clock: Arc<NodeClock>,
    ps: Arc<ParamServer>,
    shared: Arc<Shared>,
    control: Arc<ControlOut>,
    side: Arc<SideOutputs>,
    dynamic: Arc<Mutex<Dynamic>>,
    injected: Arc<Mutex<Injected>>,
    /// The running inference thread's end signal, between a configure and a cleanup.
    inference: Mutex<Option<std::sync::mpsc::Receiver<()>>>,
    /// Whether `~/command` was subscribed at start-up (a model that reads it needs it).
    command_subscribed: bool,
    /// The model built before the ROS side under `autostart`, for the first configure.
    prebuilt: Mutex<Option<Pipeline>>,
}

impl Managed {
    fn state(&self) -> u8 {
        lock(&self.machine).current()
    }

    fn publish_event(&self, t: &lifecycle::TransitionDescription) {
        let e = lifecycle::TransitionEvent { timestamp: self.clock.nanos().max(0) as u64, transition: t.transition.clone(), start_state: t.start_state.clone(), goal_state: t.goal_state.clone() };
        if let Err(e) = self.events.publish(e) {
            log::debug!("transition_event publish: {e:?}");
        }
    }

    /// Run one requested transition (by label when it has one, else by id) to its end; whether it succeeded.
    fn change(&self, id: u8, label: &str) -> bool {
        let _one = lock(&self.busy);
        let begun = lock(&self.machine).begin(id, label);
        let first = match begun {
            Ok(t) => t,
            Err(e) => {
                log::warn!("lifecycle: {e}");
                return false;
            }
        };
        self.publish_event(&first);
        self.status.state.store(first.goal_state.id, std::sync::atomic::Ordering::SeqCst);
        log::info!("lifecycle: {} ({} → {})", first.transition.label, first.start_state.label, first.goal_state.label);
        use lifecycle::transition as t;
        let result = match first.transition.id {
            t::CONFIGURE => self.on_configure(),
            t::CLEANUP => self.on_cleanup(Duration::from_secs(10)),
            t::ACTIVATE => {
                self.control.activate();
                Ok(())
            }
            t::DEACTIVATE => {
                self.control.deactivate(SHUTDOWN_GRACE);
                Ok(())
            }
            _ => self.on_shutdown(),
        };
        let outcome = match &result {
            Ok(()) => lifecycle::Outcome::Success,
            Err(_) => lifecycle::Outcome::Failure,
        };
        *lock(&self.status.failure) = result.as_ref().err().map(|why| format!("{}: {why}", first.transition.label));
        if let Err(why) = &result {
            log::error!("lifecycle: {} failed: {why}", first.transition.label);
        }
        let second = lock(&self.machine).finish(outcome);
        self.status.state.store(second.goal_state.id, std::sync::atomic::Ordering::SeqCst);
        self.ps.reload_allowed.store(second.goal_state.id != lifecycle::state::ACTIVE, std::sync::atomic::Ordering::SeqCst);
        self.publish_event(&second);
        log::info!("lifecycle: now {}", second.goal_state.label);
        result.is_ok()
    }

    /// The model from the current parameters (or the start-up one), checked by one warm-up inference, then the
    /// inference thread. A failure leaves nothing running.
    fn on_configure(&self) -> std::result::Result<(), String> {
        let params = self.ps.current();
        let mut pipeline = match lock(&self.prebuilt).take() {
            Some(p) => p,
            None => build_pipeline(&params).map_err(|e| format!("{e:#}"))?,
        };
        let uses_command = pipeline.model.net.uses_command();
        if uses_command && !self.command_subscribed {
            return Err(format!("the model reads the driving command, but the node started with a model that does not and so has no `{}` subscription: restart it", params.topic_command));
        }
        pipeline.warm_up().map_err(|e| format!("warm-up inference: {e}"))?;
        self.shared.set_requiring_command(uses_command);
        self.shared.start_inference();
        let loops = Loops { shared: self.shared.clone(), control: self.control.clone(), dynamic: self.dynamic.clone() };
        let done = spawn_inference(pipeline, loops, self.side.clone(), self.injected.clone(), &params).map_err(|e| format!("inference thread: {e}"))?;
        *lock(&self.inference) = Some(done);
        Ok(())
    }

    /// End the inference thread (it frees the model), waiting up to `wait` for a frame in flight.
    fn on_cleanup(&self, wait: Duration) -> std::result::Result<(), String> {
        self.shared.shutdown();
        match lock(&self.inference).take() {
            Some(done) => done.recv_timeout(wait).map_err(|_| format!("the inference thread did not end within {:.1} s", wait.as_secs_f64())),
            None => Ok(()),
        }
    }

    /// Brake first, whatever the state, then clean up.
    fn on_shutdown(&self) -> std::result::Result<(), String> {
        self.control.deactivate(SHUTDOWN_GRACE);
        self.on_cleanup(SHUTDOWN_GRACE)
    }

    /// SIGINT / SIGTERM: the shutdown transition from the current state (none once finalized).
    fn shutdown_now(&self) -> bool {
        let id = lock(&self.machine).shutdown_id();
        match id {
            Some(id) => self.change(id, ""),
            None => {
                self.control.deactivate(SHUTDOWN_GRACE);
                true
            }
        }
    }
}

/// lifecycle_msgs' five services, in each request's own format (ros::services). A change of state runs off the
/// DDS tasks (a configure loads a model) and is answered when it has ended, as rclcpp answers.
fn serve_lifecycle(ctx: &Context, fq: &str, m: &Arc<Managed>) -> Result<()> {
    use lifecycle::*;
    fn serve_one<Req, Resp>(ctx: &Context, fq: &str, name: &str, ty: &str, m: Arc<Managed>, f: fn(&Managed, Req) -> Resp) -> Result<()>
    where
        Req: serde::de::DeserializeOwned + Send + 'static,
        Resp: serde::Serialize + Send + Sync + 'static,
    {
        let qos: ros2_client::dds::rustdds::QosPolicies = (&reliable(10)).into();
        let super::services::RawServer { requests, replies } = super::services::RawServer::new(&ctx.domain_participant(), fq, name, "lifecycle_msgs", ty, &qos)?;
        let replies = Arc::new(replies);
        tokio::spawn(async move {
            let mut st = std::pin::pin!(requests.async_sample_stream());
            while let Some(r) = st.next().await {
                let sample = match r {
                    Ok(s) => s,
                    Err(e) => {
                        m.shared.undecodable("lifecycle_services", &format!("{e:?}"));
                        continue;
                    }
                };
                let info = sample.sample_info();
                match super::services::decode_request::<Req>(sample.value(), info.related_sample_identity(), info.sample_identity()) {
                    Ok((format, req)) => {
                        let (m, replies) = (m.clone(), replies.clone());
                        tokio::task::spawn_blocking(move || {
                            if let Err(e) = super::services::reply(&replies, format, &f(&m, req)) {
                                log::warn!("lifecycle service reply: {e}");
                            }
                        });
                    }
                    Err(e) => m.shared.undecodable("lifecycle_services", &e.to_string()),
                }
            }
        });
        Ok(())
    }
    serve_one::<ChangeStateRequest, ChangeStateResponse>(ctx, fq, "change_state", "ChangeState", m.clone(), |m, r| ChangeStateResponse { success: m.change(r.transition.id, &r.transition.label) })?;
    serve_one::<EmptyRequest, GetStateResponse>(ctx, fq, "get_state", "GetState", m.clone(), |m, _| GetStateResponse { current_state: LcState::of(m.state()) })?;
    serve_one::<EmptyRequest, GetAvailableStatesResponse>(ctx, fq, "get_available_states", "GetAvailableStates", m.clone(), |_, _| GetAvailableStatesResponse { available_states: available_states() })?;
    serve_one::<EmptyRequest, GetAvailableTransitionsResponse>(ctx, fq, "get_available_transitions", "GetAvailableTransitions", m.clone(), |m, _| GetAvailableTransitionsResponse { available_transitions: lock(&m.machine).available() })?;
    serve_one::<EmptyRequest, GetAvailableTransitionsResponse>(ctx, fq, "get_transition_graph", "GetAvailableTransitions", m.clone(), |_, _| GetAvailableTransitionsResponse { available_transitions: transition_graph() })?;
    Ok(())
}

/// What the inference thread, the control loop and the diagnostics share.
struct Loops {
    shared: Arc<Shared>,
    control: Arc<ControlOut>,
    dynamic: Arc<Mutex<Dynamic>>,
}

/// The inference thread owns the pipeline; the receiver hears when it has ended.
fn spawn_inference(pipeline: Pipeline, l: Loops, side: Arc<SideOutputs>, injected: Arc<Mutex<Injected>>, params: &NodeParams) -> Result<std::sync::mpsc::Receiver<()>> {
    let (done_tx, done_rx) = std::sync::mpsc::channel::<()>();
    let base = params.base_frame.clone();
    // The split over two inference threads runs on the CPU only (`EnDfuser::parallel`); on CUDA all cores stay.
    let split = params.parallel_on_cpu && pipeline.model.device == tch::Device::Cpu;
    let threads = match params.torch_threads {
        0 if split => std::thread::available_parallelism().map_or(1, |n| (n.get() / 2).max(1)) as i64,
        t => t,
    };
    std::thread::Builder::new().name("inference".into()).spawn(move || {
        if threads > 0 {
            tch::set_num_threads(threads as i32); // OpenMP settings are per calling thread
        }
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| inference_loop(pipeline, &l.shared, &l.control, &side, &l.dynamic, &injected, base)));
        if r.is_err() {
            log::error!("the inference thread panicked outside a frame; the control loop brakes from here on");
        }
        l.shared.set_inference_exited();
        let _ = done_tx.send(());
    })?;
    Ok(done_rx)
}

/// Diagnostics at 1 Hz, named the diagnostic_updater way.
fn spawn_diagnostics(diagnostics: Publisher<DiagnosticArray>, l: Loops, clock: Arc<NodeClock>, ps: Arc<ParamServer>, lc: Arc<LifecycleStatus>, params: &NodeParams, fq: &str) {
    let hw = params.hardware_id.clone();
    let device = params.device.clone();
    let fq = fq.trim_start_matches('/').to_string();
    let expected = params.expected_rate_hz;
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs(1));
        loop {
            tick.tick().await;
            let d = lock(&l.dynamic).clone();
            let failure = lock(&lc.failure).clone();
            let ctx = DiagContext {
                node: &fq,
                hw: &hw,
                device: &device,
                expected_hz: expected,
                input_timeout_s: d.input_timeout_s,
                plan_timeout_s: d.plan_timeout_s,
                lambda: d.safety_rule.then_some(d.safety_lambda),
                plan_age_s: l.control.plan_age(l.shared.now()),
                params_accepted: ps.accepted.load(std::sync::atomic::Ordering::Relaxed),
                params_refused: ps.refused.load(std::sync::atomic::Ordering::Relaxed),
                lifecycle: lifecycle::state_label(lc.state.load(std::sync::atomic::Ordering::SeqCst)),
                lifecycle_failure: failure.as_deref(),
            };
            let status = l.shared.diagnostics(&ctx);
            let _ = diagnostics.publish(DiagnosticArray { header: Header { stamp: clock.now(), frame_id: String::new() }, status });
        }
    });
}

pub fn run(argv: Vec<String>) -> Result<()> {
    let ros = RosArgs::parse(argv).context("--ros-args")?;
    let node_name = ros.node_name.clone().unwrap_or_else(|| "endfuser".into());
    let namespace = ros.namespace.clone().unwrap_or_else(|| "/".into());
    let mut levels = LogLevels::default();
    for l in &ros.log_levels {
        levels.apply(l, &node_name).context("--ros-args")?;
    }
    logging::init(&levels);
    let fq = format!("{}/{}", namespace.trim_end_matches('/'), node_name);
    let params = NodeParams::load(&ros, &node_name, &fq)?;

    // Under autostart, the model first: a bad weights file or config stops start-up with the file and tensor named.
    // Without it the node waits, unconfigured, and a manager's configure builds the model (or fails, and says why).
    let pipeline = if params.autostart { Some(build_pipeline(&params)?) } else { None };
    // A model that reads the driving command needs `~/command`; before a configure the model is not known, so the
    // node then subscribes it in case.
    let pipeline_uses_command = pipeline.as_ref().map_or(true, |p| p.model.net.uses_command());
    let dynamic = Dynamic::from_params(&params);
    if params.lock_safety_parameters {
        log::info!("safety parameters (safety_rule, safety_lambda, input_timeout_s, plan_timeout_s) are read-only at run time");
    }
    if params.test_fault_injection {
        log::warn!("TEST ONLY fault injection is on (~/test_only/inject_fault): never use this in a vehicle");
    }

    // ROS side.
    let ctx = ros_context()?;
    let dyn_shared = Arc::new(Mutex::new(dynamic));
    // The node's own /rosout writer (ros::logging), with rcl's QoS; ros2-client's keeps only the last record.
    let opts = NodeOptions::new().enable_rosout(false).start_parameter_services(false);
    let mut node = ctx.new_node(NodeName::new(&namespace, &node_name).map_err(|e| anyhow::anyhow!("node name: {e:?}"))?, opts).map_err(|e| anyhow::anyhow!("creating node: {e:?}"))?;
    if !ros.disable_rosout {
        let t = node.create_topic(&Name::parse("/rosout").map_err(|e| anyhow::anyhow!("{e:?}"))?, MessageTypeName::new("rcl_interfaces", "Log"), &logging::ROSOUT_QOS)?;
        logging::attach_rosout(node.create_publisher(&t, None)?, logging::logger_name(&namespace, &node_name));
    }
    let names = std::cell::RefCell::new(Vec::<String>::new());
    let topic = |node: &Node, name: &str, pkg: &str, ty: &str, qos: &QosProfile| -> Result<ros2_client::dds::rustdds::Topic> {
        names.borrow_mut().push(name.to_string());
        let full = resolve_topic(name, &namespace, &node_name, &ros.remaps);
        let n = Name::parse(&full).map_err(|e| anyhow::anyhow!("topic `{full}`: {e:?}"))?;
        log::info!("{name} → {full} ({pkg}/{ty})");
        Ok(node.create_topic(&n, MessageTypeName::new(pkg, ty), qos)?)
    };
    let latched = reliable(1).durability(Durability::TransientLocal);
    let out_qos = reliable(10);
    let clock = Arc::new(NodeClock { sim: params.use_sim_time, sim_ns: Default::default() });
    let control = Arc::new(ControlOut {
        gate: Mutex::new(Gate::default()),
        vehicle_control: node.create_publisher(&topic(&node, &params.topic_control, "carla_msgs", "CarlaEgoVehicleControl", &CONTROL_QOS)?, None)?,
        cmd_vel: node.create_publisher(&topic(&node, "~/cmd_vel", "geometry_msgs", "Twist", &CONTROL_QOS)?, None)?,
        base: params.base_frame.clone(),
        clock: clock.clone(),
        active: Default::default(),
        activations: Default::default(),
        brake_until: Mutex::new(None),
    });
    let side = Arc::new(SideOutputs {
        candidates: node.create_publisher(&topic(&node, "~/candidates", "endfuser_msgs", "TrajectoryCandidates", &out_qos)?, None)?,
        trajectory: node.create_publisher(&topic(&node, "~/trajectory", "nav_msgs", "Path", &out_qos)?, None)?,
        speed_variance: node.create_publisher(&topic(&node, "~/speed_variance", "std_msgs", "Float32", &out_qos)?, None)?,
        markers: node.create_publisher(&topic(&node, "~/markers", "visualization_msgs", "MarkerArray", &out_qos)?, None)?,
        slot: Mutex::new((None, false)),
        ready: std::sync::Condvar::new(),
    });
    let diagnostics: Publisher<DiagnosticArray> = node.create_publisher(&topic(&node, "/diagnostics", "diagnostic_msgs", "DiagnosticArray", &out_qos)?, None)?;
    let transition_events = node.create_publisher(&topic(&node, "~/transition_event", "lifecycle_msgs", "TransitionEvent", &reliable(10))?, None)?;
    let cam_sub = node.create_subscription::<Image>(&topic(&node, &params.topic_camera, "sensor_msgs", "Image", &SENSOR_QOS)?, None)?;
    let lidar_sub = node.create_subscription::<PointCloud2>(&topic(&node, &params.topic_lidar, "sensor_msgs", "PointCloud2", &SENSOR_QOS)?, None)?;
    let tp_sub = node.create_subscription::<PointStamped>(&topic(&node, &params.topic_target_point, "geometry_msgs", "PointStamped", &reliable(5))?, None)?;
    let route_sub = node.create_subscription::<Path>(&topic(&node, &params.topic_route, "nav_msgs", "Path", &latched)?, None)?;
    let speed_sub = node.create_subscription::<Float32>(&topic(&node, &params.topic_speed, "std_msgs", "Float32", &SENSOR_QOS)?, None)?;
    // Latched like the route: a route follower publishes the command when it changes.
    let command_sub = if pipeline_uses_command {
        Some(node.create_subscription::<Int8>(&topic(&node, &params.topic_command, "std_msgs", "Int8", &latched)?, None)?)
    } else {
        None
    };
    let clock_sub = node.create_subscription::<Clock>(&topic(&node, "/clock", "rosgraph_msgs", "Clock", &SENSOR_QOS)?, None)?;
    let odom_sub = node.create_subscription::<Odometry>(&topic(&node, &params.topic_odometry, "nav_msgs", "Odometry", &SENSOR_QOS)?, None)?;
    // tf2's QoS: /tf reliable keep-last 100; /tf_static reliable, transient local (latched mounts).
    let tf_sub = node.create_subscription::<TFMessage>(&topic(&node, "/tf", "tf2_msgs", "TFMessage", &reliable(100))?, None)?;
    let tf_static_sub = node.create_subscription::<TFMessage>(&topic(&node, "/tf_static", "tf2_msgs", "TFMessage", &reliable(100).durability(Durability::TransientLocal))?, None)?;
    let inject_sub = if params.test_fault_injection {
        Some(node.create_subscription::<StringMsg>(&topic(&node, "~/test_only/inject_fault", "std_msgs", "String", &reliable(10))?, None)?)
    } else {
        None
    };

    for (from, to) in unused_remaps(&names.borrow(), &namespace, &node_name, &ros.remaps) {
        let home = std::env::var("HOME").ok().filter(|h| !h.is_empty() && from.starts_with(h.as_str()));
        let hint = if home.is_some() { " (did the shell expand `~`? quote the rule: -r '~/...:=...')" } else { "" };
        log::warn!("remap rule `{from}:={to}` matches no topic of this node{hint}; its topics: {}", names.borrow().join(", "));
    }
    let shared = Arc::new(Shared::new(&params).requiring_command(pipeline.as_ref().is_some_and(|p| p.model.net.uses_command())));
    let injected = Arc::new(Mutex::new(Injected::default()));
    let param_server = parameter_server(&ctx, &mut node, &params, &fq, clock.clone(), dyn_shared.clone())?;
    let status = Arc::new(LifecycleStatus::default());
    status.state.store(lifecycle::state::UNCONFIGURED, std::sync::atomic::Ordering::SeqCst);
    param_server.reload_allowed.store(true, std::sync::atomic::Ordering::SeqCst);
    let managed = Arc::new(Managed {
        machine: Mutex::new(lifecycle::Machine::default()),
        busy: Mutex::new(()),
        status: status.clone(),
        events: transition_events,
        clock: clock.clone(),
        ps: param_server.clone(),
        shared: shared.clone(),
        control: control.clone(),
        side: side.clone(),
        dynamic: dyn_shared.clone(),
        injected: injected.clone(),
        inference: Mutex::new(None),
        command_subscribed: command_sub.is_some(),
        prebuilt: Mutex::new(pipeline),
    });
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let finished = rt.block_on(async {
        serve_parameters(&ctx, &fq, &param_server, &shared)?;
        serve_lifecycle(&ctx, &fq, &managed)?;
        tokio::spawn(node.spinner().map_err(|e| anyhow::anyhow!("{e:?}"))?.spin());

        macro_rules! subscribe {
            ($sub:expr, $topic:expr, |$msg:ident, $sh:ident| $body:expr) => {{
                let $sh = shared.clone();
                tokio::spawn(async move {
                    let sub = $sub;
                    let mut stream = std::pin::pin!(sub.async_stream());
                    while let Some(r) = stream.next().await {
                        match r {
                            Ok(($msg, _info)) => $body,
                            Err(e) => $sh.undecodable($topic, &format!("{e:?}")),
                        }
                    }
                    log::error!("{} subscription ended", $topic);
                });
            }};
        }
        subscribe!(cam_sub, "camera", |m, sh| sh.on_camera(m));
        subscribe!(lidar_sub, "lidar", |m, sh| sh.on_lidar(m));
        subscribe!(tp_sub, "target_point", |m, sh| sh.on_target(m));
        subscribe!(route_sub, "route", |m, sh| sh.on_route(m));
        subscribe!(speed_sub, "speed", |m, sh| sh.on_speed(m));
        if let Some(sub) = command_sub {
            subscribe!(sub, "command", |m, sh| sh.on_command(m));
        }
        subscribe!(odom_sub, "odometry", |m, sh| sh.on_odometry(m));
        subscribe!(tf_sub, "tf", |m, sh| sh.on_tf(m));
        subscribe!(tf_static_sub, "tf_static", |m, sh| sh.on_tf(m));
        {
            // Stamps follow /clock under use_sim_time; the clock's health is an input of its own.
            let c = clock.clone();
            subscribe!(clock_sub, "clock", |m, sh| {
                c.sim_ns.store(m.clock.sec as i64 * 1_000_000_000 + m.clock.nanosec as i64, std::sync::atomic::Ordering::Relaxed);
                sh.on_clock(m)
            });
        }
        if let Some(sub) = inject_sub {
            let inj = injected.clone();
            subscribe!(sub, "test_only/inject_fault", |m, sh| match Injected::parse(&m.data) {
                Some(f) => {
                    log::warn!("TEST ONLY: injecting {f:?}");
                    *lock(&inj) = f;
                }
                None => sh.malformed("test_only/inject_fault", "unknown_command", &m.data),
            });
        }

        {
            let (side, sh) = (side.clone(), shared.clone());
            std::thread::Builder::new().name("side-outputs".into()).spawn(move || side.run(&sh))?;
        }
        // Control loop: brakes within one period of the plan or an input going stale.
        {
            let (sh, ctl, dy) = (shared.clone(), control.clone(), dyn_shared.clone());
            let period = Duration::from_secs_f64(1.0 / params.control_rate_hz);
            tokio::spawn(async move {
                let mut tick = tokio::time::interval(period);
                tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
                loop {
                    tick.tick().await;
                    let d = lock(&dy).clone();
                    ctl.tick(&sh, &d);
                }
            });
        }
        spawn_diagnostics(diagnostics, Loops { shared: shared.clone(), control: control.clone(), dynamic: dyn_shared.clone() }, clock.clone(), param_server.clone(), status.clone(), &params, &fq);
        if params.autostart {
            // Today's start: configure (the model built above, warmed up) and activate, as transitions.
            let m = managed.clone();
            let ok = tokio::task::spawn_blocking(move || m.change(lifecycle::transition::CONFIGURE, "") && m.change(lifecycle::transition::ACTIVATE, "")).await?;
            if !ok {
                bail!("autostart: {}", lock(&status.failure).clone().unwrap_or_else(|| "configure or activate failed".into()));
            }
            log::info!("endfuser node `{fq}` running");
        } else {
            log::info!("endfuser node `{fq}` unconfigured: waiting for a lifecycle manager (autostart is false)");
        }
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        tokio::select! {
            r = tokio::signal::ctrl_c() => r?,
            _ = term.recv() => {}
        }
        // Final brake: the shutdown transition from whatever state the node is in brakes, and the control loop
        // keeps sending brakes for the grace period so that reliable subscribers have one acknowledged before the
        // participant goes.
        log::info!("shutting down: braking");
        let t0 = std::time::Instant::now();
        let m = managed.clone();
        let finished = tokio::task::spawn_blocking(move || m.shutdown_now()).await.unwrap_or(false);
        side.stop();
        tokio::time::sleep(SHUTDOWN_GRACE.saturating_sub(t0.elapsed())).await;
        Ok::<_, anyhow::Error>(finished)
    })?;
    // Leave without running libtorch's static destructors under a frame still in flight.
    log::info!("endfuser node stopped");
    if !finished {
        // SAFETY: _exit ends the process at once; nothing after this point needs to run.
        unsafe { libc::_exit(0) }
    }
    Ok(())
}

fn inference_loop(mut pipe: Pipeline, sh: &Shared, ctl: &ControlOut, side: &SideOutputs, dy: &Mutex<Dynamic>, inj: &Mutex<Injected>, base: String) {
    let mut applied: Option<Dynamic> = None;
    let mut activation = 0;
    while let Some(pf) = sh.wait_frame() {
        if !ctl.is_active() {
            continue; // configured but inactive: inputs are kept fresh, nothing is planned
        }
        let a = ctl.activations.load(std::sync::atomic::Ordering::SeqCst);
        if a != activation {
            pipe.reset_creep();
            activation = a;
        }
        sh.set_busy(true);
        let (img, cloud) = (&pf.image, &pf.cloud);
        let d = lock(dy).clone();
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
        let (target, speed, pose, command) = sh.guidance();
        let (Some(target), Some(speed), Some(command)) = (target, speed, command) else {
            let why = if command.is_none() { "no driving command yet (the model reads topics.command)" } else { "no target point or speed yet" };
            sh.frame_failed(why.into());
            ctl.on_failure(sh, &d, why.into());
            sh.set_busy(false);
            continue;
        };
        let fields = super::state::fields(cloud);
        let Ok(encoding) = img.encoding.parse() else {
            sh.set_busy(false);
            continue; // rejected at receive time already
        };
        pipe.set_lidar_to_base(sh.lidar_mount(&cloud.header.frame_id, &img.header.frame_id));
        let frame = SensorFrame {
            image: ImageView { width: img.width, height: img.height, step: img.step, encoding, data: &img.data },
            cloud: super::state::cloud_view(cloud, &fields),
            pose,
            target,
            speed,
            command,
            stamp_s: Some(stamp.as_secs_f64()),
        };
        let fault = std::mem::take(&mut *lock(inj));
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            if fault.stall_s > 0.0 {
                std::thread::sleep(Duration::from_secs_f64(fault.stall_s));
            }
            if fault.panics > 0 {
                panic!("TEST ONLY: injected panic");
            }
            if fault.errors > 0 {
                return Err("TEST ONLY: injected inference error".to_string());
            }
            pipe.run(&frame).map_err(|e| e.to_string())
        }));
        // Leftover injected errors and panics apply to the following frames.
        if fault.errors > 1 || fault.panics > 1 {
            let mut i = lock(inj);
            i.errors += fault.errors.saturating_sub(1);
            i.panics += fault.panics.saturating_sub(1);
        }
        match outcome {
            Ok(Ok(r)) => {
                let p = &r.plan;
                let command = Command { throttle: p.control.throttle as f32, steer: p.control.steer as f32, brake: p.control.brake as f32, reverse: p.control.reverse, linear_x: p.twist.linear_x, angular_z: p.twist.angular_z };
                // Control first; everything else after, from its own thread.
                ctl.on_plan(sh, &d, Planned { command, sensor_at: pf.ready_at }, stamp);
                let ms = r.times.total_ms();
                let (speed_var, brake) = (p.uncertainty.speed_var, p.safety_brake);
                let header = Header { stamp, frame_id: base.clone() };
                let out = FrameOut { result: r, header, lambda: pipe.planner.cfg.lambda, lateral_arc_length: pipe.planner.cfg.lateral_arc_length, ddim_steps: pipe.sampling().ddim_steps };
                if ctl.is_active() && side.offer(out) {
                    lock(&sh.stats).output_drops += 1;
                }
                let total = (sh.now() - pf.ready_at) * 1e3;
                let wait = (pf.taken_at - pf.ready_at) * 1e3;
                sh.frame_done(ms, speed_var, brake, (total, wait, ms));
            }
            Ok(Err(e)) => {
                sh.frame_failed(e.clone());
                ctl.on_failure(sh, &d, e);
            }
            Err(panic) => {
                let msg = panic.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| panic.downcast_ref::<String>().cloned()).unwrap_or_else(|| "unknown panic".into());
                lock(&sh.stats).panics += 1;
                sh.frame_failed(format!("panic in inference: {msg}"));
                ctl.on_failure(sh, &d, format!("panic in inference: {msg}"));
            }
        }
        sh.set_busy(false);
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
