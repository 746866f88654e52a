//! Diagnostics at 1 Hz, named the diagnostic_updater way.
use super::recorder::Taps;
use super::clock::*;
use super::control::Loops;
use super::lifecycle::LifecycleStatus;
use super::msgs::*;
use super::param_server::ParamServer;
use super::params::NodeParams;
use super::lifecycle;
use super::state::{lock, Arrival, Arrivals, Shared};
use std::time::Instant;
use ros2_client::dds::Publisher;
use std::sync::Arc;
use std::time::Duration;

/// The TF++ camera rig in REP-103 `base_link` (x forward, y left): what the model was trained with.
const TFPP_CAMERA_ROS: [f64; 3] = crate::frames::carla_xyz_to_ros_f64(crate::dataset::CAMERA_POS);

/// x, y, z, roll, pitch, yaw of an isometry, as the `lidar.extrinsics` parameter writes them.
fn xyz_rpy(iso: &nalgebra::Isometry3<f64>) -> String {
    let t = iso.translation.vector;
    let (r, p, y) = iso.rotation.euler_angles();
    format!("[{:.3}, {:.3}, {:.3}, {r:.4}, {p:.4}, {y:.4}]", t.x, t.y, t.z)
}

/// Diagnostics at 1 Hz, named the diagnostic_updater way.
pub(super) fn spawn_diagnostics(diagnostics: Publisher<DiagnosticArray>, l: Loops, clock: Arc<NodeClock>, ps: Arc<ParamServer>, lc: Arc<LifecycleStatus>, taps: Option<Arc<Taps>>, params: &NodeParams, fq: &str) {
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
                lifecycle: lifecycle::state_label(lc.state()),
                lifecycle_failure: failure.as_deref(),
            };
            let mut status = l.shared.diagnostics(&ctx);
            if let Some(t) = &taps {
                let (level, message, values) = super::recorder::status(&t.rec);
                status.push(DiagnosticStatus { level, name: format!("{fq}: recorder"), message, hardware_id: hw.clone(), values: values.into_iter().map(|(key, value)| KeyValue { key, value }).collect() });
            }
            let array = DiagnosticArray { header: Header { stamp: clock.now(), frame_id: String::new() }, status };
            if let Some(t) = &taps {
                t.out("diagnostics", &array);
            }
            let _ = diagnostics.publish(array);
        }
    });
}

/// Why the plan rate is below the expected rate: whose fault a stutter is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stutter {
    /// The rate is as expected.
    None,
    /// An input arrives late or in bursts: its inter-arrival p95 is over 1.5 periods, or its worst gap over 3.
    Input,
    /// The inputs keep time and the pipeline's p95 is over one period.
    Planner,
    /// Neither: the inputs keep time and the planner keeps up (a paused or restarted source, too few frames yet).
    Unknown,
}

impl Stutter {
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Input => "input",
            Self::Planner => "planner",
            Self::Unknown => "unknown",
        }
    }

    /// From the plan rate, the expected rate, the inputs' inter-arrival (p95, max) in ms and the pipeline's p95.
    pub fn classify(rate_hz: f64, expected_hz: f64, inputs: &[Option<(f64, f64)>], pipeline_p95_ms: Option<f64>) -> Self {
        if rate_hz >= 0.8 * expected_hz {
            return Self::None;
        }
        let period = 1e3 / expected_hz;
        if inputs.iter().flatten().any(|&(p95, max)| p95 > 1.5 * period || max > 3.0 * period) {
            Self::Input
        } else if pipeline_p95_ms.is_some_and(|p| p > period) {
            Self::Planner
        } else {
            Self::Unknown
        }
    }
}

