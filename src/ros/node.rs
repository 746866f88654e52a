//! The `endfuser` ROS 2 node's wiring: parameters, the DDS participant, topics and services, then the stages of a
//! frame's path, each in its own module: subscriptions → input checks and pairing ([`super::state`]) → the
//! inference thread ([`super::inference`]) → the control gate ([`super::control`]), then the other outputs from their
//! own thread ([`super::outputs`]). The 20 Hz control loop asks the gate every period, so a stale input, a stale or
//! failed plan, or shutdown is a brake; diagnostics go out at 1 Hz ([`super::diagnostics`]); parameters are served
//! under their contracts, the lifecycle by [`super::managed`].
use super::lifecycle::LifecycleStatus;
use super::params::Dynamic;
use super::clock::*;
use super::control::*;
use super::diagnostics::*;
use super::inference::*;
use super::managed::*;
use super::outputs::*;
use super::qos::*;
use super::topics;
use super::args::{resolve_topic, unused_remaps, RosArgs};
use super::logging::{self, LogLevels};
use super::msgs::*;
use super::param_server::ParamServer;
use super::recorder::Taps;
use super::params::NodeParams;
use super::safety::Gate;
use super::lifecycle;
use super::state::{lock, Shared};
use anyhow::{bail, Context as _, Result};
use futures::StreamExt;
use ros2_client::dds::{Context, Node, Publisher};
use ros2_client::{MessageTypeName, Name, NodeName, NodeOptions};
use std::sync::{Arc, Mutex};
use std::time::Duration;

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

