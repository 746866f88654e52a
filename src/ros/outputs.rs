//! What a frame publishes besides control (candidates, trajectory, speed variance, markers), from its own thread.
use super::msgs::*;
use super::state::{lock, Shared};
use crate::frames::{carla_xy_to_ros, yaw_carla_to_ros};
use crate::pipeline::FrameResult;
use crate::planning::{HORIZON, WAYPOINT_DT};
use ros2_client::dds::Publisher;
use std::sync::Mutex;

/// What one frame publishes besides control.
pub(super) struct FrameOut {
    pub(super) result: FrameResult,
    pub(super) header: Header,
    pub(super) lambda: Option<f64>,
    pub(super) lateral_arc_length: f64,
    pub(super) ddim_steps: i64,
}

/// Candidates, trajectory, speed variance and markers go out from their own thread, newest frame first: a slow
/// or stalled reliable subscriber on any of them blocks this thread, never inference or control.
pub(super) struct SideOutputs {
    pub(super) candidates: Publisher<TrajectoryCandidates>,
    pub(super) trajectory: Publisher<Path>,
    pub(super) speed_variance: Publisher<Float32>,
    pub(super) markers: Publisher<MarkerArray>,
    pub(super) slot: Mutex<(Option<FrameOut>, bool)>,
    pub(super) ready: std::sync::Condvar,
    pub(super) taps: Option<std::sync::Arc<super::recorder::Taps>>,
}

impl SideOutputs {
    /// Latest wins; returns whether an unpublished frame was replaced.
    pub(super) fn offer(&self, f: FrameOut) -> bool {
        let mut s = lock(&self.slot);
        let dropped = s.0.replace(f).is_some();
        self.ready.notify_one();
        dropped
    }

    pub(super) fn stop(&self) {
        lock(&self.slot).1 = true;
        self.ready.notify_all();
    }

    pub(super) fn run(&self, sh: &Shared) {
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

    pub(super) fn publish(&self, f: FrameOut) {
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
        let candidates = TrajectoryCandidates {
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
        };
        let sigma = Float32 { data: u.speed_var as f32 };
        if let Some(t) = &self.taps {
            t.out("candidates", &candidates);
            t.out("speed_variance", &sigma);
        }
        let _ = self.candidates.publish(candidates);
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
        let _ = self.speed_variance.publish(sigma);
        let _ = self.markers.publish(candidate_markers(header, &r.candidates, &p.speeds, p.selected, &p.chosen));
    }
}

/// Speed → colour, blue (0 m/s) to red (≥ 10 m/s).
pub(super) fn speed_color(v: f64) -> ColorRGBA {
    let t = (v / 10.0).clamp(0.0, 1.0) as f32;
    ColorRGBA { r: t, g: 0.2, b: 1.0 - t, a: 0.5 }
}

/// One line strip per candidate coloured by its speed, the followed trajectory wide and green on top.
/// A leading DELETEALL clears the previous frame's set (N may change at run time).
pub(super) fn candidate_markers(header: &Header, cands: &[crate::planning::Trajectory], speeds: &[f64], selected: Option<usize>, chosen: &crate::planning::Trajectory) -> MarkerArray {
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