impl Shared {
    /// The three diagnostic_updater-style statuses: inference, inputs, uncertainty.
    pub fn diagnostics(&self, c: &DiagContext) -> Vec<DiagnosticStatus> {
        let (node, hw, device, expected_hz, lambda) = (c.node, c.hw, c.device, c.expected_hz, c.lambda);
        let stale = self.stale_inputs(c.input_timeout_s);
        let ages: Vec<(String, String)> = {
            let now = self.now();
            let i = lock(&self.inputs);
            let age = |t: Option<Arrival>| t.map(|t| format!("{:.3}", now - t)).unwrap_or_else(|| "never".into());
            vec![
                ("camera_age_s".into(), age(i.camera_at)),
                ("lidar_age_s".into(), age(i.lidar_at)),
                ("speed_age_s".into(), age(i.speed.map(|s| s.1))),
                ("target_point_age_s".into(), age(i.target_vehicle.map(|t| t.1).into_iter().chain(i.target_world.map(|t| t.1)).reduce(f64::max))),
                ("odometry_age_s".into(), age(i.pose.map(|p| p.1))),
                ("pose_source".into(), i.pose_source.unwrap_or("none").to_string()),
                ("route_points".into(), i.route.len().to_string()),
                ("command".into(), match (self.needs_command(), i.command) {
                    (false, _) => "unused".into(),
                    (true, None) => "none".into(),
                    (true, Some((c, t))) => format!("{} ({:.3} s ago)", c.name(), now - t),
                }),
            ]
        };
        let s = lock(&self.stats);
        let kv = |k: &str, v: String| KeyValue { key: k.into(), value: v };
        let now = Instant::now();
        let rate = s.done_times.iter().filter(|t| now - **t <= Duration::from_secs(1)).count() as f64;
        let gaps = |a: &Arrivals| a.quantile(0.95).zip(a.quantile(1.0));
        let (camera_gaps, lidar_gaps) = (gaps(&s.camera_gaps), gaps(&s.lidar_gaps));
        let pipeline_p95 = {
            let mut x: Vec<f64> = s.timing.iter().map(|t| t.2).collect();
            x.sort_by(f64::total_cmp);
            (!x.is_empty()).then(|| crate::planning::quantile_sorted(&x, 0.95))
        };
        let stutter = Stutter::classify(rate, expected_hz, &[camera_gaps, lidar_gaps], pipeline_p95);
        let why = match stutter {
            Stutter::Input => {
                let (name, (p95, max)) = [("camera", camera_gaps), ("LiDAR", lidar_gaps)].into_iter().filter_map(|(n, g)| g.map(|g| (n, g))).max_by(|a, b| a.1 .0.total_cmp(&b.1 .0)).unwrap_or(("input", (0.0, 0.0)));
                format!(": the input arrives late or in bursts ({name} inter-arrival p95 {p95:.0} ms, max {max:.0} ms)")
            }
            Stutter::Planner => format!(": the planner is slow (pipeline p95 {:.0} ms for a {:.0} ms period)", pipeline_p95.unwrap_or(0.0), 1e3 / expected_hz),
            _ => String::new(),
        };
        let (lvl, msg) = if c.lifecycle != "active" {
            // Not planning on purpose (a lifecycle manager's choice), unless a transition failed.
            match c.lifecycle_failure {
                Some(why) => (DiagnosticStatus::ERROR, format!("{}: not planning; the last transition failed: {why}", c.lifecycle)),
                None => (DiagnosticStatus::WARN, format!("{}: not planning (lifecycle)", c.lifecycle)),
            }
        } else if let Some(f) = &s.fault {
            (DiagnosticStatus::ERROR, format!("braking: {f}"))
        } else if s.last_error.is_some() {
            (DiagnosticStatus::ERROR, format!("model failure: {}", s.last_error.as_deref().unwrap_or("")))
        } else if s.frames_done == 0 {
            (DiagnosticStatus::STALE, "no frame processed yet".to_string())
        } else if rate < 0.8 * expected_hz && stale.is_empty() {
            (DiagnosticStatus::WARN, format!("{rate:.0} Hz, below the expected {expected_hz:.0} Hz{why}"))
        } else {
            (DiagnosticStatus::OK, format!("{rate:.0} Hz"))
        };
        let inference = DiagnosticStatus {
            level: lvl,
            name: format!("{node}: inference"),
            message: msg,
            hardware_id: hw.into(),
            values: vec![
                kv("lifecycle_state", c.lifecycle.into()),
                kv("lifecycle_last_failure", c.lifecycle_failure.unwrap_or("").into()),
                kv("device", device.into()),
                kv("latency_ms", format!("{:.2}", s.last_latency_ms)),
                kv("rate_hz", format!("{rate:.1}")),
                kv("expected_rate_hz", format!("{expected_hz:.1}")),
                kv("frames_done", s.frames_done.to_string()),
                kv("stutter_cause", stutter.name().into()),
                kv("pipeline_ms_p95", pct(s.timing.iter().map(|t| t.2), 0.95)),
                kv("sensor_to_output_ms_p50", pct(s.timing.iter().map(|t| t.0), 0.5)),
                kv("sensor_to_output_ms_p95", pct(s.timing.iter().map(|t| t.0), 0.95)),
                kv("overhead_ms_p50", pct(s.timing.iter().map(|t| t.0 - t.2), 0.5)),
                kv("overhead_ms_p95", pct(s.timing.iter().map(|t| t.0 - t.2), 0.95)),
                kv("queue_wait_ms_p50", pct(s.timing.iter().map(|t| t.1), 0.5)),
                kv("queue_wait_ms_p95", pct(s.timing.iter().map(|t| t.1), 0.95)),
                kv("frames_failed", s.frames_failed.to_string()),
                kv("inference_panics", s.panics.to_string()),
                kv("plan_age_s", c.plan_age_s.map(|a| format!("{a:.3}")).unwrap_or_else(|| "never".into())),
                kv("plan_timeout_s", format!("{:.3}", c.plan_timeout_s)),
                kv("output_drops", s.output_drops.to_string()),
                kv("side_publish_ms_p50", pct(s.side_publish_ms.iter().copied(), 0.5)),
                kv("side_publish_ms_p95", pct(s.side_publish_ms.iter().copied(), 0.95)),
                kv("parameter_sets_accepted", c.params_accepted.to_string()),
                kv("parameter_sets_refused", c.params_refused.to_string()),
            ]
            .into_iter()
            .chain(s.brakes_by_fault.iter().map(|(k, n)| kv(&format!("brake_ticks_{k}"), n.to_string())))
            .collect(),
        };
        let malformed_total: u64 = s.malformed.values().sum();
        let mut values: Vec<KeyValue> = ages.into_iter().map(|(k, v)| KeyValue { key: k, value: v }).collect();
        values.push(kv("camera_msgs", s.camera_msgs.to_string()));
        values.push(kv("lidar_msgs", s.lidar_msgs.to_string()));
        values.push(kv("sync_drops", s.sync_drops.to_string()));
        values.push(kv("stale_frame_drops", s.stale_frame_drops.to_string()));
        for (name, a) in [("camera", &s.camera_gaps), ("lidar", &s.lidar_gaps)] {
            values.push(kv(&format!("{name}_interarrival_ms_p95"), pct(a.gaps_ms.iter().copied(), 0.95)));
            values.push(kv(&format!("{name}_interarrival_ms_max"), pct(a.gaps_ms.iter().copied(), 1.0)));
        }
        values.push(kv("malformed_total", malformed_total.to_string()));
        for (t, n) in &s.malformed {
            values.push(kv(&format!("malformed_{t}"), n.to_string()));
        }
        for (t, n) in &s.malformed_by_class {
            values.push(kv(&format!("malformed.{t}"), n.to_string()));
        }
        values.push(kv("failsafe_brake_ticks", s.failsafe_ticks.to_string()));
        let mounts = lock(&self.mounts).clone();
        if let Some((source, iso)) = mounts.lidar {
            values.push(kv("lidar_extrinsics_source", source.into()));
            values.push(kv("lidar_extrinsics", xyz_rpy(&iso)));
        }
        values.push(kv("camera_extrinsics_source", if mounts.camera.is_some() { "tf" } else { "none (the TF++ rig is assumed)" }.into()));
        if let Some(c) = mounts.camera {
            values.push(kv("camera_extrinsics", xyz_rpy(&c)));
            // The model knows only the camera it was trained with: a mount elsewhere changes what it sees.
            let off = (c.translation.vector - nalgebra::Vector3::from(TFPP_CAMERA_ROS)).norm();
            values.push(kv("camera_offset_from_trained_rig_m", format!("{off:.3}")));
        }
        let (lvl, msg) = if !stale.is_empty() {
            (DiagnosticStatus::ERROR, format!("stale or missing: {} (braking)", stale.join(", ")))
        } else if malformed_total > 0 {
            (DiagnosticStatus::WARN, format!("{malformed_total} malformed messages"))
        } else {
            (DiagnosticStatus::OK, "all inputs fresh".into())
        };
        let inputs = DiagnosticStatus { level: lvl, name: format!("{node}: inputs"), message: msg, hardware_id: hw.into(), values };
        let sv = s.last_speed_var.map(|v| format!("{v:.4}")).unwrap_or_else(|| "n/a".into());
        let uncertainty = DiagnosticStatus {
            level: if s.last_speed_var.is_none() { DiagnosticStatus::STALE } else if s.brake_active { DiagnosticStatus::WARN } else { DiagnosticStatus::OK },
            name: format!("{node}: uncertainty"),
            message: if s.brake_active { "safety brake active".into() } else { format!("speed variance {sv}") },
            hardware_id: hw.into(),
            values: vec![
                kv("speed_variance", sv),
                kv("lambda", lambda.map(|l| l.to_string()).unwrap_or_else(|| "disabled".into())),
                kv("brake_active", s.brake_active.to_string()),
                kv("brake_fired", s.brake_fired.to_string()),
            ],
        };
        vec![inference, inputs, uncertainty]
    }
}