/// One rcl_interfaces parameter service, answered by `f` in the request/reply format each request came in
/// (ros::services).
fn serve<Req, Resp>(ctx: &Context, fq: &str, name: &str, ty: &str, ps: Arc<ParamServer>, sh: Arc<Shared>, f: fn(&ParamServer, Req) -> Resp) -> Result<()>
where
    Req: serde::de::DeserializeOwned + Send + 'static,
    Resp: serde::Serialize + Send + Sync + 'static,
{
    let qos: ros2_client::dds::rustdds::QosPolicies = (&reliable(10)).into();
    let undecodable = move |why: &str| sh.undecodable("parameter_services", why);
    super::services::spawn_server(&ctx.domain_participant(), (fq, name, "rcl_interfaces", ty), &qos, super::services::Handler::Inline, undecodable, move |r| f(&ps, r))?;
    Ok(())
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

/// The hard-case recorder on the node's resolved topic names, under `recorder.*`.
fn start_recorder(params: &NodeParams, fq: &str, resolved: &dyn Fn(&str) -> String, clock: Arc<NodeClock>, with_command: bool) -> Result<Arc<Taps>> {
    use super::recorder::*;
    let keys: Vec<&'static str> = RECORDED_INPUTS.iter().chain(RECORDED_OUTPUTS).copied().filter(|k| with_command || *k != "command").collect();
    let channels: Vec<Channel> = keys
        .iter()
        .map(|k| {
            let s = topics::spec(k);
            Channel { topic: resolved(k), msgtype: format!("{}/msg/{}", s.package, s.type_name), qos: offered_qos(s.qos) }
        })
        .collect();
    let cfg = RecorderConfig {
        directory: params.recorder_directory.clone().into(),
        pre_s: params.recorder_pre_s,
        post_s: params.recorder_post_s,
        max_buffer_bytes: params.recorder_max_buffer_mb as u64 * 1_000_000,
        max_disk_bytes: params.recorder_max_disk_mb as u64 * 1_000_000,
        sigma_threshold: params.recorder_sigma_threshold,
        on_disk_full: DiskFull::parse(&params.recorder_on_disk_full).context("recorder.on_disk_full")?,
        node: fq.to_string(),
        parameters: params.as_strings(),
    };
    let c = clock.clone();
    let rec = Recorder::start(cfg, channels, move || c.nanos()).with_context(|| format!("recorder.directory `{}`", params.recorder_directory))?;
    log::info!("recorder: segments of {} s before to {} s after each hard case in {}", params.recorder_pre_s, params.recorder_post_s, params.recorder_directory);
    let indexed: Vec<(&'static str, usize)> = keys.iter().enumerate().map(|(i, k)| (*k, i)).collect();
    Ok(Arc::new(Taps::new(rec, clock, &indexed)))
}

/// `~/snapshot` (std_srvs/srv/Trigger): cut a segment now; the reply names it once written.
fn serve_snapshot(ctx: &Context, fq: &str, taps: Arc<Taps>, sh: Arc<Shared>) -> Result<()> {
    let qos: ros2_client::dds::rustdds::QosPolicies = (&reliable(10)).into();
    let undecodable = move |why: &str| sh.undecodable("snapshot_service", why);
    let wait = Duration::from_secs_f64(taps.rec.cfg.post_s + 10.0);
    super::services::spawn_server(&ctx.domain_participant(), (fq, "snapshot", "std_srvs", "Trigger"), &qos, super::services::Handler::Blocking, undecodable, move |_: EmptyRequest| match taps.rec.snapshot(taps.now_ns(), wait) {
        Ok(p) => TriggerResponse { success: true, message: p.display().to_string() },
        Err(e) => TriggerResponse { success: false, message: e },
    })?;
    Ok(())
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
        let r = topics::spec("rosout");
        let t = node.create_topic(&Name::parse(r.name).map_err(|e| anyhow::anyhow!("{e:?}"))?, MessageTypeName::new(r.package, r.type_name), &profile(r.qos))?;
        logging::attach_rosout(node.create_publisher(&t, None)?, logging::logger_name(&namespace, &node_name));
    }
    let names = std::cell::RefCell::new(Vec::<String>::new());
    let resolved = |key: &str| resolve_topic(&topics::spec(key).name_with(&params), &namespace, &node_name, &ros.remaps);
    // Every topic from the one table (ros::topics): its name (or the parameter's), type and QoS.
    let topic = |node: &Node, key: &str| -> Result<ros2_client::dds::rustdds::Topic> {
        let s = topics::spec(key);
        let name = s.name_with(&params);
        names.borrow_mut().push(name.clone());
        let full = resolved(key);
        let n = Name::parse(&full).map_err(|e| anyhow::anyhow!("topic `{full}`: {e:?}"))?;
        log::info!("{name} → {full} ({}/{})", s.package, s.type_name);
        Ok(node.create_topic(&n, MessageTypeName::new(s.package, s.type_name), &profile(s.qos))?)
    };
    let clock = Arc::new(NodeClock { sim: params.use_sim_time, sim_ns: Default::default() });
    let taps = if params.recorder_enabled { Some(start_recorder(&params, &fq, &resolved, clock.clone(), pipeline_uses_command)?) } else { None };
    let control = Arc::new(ControlOut {
        gate: Mutex::new(Gate::default()),
        vehicle_control: node.create_publisher(&topic(&node, "control")?, None)?,
        cmd_vel: node.create_publisher(&topic(&node, "cmd_vel")?, None)?,
        base: params.base_frame.clone(),
        clock: clock.clone(),
        active: Default::default(),
        activations: Default::default(),
        brake_until: Mutex::new(None),
        drove: Default::default(),
        taps: taps.clone(),
    });
    let side = Arc::new(SideOutputs {
        candidates: node.create_publisher(&topic(&node, "candidates")?, None)?,
        trajectory: node.create_publisher(&topic(&node, "trajectory")?, None)?,
        speed_variance: node.create_publisher(&topic(&node, "speed_variance")?, None)?,
        markers: node.create_publisher(&topic(&node, "markers")?, None)?,
        slot: Mutex::new((None, false)),
        ready: std::sync::Condvar::new(),
        taps: taps.clone(),
    });
    let diagnostics: Publisher<DiagnosticArray> = node.create_publisher(&topic(&node, "diagnostics")?, None)?;
    let transition_events = node.create_publisher(&topic(&node, "transition_event")?, None)?;
    // The input topics, kept for the recorder's taps.
    let mut inputs = std::collections::BTreeMap::new();
    let mut input = |node: &Node, key: &'static str| -> Result<ros2_client::dds::rustdds::Topic> {
        let t = topic(node, key)?;
        inputs.insert(key, t.clone());
        Ok(t)
    };
    let cam_sub = node.create_subscription::<Image>(&input(&node, "camera")?, None)?;
    let lidar_sub = node.create_subscription::<PointCloud2>(&input(&node, "lidar")?, None)?;
    let tp_sub = node.create_subscription::<PointStamped>(&input(&node, "target_point")?, None)?;
    let route_sub = node.create_subscription::<Path>(&input(&node, "route")?, None)?;
    let speed_sub = node.create_subscription::<Float32>(&input(&node, "speed")?, None)?;
    // Latched like the route: a route follower publishes the command when it changes.
    let command_sub = if pipeline_uses_command {
        Some(node.create_subscription::<Int8>(&input(&node, "command")?, None)?)
    } else {
        None
    };
    let clock_sub = node.create_subscription::<Clock>(&input(&node, "clock")?, None)?;
    let odom_sub = node.create_subscription::<Odometry>(&input(&node, "odometry")?, None)?;
    // tf2's QoS: /tf reliable keep-last 100; /tf_static reliable, transient local (latched mounts).
    let tf_sub = node.create_subscription::<TFMessage>(&input(&node, "tf")?, None)?;
    let tf_static_sub = node.create_subscription::<TFMessage>(&input(&node, "tf_static")?, None)?;
    let inject_sub = if params.test_fault_injection {
        Some(node.create_subscription::<StringMsg>(&topic(&node, "inject_fault")?, None)?)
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
    param_server.reload_allowed.store(true, std::sync::atomic::Ordering::SeqCst);
    let managed = Arc::new(Managed {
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
        if let Some(t) = &taps {
            serve_snapshot(&ctx, &fq, t.clone(), shared.clone())?;
            let dp = ctx.domain_participant();
            for (key, tp) in &inputs {
                if let Some(ch) = t.rec.channel(&resolved(key)) {
                    let qos: ros2_client::dds::rustdds::QosPolicies = (&profile(topics::spec(key).qos)).into();
                    super::recorder::spawn_input_tap(&dp, tp, &qos, t.clone(), ch).map_err(|e| anyhow::anyhow!("recorder tap on {key}: {e:?}"))?;
                }
            }
        }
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
            let rec = taps.as_ref().map(|t| t.rec.clone());
            subscribe!(sub, "test_only/inject_fault", |m, sh| match Injected::parse(&m.data) {
                _ if m.data.starts_with("recorder_stall ") => match (&rec, m.data["recorder_stall ".len()..].trim().parse::<f64>()) {
                    (Some(r), Ok(s)) if (0.0..=600.0).contains(&s) => {
                        log::warn!("TEST ONLY: the recorder's writer will stall {s} s");
                        r.stats.writer_stall_ms.store((s * 1e3) as u64, std::sync::atomic::Ordering::Relaxed);
                    }
                    _ => sh.malformed("test_only/inject_fault", "unknown_command", &m.data),
                },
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
        spawn_diagnostics(diagnostics, Loops { shared: shared.clone(), control: control.clone(), dynamic: dyn_shared.clone() }, clock.clone(), param_server.clone(), status.clone(), taps.clone(), &params, &fq);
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
        if let Some(t) = taps.clone() {
            // The segment of a fault that ends in a shutdown is worth keeping: written, cut short, within 2 s.
            let written = tokio::task::spawn_blocking(move || t.rec.flush(Duration::from_secs(2))).await.unwrap_or(false);
            if !written {
                log::warn!("recorder: the open segment was not written before shutdown");
            }
        }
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