/// What diagnostics need from outside the shared state.
pub struct DiagContext<'a> {
    pub node: &'a str,
    pub hw: &'a str,
    pub device: &'a str,
    pub expected_hz: f64,
    pub input_timeout_s: f64,
    pub plan_timeout_s: f64,
    pub lambda: Option<f64>,
    pub plan_age_s: Option<f64>,
    pub params_accepted: u64,
    pub params_refused: u64,
    /// The lifecycle state's label, and why the last transition failed (a configure on a bad weights file).
    pub lifecycle: &'a str,
    pub lifecycle_failure: Option<&'a str>,
}

/// Percentile of a window of values, as a string ("n/a" when empty).
fn pct(v: impl IntoIterator<Item = f64>, q: f64) -> String {
    let mut x: Vec<f64> = v.into_iter().collect();
    if x.is_empty() {
        return "n/a".into();
    }
    x.sort_by(f64::total_cmp);
    format!("{:.2}", crate::planning::quantile_sorted(&x, q))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stutter_is_put_on_the_input_or_the_planner() {
        let on_time = Some((52.0, 70.0));
        // At the expected rate nothing is to blame, whatever the gaps.
        assert_eq!(Stutter::classify(19.0, 20.0, &[Some((400.0, 900.0))], Some(90.0)), Stutter::None);
        // A publisher that sends in bursts with stalls (the rclpy harness that also subscribes): p95 or max.
        assert_eq!(Stutter::classify(6.0, 20.0, &[Some((310.0, 920.0)), on_time], Some(30.0)), Stutter::Input);
        assert_eq!(Stutter::classify(12.0, 20.0, &[on_time, Some((60.0, 400.0))], Some(30.0)), Stutter::Input);
        // Inputs on time, the pipeline over the 50 ms period: the planner.
        assert_eq!(Stutter::classify(12.0, 20.0, &[on_time, on_time], Some(80.0)), Stutter::Planner);
        // Neither (or nothing measured yet).
        assert_eq!(Stutter::classify(12.0, 20.0, &[on_time, on_time], Some(30.0)), Stutter::Unknown);
        assert_eq!(Stutter::classify(0.0, 20.0, &[None, None], None), Stutter::Unknown);
        // The gaps are the wall-clock distances between arrivals, the last 200.
        let mut a = Arrivals::default();
        let t0 = Instant::now();
        for k in 0..300u64 {
            a.note(t0 + Duration::from_millis(if k % 2 == 0 { 50 * k } else { 50 * k - 40 }));
        }
        assert_eq!(a.gaps_ms.len(), 200);
        assert!((a.quantile(1.0).unwrap() - 90.0).abs() < 1e-6 && (a.quantile(0.0).unwrap() - 10.0).abs() < 1e-6);
    }
}
