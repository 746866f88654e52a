//! Node state shared by the subscription tasks, the inference thread, the control loop and diagnostics:
//! latest inputs with their arrival times, the camera/LiDAR approximate-time pairing, the latest-wins frame slot,
//! and the counters diagnostics report. Every age is on a monotonic clock: a ROS clock (sim time) can stop or jump
//! back, so under `use_sim_time` the `/clock` stream is itself an input that must stay fresh and move forward.
use super::msgs::*;
use super::params::NodeParams;
use super::safety::InferenceActivity;
use super::tf::TfBuffer;
use crate::frames::XyRos;
use crate::planning::{route_target, RoadOption};
use crate::preprocess::{CloudView, Encoding, ImageView, PointField as PF, Pose2, PreprocessError};
use std::collections::{BTreeMap, VecDeque};
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

/// Arrival time: monotonic seconds since the node started.
pub type Arrival = f64;

/// Latest guidance inputs and when they arrived.
#[derive(Debug, Default)]
pub struct Inputs {
    pub camera_at: Option<Arrival>,
    pub lidar_at: Option<Arrival>,
    pub speed: Option<(f64, Arrival)>,
    /// TF++'s driving command: latched like the route (kept until replaced, across clock faults too), since it
    /// changes only where the route turns.
    pub command: Option<(RoadOption, Arrival)>,
    /// Target point already in the vehicle frame (REP-103).
    pub target_vehicle: Option<(XyRos, Arrival)>,
    /// Target point in the world frame (map/odom), needs odometry.
    pub target_world: Option<([f64; 2], Arrival)>,
    pub route: VecDeque<[f64; 2]>,
    pub route_at: Option<Arrival>,
    pub pose: Option<(Pose2, Arrival)>,
    /// Where `pose` comes from: odometry when it has arrived, else TF (a world frame → a vehicle frame).
    pub pose_source: Option<&'static str>,
    /// Under `use_sim_time`: the newest /clock value and when it arrived.
    pub clock: Option<(Time, Arrival)>,
    /// Inputs that arrived before this are stale: set when /clock jumps back or cannot be decoded, so that nothing
    /// stamped on the old timeline drives the car.
    pub valid_since: Arrival,
    camera_q: VecDeque<(Image, Arrival)>,
    lidar_q: VecDeque<(PointCloud2, Arrival)>,
}

impl Inputs {
    pub fn queued(&self) -> (usize, usize) {
        (self.camera_q.len(), self.lidar_q.len())
    }
}

/// A paired camera/LiDAR frame and when its later half arrived.
pub struct PairedFrame {
    pub image: Image,
    pub cloud: PointCloud2,
    pub ready_at: Arrival,
    /// When the inference thread took it.
    pub taken_at: Arrival,
}

#[derive(Debug, Default)]
pub struct Stats {
    pub camera_msgs: u64,
    pub lidar_msgs: u64,
    /// Sensor messages that never found a partner within the slop.
    pub sync_drops: u64,
    /// Paired frames replaced in the slot before inference took them (latest wins).
    pub stale_frame_drops: u64,
    /// Malformed messages by topic, and by `topic.class`.
    pub malformed: BTreeMap<String, u64>,
    pub malformed_by_class: BTreeMap<String, u64>,
    pub frames_done: u64,
    pub frames_failed: u64,
    pub last_error: Option<String>,
    pub last_latency_ms: f64,
    pub done_times: VecDeque<Instant>,
    pub last_speed_var: Option<f64>,
    pub brake_active: bool,
    pub brake_fired: u64,
    pub failsafe_ticks: u64,
    /// Control-loop brakes by fault kind, and the current fault (None while driving).
    pub brakes_by_fault: BTreeMap<&'static str, u64>,
    pub fault: Option<String>,
    /// Outputs dropped because their publisher was still busy with the previous frame (latest wins).
    pub output_drops: u64,
    /// Last 200 publishes of the non-control outputs, ms (a slow subscriber shows here, not in control).
    pub side_publish_ms: VecDeque<f64>,
    pub panics: u64,
    /// Last 200 frames: (sensor-in → candidates-out, of which waiting for the inference thread, pipeline) in ms.
    pub timing: VecDeque<(f64, f64, f64)>,
    /// The last 200 gaps between well-formed camera and LiDAR messages as they arrived (wall clock, ms): a
    /// publisher that falls behind or sends in bursts shows here.
    pub camera_gaps: Arrivals,
    pub lidar_gaps: Arrivals,
    last_log: BTreeMap<String, Instant>,
}

/// Inter-arrival times of one input, by the wall clock.
#[derive(Debug, Default)]
pub struct Arrivals {
    last: Option<Instant>,
    pub gaps_ms: VecDeque<f64>,
}

impl Arrivals {
    pub(super) fn note(&mut self, now: Instant) {
        if let Some(t) = self.last.replace(now) {
            self.gaps_ms.push_back((now - t).as_secs_f64() * 1e3);
            if self.gaps_ms.len() > 200 {
                self.gaps_ms.pop_front();
            }
        }
    }

    pub(super) fn quantile(&self, q: f64) -> Option<f64> {
        let mut x: Vec<f64> = self.gaps_ms.iter().copied().collect();
        x.sort_by(f64::total_cmp);
        (!x.is_empty()).then(|| crate::planning::quantile_sorted(&x, q))
    }
}

pub struct Shared {
    pub inputs: Mutex<Inputs>,
    pub stats: Mutex<Stats>,
    slot: Mutex<(Option<PairedFrame>, bool)>,
    ready: Condvar,
    slop: f64,
    queue: usize,
    vehicle_frames: Vec<String>,
    world_frames: Vec<String>,
    route_min: f64,
    route_max: f64,
    caps: Caps,
    sim_time: bool,
    activity: Mutex<InferenceActivity>,
    clock: std::sync::OnceLock<Box<dyn Fn() -> f64 + Send + Sync>>,
    epoch: Instant,
    tf: Mutex<TfBuffer>,
    lidar_frame: String,
    camera_frame: String,
    lidar_param: nalgebra::Isometry3<f64>,
    pub(super) mounts: Mutex<Mounts>,
    /// The model reads the driving command: without one it must not drive.
    needs_command: std::sync::atomic::AtomicBool,
}

/// Where the sensors' mounts came from, for the diagnostics.
#[derive(Debug, Default, Clone)]
pub(super) struct Mounts {
    pub(super) lidar: Option<(&'static str, nalgebra::Isometry3<f64>)>,
    pub(super) camera: Option<nalgebra::Isometry3<f64>>,
}

/// Per-topic size limits (parameters `limits.*`).
#[derive(Debug, Clone, Copy)]
struct Caps {
    camera_pixels: u64,
    lidar_points: u64,
    route_points: usize,
}

/// |v| above this (m/s) is no road vehicle's speed.
pub const MAX_SPEED_MPS: f64 = 100.0;
/// Target points farther than this (m) are refused: TF++'s target is the next route point, tens of metres away.
pub const MAX_TARGET_DISTANCE_M: f64 = 10_000.0;

fn stamp(h: &Header) -> f64 {
    h.stamp.as_secs_f64()
}

/// Lock, ignoring poison: a panic elsewhere must not take the control path down with it.
pub fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// PointCloud2 field descriptions in the preprocessor's terms.
pub fn fields(msg: &PointCloud2) -> Vec<PF> {
    msg.fields.iter().map(|f| PF { name: f.name.clone(), offset: f.offset, datatype: f.datatype, count: f.count }).collect()
}

/// The message as the preprocessor's borrowed view, for `f`.
pub fn fields_view<R>(m: &PointCloud2, f: impl FnOnce(CloudView) -> R) -> R {
    let fl = fields(m);
    f(cloud_view(m, &fl))
}

/// A PointCloud2 as the preprocessing reads it, with its fields converted by [`fields`].
pub fn cloud_view<'a>(m: &'a PointCloud2, fields: &'a [PF]) -> CloudView<'a> {
    CloudView { width: m.width, height: m.height, point_step: m.point_step, row_step: m.row_step, fields, is_bigendian: m.is_bigendian, data: &m.data }
}

/// A stamp whose nanoseconds are not below one second is not a time.
fn stamp_check(h: &Header) -> Result<(), (&'static str, String)> {
    if h.stamp.nanosec >= 1_000_000_000 {
        return Err(("bad_stamp", format!("stamp nanosec {} ≥ 1e9", h.stamp.nanosec)));
    }
    Ok(())
}

impl Shared {
    pub fn new(p: &NodeParams) -> Self {
        Self {
            inputs: Mutex::default(),
            stats: Mutex::default(),
            slot: Mutex::new((None, false)),
            ready: Condvar::new(),
            slop: p.sync_slop_s,
            queue: p.sync_queue_size as usize,
            vehicle_frames: p.vehicle_frames.clone(),
            world_frames: p.world_frames.clone(),
            route_min: p.route_min_distance,
            route_max: p.route_max_distance,
            caps: Caps { camera_pixels: p.camera_max_pixels.max(0) as u64, lidar_points: p.lidar_max_points.max(0) as u64, route_points: p.route_max_points.max(0) as usize },
            sim_time: p.use_sim_time,
            activity: Mutex::default(),
            clock: std::sync::OnceLock::new(),
            epoch: Instant::now(),
            tf: Mutex::default(),
            lidar_frame: p.lidar_frame.trim_start_matches('/').to_string(),
            camera_frame: p.camera_frame.trim_start_matches('/').to_string(),
            lidar_param: {
                let e = &p.lidar_extrinsics;
                let iso = crate::preprocess::lidar::Extrinsics { translation: [e[0], e[1], e[2]], rpy: [e[3], e[4], e[5]] }.isometry();
                nalgebra::Isometry3::from_parts(nalgebra::Translation3::from(iso.translation.vector.cast::<f64>()), iso.rotation.cast::<f64>())
            },
            mounts: Mutex::default(),
            needs_command: std::sync::atomic::AtomicBool::new(false),
        }
    }

    /// Make the driving command a required input (a model with `use_discrete_command`).
    pub fn requiring_command(self, on: bool) -> Self {
        self.set_requiring_command(on);
        self
    }

    /// The same for a model loaded later (a lifecycle configure).
    pub fn set_requiring_command(&self, on: bool) {
        self.needs_command.store(on, std::sync::atomic::Ordering::Relaxed);
    }

    pub(super) fn needs_command(&self) -> bool {
        self.needs_command.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// `~/command`: a CARLA road-option code; any other value is malformed and changes nothing.
    pub fn on_command(&self, m: Int8) {
        let Some(c) = RoadOption::from_code(m.data as i64) else {
            return self.malformed("command", "unknown_code", &format!("{} is no CARLA road option (-1, 1..6)", m.data));
        };
        let now = self.now();
        lock(&self.inputs).command = Some((c, now));
    }

    /// `/tf` and `/tf_static`: a transform that cannot be one is malformed; the rest of its message is kept.
    pub fn on_tf(&self, m: TFMessage) {
        let errors = lock(&self.tf).update(&m);
        for e in errors {
            self.malformed("tf", "bad_transform", &e.to_string());
        }
        // World → ego from TF for a graph without odometry (carla-ros-bridge publishes map → ego_vehicle on /tf).
        if lock(&self.inputs).pose_source == Some("odometry") {
            return;
        }
        let moved = m.transforms.iter().any(|t| self.vehicle_frames.iter().any(|v| v.trim_start_matches('/') == t.child_frame_id.trim_start_matches('/')));
        if !moved {
            return;
        }
        let found = {
            let tf = lock(&self.tf);
            self.world_frames.iter().find_map(|w| tf.lookup_any(&self.vehicle_frames, w).map(|(_, world_in_vehicle)| world_in_vehicle.inverse()))
        };
        if let Some(ego_in_world) = found {
            let t = ego_in_world.translation.vector;
            let (_, _, yaw) = ego_in_world.rotation.euler_angles();
            let now = self.now();
            let mut i = lock(&self.inputs);
            i.pose = Some((Pose2 { x: t.x, y: t.y, yaw }, now));
            i.pose_source = Some("tf");
        }
    }

    /// A sensor message's frame must be the configured one or a frame TF places in a vehicle frame.
    fn frame_check(&self, frame_id: &str, configured: &str, what: &str) -> Result<(), (&'static str, String)> {
        let f = frame_id.trim_start_matches('/');
        if f == configured || lock(&self.tf).lookup_any(&self.vehicle_frames, f).is_some() {
            return Ok(());
        }
        Err(("frame_id", format!("{what} frame `{frame_id}` is neither {what}.frame_id (`{configured}`) nor placed by /tf in a vehicle frame {:?}", self.vehicle_frames)))
    }

    /// The LiDAR's mount in `base_link` for a cloud in `frame_id`: TF's when TF places the frame in a vehicle frame,
    /// else `lidar.extrinsics`. Also the camera's from TF, for the diagnostics.
    pub fn lidar_mount(&self, frame_id: &str, camera_frame_id: &str) -> nalgebra::Isometry3<f32> {
        let tf = lock(&self.tf);
        let (source, iso) = match tf.lookup_any(&self.vehicle_frames, frame_id) {
            Some((_, iso)) => ("tf", iso),
            None => ("parameter", self.lidar_param),
        };
        let camera = tf.lookup_any(&self.vehicle_frames, camera_frame_id).map(|(_, iso)| iso);
        drop(tf);
        *lock(&self.mounts) = Mounts { lidar: Some((source, iso)), camera };
        nalgebra::Isometry3::from_parts(nalgebra::Translation3::from(iso.translation.vector.cast::<f32>()), iso.rotation.cast::<f32>())
    }

    /// Replace the monotonic clock (seconds); for tests that drive time by hand.
    pub fn set_clock(&self, f: Box<dyn Fn() -> f64 + Send + Sync>) {
        let _ = self.clock.set(f);
    }

    pub fn now(&self) -> Arrival {
        match self.clock.get() {
            Some(f) => f(),
            None => self.epoch.elapsed().as_secs_f64(),
        }
    }

    /// Count a malformed message under its topic and class; log it at most once per second per topic.
    pub fn malformed(&self, topic: &str, class: &str, why: &str) {
        let mut s = lock(&self.stats);
        *s.malformed_by_class.entry(format!("{topic}.{class}")).or_default() += 1;
        let n = {
            let c = s.malformed.entry(topic.to_string()).or_default();
            *c += 1;
            *c
        };
        let now = Instant::now();
        let due = s.last_log.get(topic).is_none_or(|t| now - *t >= Duration::from_secs(1));
        if due {
            s.last_log.insert(topic.to_string(), now);
            log::warn!("malformed {topic} message ({n} so far): {why}");
        }
    }

    /// The checks every camera message passes before it is queued: the size cap, then the preprocessor's own.
    pub fn check_camera(&self, m: &Image) -> Result<(), (&'static str, String)> {
        let pixels = m.width as u64 * m.height as u64;
        if pixels > self.caps.camera_pixels {
            return Err(("over_cap", format!("{}x{} image exceeds limits.camera_max_pixels={}", m.width, m.height, self.caps.camera_pixels)));
        }
        let encoding: Encoding = m.encoding.parse().map_err(|e: PreprocessError| (e.class(), e.to_string()))?;
        if m.is_bigendian > 1 {
            return Err(("bad_flag", format!("is_bigendian={} is not 0 or 1", m.is_bigendian)));
        }
        ImageView { width: m.width, height: m.height, step: m.step, encoding, data: &m.data }.validate().map_err(|e| (e.class(), e.to_string()))?;
        stamp_check(&m.header)?;
        self.frame_check(&m.header.frame_id, &self.camera_frame, "camera")
    }

    pub fn check_lidar(&self, m: &PointCloud2) -> Result<(), (&'static str, String)> {
        let points = m.width as u64 * m.height as u64;
        if points > self.caps.lidar_points {
            return Err(("over_cap", format!("{points} points exceed limits.lidar_max_points={}", self.caps.lidar_points)));
        }
        if m.point_step == 0 {
            return Err(("zero_point_step", "point_step is 0".into()));
        }
        fields_view(m, |view| view.validate()).map_err(|e| (e.class(), e.to_string()))?;
        stamp_check(&m.header)?;
        self.frame_check(&m.header.frame_id, &self.lidar_frame, "lidar")
    }

    pub fn on_camera(&self, m: Image) {
        if let Err((class, why)) = self.check_camera(&m) {
            return self.malformed("camera", class, &why);
        }
        {
            let mut s = lock(&self.stats);
            s.camera_msgs += 1;
            s.camera_gaps.note(Instant::now());
        }
        let now = self.now();
        let mut i = lock(&self.inputs);
        i.camera_at = Some(now);
        i.camera_q.push_back((m, now));
        self.try_pair(&mut i);
    }

    pub fn on_lidar(&self, m: PointCloud2) {
        if let Err((class, why)) = self.check_lidar(&m) {
            return self.malformed("lidar", class, &why);
        }
        {
            let mut s = lock(&self.stats);
            s.lidar_msgs += 1;
            s.lidar_gaps.note(Instant::now());
        }
        let now = self.now();
        let mut i = lock(&self.inputs);
        i.lidar_at = Some(now);
        i.lidar_q.push_back((m, now));
        self.try_pair(&mut i);
    }

    /// Under `use_sim_time`: a /clock that goes backwards restarts the timeline, so everything received before
    /// it is stale until it arrives again.
    pub fn on_clock(&self, m: Clock) {
        let now = self.now();
        let mut i = lock(&self.inputs);
        if let Some((last, _)) = i.clock {
            if m.clock < last {
                i.valid_since = now;
                i.clock = Some((m.clock, now));
                drop(i);
                return self.malformed("clock", "backwards", &format!("/clock went back from {:.3} s to {:.3} s", last.as_secs_f64(), m.clock.as_secs_f64()));
            }
        }
        i.clock = Some((m.clock, now));
    }

    /// A message on any topic that could not be decoded. On /clock it also invalidates the inputs so far: the
    /// node no longer knows what time it is.
    pub fn undecodable(&self, topic: &str, why: &str) {
        if topic == "clock" {
            let now = self.now();
            lock(&self.inputs).valid_since = now;
        }
        self.malformed(topic, "undecodable", why);
    }

    /// Approximate-time pairing: the camera/LiDAR pair with the smallest stamp difference within `slop`;
    /// everything older than the pair is dropped (and counted), and queues are bounded.
    fn try_pair(&self, i: &mut Inputs) {
        let mut best: Option<(usize, usize, f64)> = None;
        for (a, (c, _)) in i.camera_q.iter().enumerate() {
            for (b, (l, _)) in i.lidar_q.iter().enumerate() {
                let d = (stamp(&c.header) - stamp(&l.header)).abs();
                if d <= self.slop && best.is_none_or(|(_, _, bd)| d < bd || (d == bd)) {
                    best = Some((a, b, d));
                }
            }
        }
        let mut drops = 0;
        if let Some((a, b, _)) = best {
            // The pair's data is `ready_at` old when planning starts: the arrival of its later half.
            drops += a + b;
            i.camera_q.drain(..a);
            i.lidar_q.drain(..b);
            let (image, tc) = i.camera_q.pop_front().unwrap();
            let (cloud, tl) = i.lidar_q.pop_front().unwrap();
            self.put_frame(PairedFrame { image, cloud, ready_at: tc.max(tl), taken_at: f64::NAN });
        }
        while i.camera_q.len() > self.queue {
            i.camera_q.pop_front();
            drops += 1;
        }
        while i.lidar_q.len() > self.queue {
            i.lidar_q.pop_front();
            drops += 1;
        }
        if drops > 0 {
            lock(&self.stats).sync_drops += drops as u64;
        }
    }

    /// Latest wins: a frame not yet taken is replaced.
    fn put_frame(&self, f: PairedFrame) {
        let mut s = lock(&self.slot);
        if s.0.is_some() {
            lock(&self.stats).stale_frame_drops += 1;
        }
        s.0 = Some(f);
        self.ready.notify_one();
    }

    /// Block until a frame is ready; `None` after shutdown.
    pub fn wait_frame(&self) -> Option<PairedFrame> {
        let mut s = lock(&self.slot);
        loop {
            if s.1 {
                return None;
            }
            if let Some(mut f) = s.0.take() {
                f.taken_at = self.now();
                return Some(f);
            }
            s = self.ready.wait(s).unwrap();
        }
    }

    /// The inference thread enters (true) or leaves (false) a frame.
    pub fn set_busy(&self, busy: bool) {
        let now = self.now();
        lock(&self.activity).busy_since = busy.then_some(now);
    }

    pub fn set_inference_exited(&self) {
        let mut a = lock(&self.activity);
        a.exited = true;
        a.busy_since = None;
    }

    /// Inputs (and plans on inputs) from before this are stale.
    pub fn valid_since(&self) -> Arrival {
        lock(&self.inputs).valid_since
    }

    pub fn activity(&self) -> InferenceActivity {
        *lock(&self.activity)
    }

    /// End the inference thread's wait: `wait_frame` answers `None` until [`Shared::start_inference`].
    pub fn shutdown(&self) {
        lock(&self.slot).1 = true;
        self.ready.notify_all();
    }

    /// Open the frame slot to a new inference thread (a lifecycle configure after a cleanup).
    pub fn start_inference(&self) {
        *lock(&self.slot) = (None, false);
        *lock(&self.activity) = InferenceActivity::default();
    }

    pub fn on_target(&self, m: PointStamped) {
        let (x, y) = (m.point.x, m.point.y);
        if !(x.is_finite() && y.is_finite() && m.point.z.is_finite()) {
            return self.malformed("target_point", "non_finite", "non-finite coordinates");
        }
        let f = m.header.frame_id.trim_start_matches('/');
        let now = self.now();
        let mut i = lock(&self.inputs);
        if self.vehicle_frames.iter().any(|v| v == f) && x.hypot(y) > MAX_TARGET_DISTANCE_M {
            drop(i);
            return self.malformed("target_point", "out_of_range", &format!("target ({x:.1}, {y:.1}) is more than {MAX_TARGET_DISTANCE_M} m away"));
        }
        if self.vehicle_frames.iter().any(|v| v == f) {
            i.target_vehicle = Some((XyRos { x: x as f32, y: y as f32 }, now));
        } else if self.world_frames.iter().any(|v| v == f) {
            i.target_world = Some(([x, y], now));
        } else {
            drop(i);
            self.malformed("target_point", "unknown_frame", &format!("frame `{f}` is neither a vehicle frame {:?} nor a world frame {:?}", self.vehicle_frames, self.world_frames));
        }
    }

    pub fn on_route(&self, m: Path) {
        let f = m.header.frame_id.trim_start_matches('/');
        if !self.world_frames.iter().any(|v| v == f) {
            return self.malformed("route", "unknown_frame", &format!("frame `{f}` is not a world frame {:?}", self.world_frames));
        }
        if m.poses.is_empty() {
            return self.malformed("route", "empty", "empty route");
        }
        if m.poses.len() > self.caps.route_points {
            return self.malformed("route", "over_cap", &format!("{} route points exceed limits.route_max_points={}", m.poses.len(), self.caps.route_points));
        }
        let pts: VecDeque<[f64; 2]> = m.poses.iter().map(|p| [p.pose.position.x, p.pose.position.y]).collect();
        if pts.iter().any(|p| !(p[0].is_finite() && p[1].is_finite())) {
            return self.malformed("route", "non_finite", "non-finite route point");
        }
        let mut i = lock(&self.inputs);
        i.route = pts;
        i.route_at = Some(self.now());
    }

    pub fn on_speed(&self, m: Float32) {
        if !m.data.is_finite() {
            return self.malformed("speed", "non_finite", "non-finite speed");
        }
        if (m.data as f64).abs() > MAX_SPEED_MPS {
            return self.malformed("speed", "out_of_range", &format!("speed {} m/s is beyond ±{MAX_SPEED_MPS}", m.data));
        }
        let now = self.now();
        lock(&self.inputs).speed = Some((m.data as f64, now));
    }

    pub fn on_odometry(&self, m: Odometry) {
        let p = &m.pose.pose;
        let v = m.twist.twist.linear.x;
        if ![p.position.x, p.position.y, v, p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w].iter().all(|x| x.is_finite()) {
            return self.malformed("odometry", "non_finite", "non-finite pose or twist");
        }
        let q = &p.orientation;
        let norm = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
        if (norm - 1.0).abs() > 0.01 {
            return self.malformed("odometry", "bad_quaternion", &format!("orientation has norm {norm:.3}, not 1"));
        }
        if v.abs() > MAX_SPEED_MPS {
            return self.malformed("odometry", "out_of_range", &format!("speed {v} m/s is beyond ±{MAX_SPEED_MPS}"));
        }
        let now = self.now();
        let mut i = lock(&self.inputs);
        i.pose = Some((Pose2 { x: p.position.x, y: p.position.y, yaw: p.orientation.yaw() }, now));
        i.pose_source = Some("odometry");
        i.speed = Some((v, now));
    }

    /// The target point in the vehicle frame, the speed, and the pose, for planning now.
    /// Target point (REP-103 vehicle frame), speed, pose, and the driving command: LANEFOLLOW for a model that does
    /// not read it, `None` while a model that does has none.
    pub fn guidance(&self) -> (Option<XyRos>, Option<f64>, Option<Pose2>, Option<RoadOption>) {
        let mut i = lock(&self.inputs);
        let pose = i.pose.map(|p| p.0);
        let to_vehicle = |w: [f64; 2], p: Pose2| {
            let (dx, dy) = (w[0] - p.x, w[1] - p.y);
            let (s, c) = p.yaw.sin_cos();
            XyRos { x: (c * dx + s * dy) as f32, y: (-s * dx + c * dy) as f32 }
        };
        let newest_direct = match (i.target_vehicle, i.target_world) {
            (Some((v, tv)), Some((_, tw))) if tv >= tw => Some(v),
            (_, Some((w, _))) => pose.map(|p| to_vehicle(w, p)),
            (Some((v, _)), None) => Some(v),
            (None, None) => None,
        };
        let target = newest_direct.or_else(|| {
            let p = pose?;
            let w = route_target(&mut i.route, |w| *w, [p.x, p.y], self.route_min, self.route_max)?;
            Some(to_vehicle(w, p))
        });
        let command = if self.needs_command() { i.command.map(|c| c.0) } else { Some(RoadOption::LaneFollow) };
        (target, i.speed.map(|s| s.0), pose, command)
    }

    /// Names of required inputs that are missing, older than `timeout` seconds, or from before a clock fault.
    pub fn stale_inputs(&self, timeout: f64) -> Vec<&'static str> {
        let now = self.now();
        let i = lock(&self.inputs);
        // `!(age <= timeout)`, so that a NaN age is stale too.
        let old = |t: Option<Arrival>| t.is_none_or(|t| t < i.valid_since || !(now - t <= timeout));
        let mut v = vec![];
        if self.sim_time && old(i.clock.map(|c| c.1)) {
            v.push("clock");
        }
        if old(i.camera_at) {
            v.push("camera");
        }
        if old(i.lidar_at) {
            v.push("lidar");
        }
        if old(i.speed.map(|s| s.1)) {
            v.push("speed");
        }
        // Guidance: a fresh target point, or a (latched) route with fresh odometry.
        let tp_fresh = !old(i.target_vehicle.map(|t| t.1)) || (!old(i.target_world.map(|t| t.1)) && !old(i.pose.map(|p| p.1)));
        let route_ok = !i.route.is_empty() && !old(i.pose.map(|p| p.1));
        if !tp_fresh && !route_ok {
            v.push("target_point");
        }
        if self.needs_command() && i.command.is_none() {
            v.push("command");
        }
        v
    }

    /// `timing`: (sensor-in → out, waiting, pipeline) in ms.
    pub fn frame_done(&self, ms: f64, speed_var: f64, brake: bool, timing: (f64, f64, f64)) {
        let mut s = lock(&self.stats);
        s.timing.push_back(timing);
        if s.timing.len() > 200 {
            s.timing.pop_front();
        }
        s.frames_done += 1;
        s.last_latency_ms = ms;
        let now = Instant::now();
        s.done_times.push_back(now);
        while s.done_times.front().is_some_and(|t| now - *t > Duration::from_secs(2)) {
            s.done_times.pop_front();
        }
        s.last_speed_var = Some(speed_var);
        if brake && !s.brake_active {
            s.brake_fired += 1;
        }
        s.brake_active = brake;
        s.last_error = None;
    }

    pub fn frame_failed(&self, e: String) {
        let mut s = lock(&self.stats);
        s.frames_failed += 1;
        let now = Instant::now();
        let due = s.last_log.get("__frame").is_none_or(|t| now - *t >= Duration::from_secs(1));
        if due {
            s.last_log.insert("__frame".into(), now);
            log::error!("frame failed ({} so far): {e}", s.frames_failed);
        }
        s.last_error = Some(e);
    }

}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::diagnostics::DiagContext;

    fn img(t: f64) -> Image {
        Image { header: Header { stamp: Time::from_secs_f64(t), frame_id: "ego_vehicle/rgb_front".into() }, height: 1, width: 1, encoding: "rgb8".into(), step: 3, data: vec![1, 2, 3], ..Default::default() }
    }

    fn cloud(t: f64) -> PointCloud2 {
        let fields = ["x", "y", "z"].iter().enumerate().map(|(i, n)| PointField { name: n.to_string(), offset: 4 * i as u32, datatype: 7, count: 1 }).collect();
        PointCloud2 { header: Header { stamp: Time::from_secs_f64(t), frame_id: "ego_vehicle/lidar".into() }, height: 1, width: 1, fields, point_step: 12, row_step: 12, data: vec![0; 12], ..Default::default() }
    }

    fn mount(parent: &str, child: &str, xyz: [f64; 3], rpy: [f64; 3]) -> TransformStamped {
        let q = nalgebra::UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]);
        TransformStamped {
            header: Header { frame_id: parent.into(), ..Default::default() },
            child_frame_id: child.into(),
            transform: Transform { translation: Vector3 { x: xyz[0], y: xyz[1], z: xyz[2] }, rotation: Quaternion { x: q.i, y: q.j, z: q.k, w: q.w } },
        }
    }

    #[test]
    fn a_lidar_mount_on_tf_gives_the_bev_of_the_same_mount_by_parameter() {
        use crate::preprocess::{LidarConfig, LidarPreprocessor};
        // An asymmetric mount: forward, to the right, yawed and rolled a little.
        let (xyz, rpy) = ([0.7, -0.4, 2.1], [0.03, 0.0, 0.2]);
        let by_tf = Shared::new(&NodeParams::default());
        by_tf.on_tf(TFMessage { transforms: vec![mount("ego_vehicle", "ego_vehicle/lidar", xyz, rpy)] });
        let by_param = Shared::new(&NodeParams { lidar_extrinsics: [xyz, rpy].concat(), ..Default::default() });
        let default = Shared::new(&NodeParams::default());
        // A cloud with structure in every direction: a ring of poles and a wall.
        let pts: Vec<[f32; 3]> = (0..720)
            .flat_map(|i| {
                let a = i as f32 * std::f32::consts::PI / 360.0;
                let r = 6.0 + 10.0 * ((i / 45) % 2) as f32;
                (0..8).map(move |k| [r * a.cos(), r * a.sin(), -2.0 + 0.4 * k as f32])
            })
            .chain((0..400).map(|i| [12.0, -8.0 + 0.04 * i as f32, -1.0]))
            .collect();
        let data: Vec<u8> = pts.iter().flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())).collect();
        let fields = crate::preprocess::lidar::xyz_f32_fields();
        let view = CloudView::unorganized(&fields, 12, &data);
        let bev = |sh: &Shared| {
            let mut pre = LidarPreprocessor::new(LidarConfig::default());
            pre.set_sensor_to_base(sh.lidar_mount("ego_vehicle/lidar", "ego_vehicle/rgb_front"));
            pre.process(&view, None).unwrap().0.to_vec()
        };
        let (a, b, c) = (bev(&by_tf), bev(&by_param), bev(&default));
        let diff = |x: &[f32], y: &[f32]| x.iter().zip(y).filter(|(p, q)| p != q).count();
        assert_eq!(diff(&a, &b), 0, "TF and parameter mounts bin the points alike");
        assert!(diff(&a, &c) > 100, "the default mount bins them elsewhere: {} pixels differ", diff(&a, &c));
        assert_eq!(lock(&by_tf.mounts).lidar.map(|m| m.0), Some("tf"));
        assert_eq!(lock(&by_param.mounts).lidar.map(|m| m.0), Some("parameter"));
        // A cloud in a frame that is neither lidar.frame_id nor placed by TF is malformed; once TF places it, it is not.
        let mut odd = cloud(1.0);
        odd.header.frame_id = "velodyne".into();
        by_tf.on_lidar(odd.clone());
        assert_eq!(lock(&by_tf.stats).malformed_by_class.get("lidar.frame_id"), Some(&1));
        by_tf.on_tf(TFMessage { transforms: vec![mount("base_link", "velodyne", [0.0, 0.0, 1.8], [0.0; 3])] });
        by_tf.on_lidar(odd);
        assert_eq!(lock(&by_tf.stats).lidar_msgs, 1);
        // World → ego from TF while no odometry has come: map → ego_vehicle at (100, 50), facing +y.
        by_tf.on_tf(TFMessage { transforms: vec![mount("map", "ego_vehicle", [100.0, 50.0, 0.0], [0.0, 0.0, std::f64::consts::FRAC_PI_2])] });
        let (pose, source) = { let i = lock(&by_tf.inputs); (i.pose.unwrap().0, i.pose_source) };
        assert_eq!(source, Some("tf"));
        assert!((pose.x - 100.0).abs() < 1e-9 && (pose.y - 50.0).abs() < 1e-9 && (pose.yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-9, "{pose:?}");
        // A world-frame target 10 m further along +y is 10 m straight ahead.
        lock(&by_tf.inputs).target_world = Some(([100.0, 60.0], by_tf.now()));
        let (tp, ..) = by_tf.guidance();
        let tp = tp.unwrap();
        assert!((tp.x - 10.0).abs() < 1e-4 && tp.y.abs() < 1e-4, "{tp:?}");
        // A transform that cannot be one is malformed too, and changes nothing.
        let mut bad = mount("ego_vehicle", "ego_vehicle/lidar", [0.0; 3], [0.0; 3]);
        bad.transform.rotation.w = 3.0;
        by_tf.on_tf(TFMessage { transforms: vec![bad] });
        assert_eq!(lock(&by_tf.stats).malformed_by_class.get("tf.bad_transform"), Some(&1));
        assert_eq!(bev(&by_tf), a);
    }

    #[test]
    fn approximate_time_pairing_latest_wins_and_malformed_counting() {
        let p = NodeParams { sync_slop_s: 0.02, sync_queue_size: 3, ..Default::default() };
        let sh = Shared::new(&p);
        sh.on_camera(img(1.00));
        sh.on_lidar(cloud(1.05)); // 50 ms apart: no pair
        assert!(sh.slot.lock().unwrap().0.is_none());
        sh.on_camera(img(1.06)); // pairs with lidar 1.05; camera 1.00 dropped
        let f = sh.slot.lock().unwrap().0.take().unwrap();
        assert_eq!((f.image.header.stamp.as_secs_f64(), f.cloud.header.stamp.as_secs_f64()), (1.06, 1.05));
        assert_eq!(sh.stats.lock().unwrap().sync_drops, 1);
        // Two pairs before inference takes one: the newer wins, the older is counted.
        sh.on_camera(img(2.0));
        sh.on_lidar(cloud(2.0));
        sh.on_camera(img(2.1));
        sh.on_lidar(cloud(2.1));
        assert_eq!(sh.stats.lock().unwrap().stale_frame_drops, 1);
        assert_eq!(sh.wait_frame().unwrap().image.header.stamp.as_secs_f64(), 2.1);
        // Malformed: short data, unknown encoding, missing z, big-endian is fine.
        sh.on_camera(Image { data: vec![1, 2], ..img(3.0) });
        sh.on_camera(Image { encoding: "yuv422".into(), ..img(3.0) });
        let mut c = cloud(3.0);
        c.fields.pop();
        sh.on_lidar(c);
        let s = sh.stats.lock().unwrap();
        assert_eq!(s.malformed.get("camera"), Some(&2));
        assert_eq!(s.malformed.get("lidar"), Some(&1));
    }

    #[test]
    fn guidance_transforms_world_targets_with_odometry() {
        let sh = Shared::new(&NodeParams::default());
        // Ego at (10, 5) facing +y (yaw 90°); a map target at (10, 15) is 10 m straight ahead.
        sh.on_odometry(Odometry {
            header: Header::default(),
            child_frame_id: "base_link".into(),
            pose: PoseWithCovariance { pose: Pose { position: Point { x: 10.0, y: 5.0, z: 0.0 }, orientation: Quaternion::from_yaw(std::f64::consts::FRAC_PI_2) }, covariance: [0.0; 36] },
            twist: TwistWithCovariance { twist: Twist { linear: Vector3 { x: 3.0, ..Default::default() }, ..Default::default() }, covariance: [0.0; 36] },
        });
        sh.on_target(PointStamped { header: Header { frame_id: "map".into(), ..Default::default() }, point: Point { x: 10.0, y: 15.0, z: 0.0 } });
        let (t, v, ..) = sh.guidance();
        let t = t.unwrap();
        assert!((t.x - 10.0).abs() < 1e-5 && t.y.abs() < 1e-5, "{t:?}");
        assert_eq!(v, Some(3.0));
        // A point in the vehicle frame, 4 m ahead and 2 m LEFT, is taken as is (REP-103).
        sh.on_target(PointStamped { header: Header { frame_id: "base_link".into(), ..Default::default() }, point: Point { x: 4.0, y: 2.0, z: 0.0 } });
        assert_eq!(sh.guidance().0, Some(XyRos { x: 4.0, y: 2.0 }));
        sh.on_target(PointStamped { header: Header { frame_id: "camera".into(), ..Default::default() }, point: Point::default() });
        assert_eq!(sh.stats.lock().unwrap().malformed.get("target_point"), Some(&1));
    }

    /// The driving command is required only by a model that reads it: until one arrives the inputs are stale (the
    /// gate brakes) and guidance has none; a code CARLA does not define is malformed and changes nothing; the last
    /// one stays (latched), whatever its age.
    #[test]
    fn a_command_model_needs_a_command_and_refuses_unknown_codes() {
        let plain = Shared::new(&NodeParams::default());
        assert!(!plain.stale_inputs(0.5).contains(&"command"));
        assert_eq!(plain.guidance().3, Some(RoadOption::LaneFollow));
        let sh = Shared::new(&NodeParams::default()).requiring_command(true);
        assert!(sh.stale_inputs(0.5).contains(&"command"));
        assert_eq!(sh.guidance().3, None);
        sh.on_command(Int8 { data: 1 });
        assert!(!sh.stale_inputs(0.5).contains(&"command"));
        assert_eq!(sh.guidance().3, Some(RoadOption::Left));
        for bad in [0, 7, -2, 127] {
            sh.on_command(Int8 { data: bad });
        }
        assert_eq!(sh.guidance().3, Some(RoadOption::Left), "a bad code changes nothing");
        assert_eq!(sh.stats.lock().unwrap().malformed.get("command"), Some(&4));
        sh.on_command(Int8 { data: -1 });
        assert_eq!(sh.guidance().3, Some(RoadOption::Void));
        let ctx = DiagContext { node: "n", hw: "cpu", device: "cpu", expected_hz: 20.0, input_timeout_s: 0.5, plan_timeout_s: 0.2, lambda: None, plan_age_s: None, params_accepted: 0, params_refused: 0, lifecycle: "active", lifecycle_failure: None };
        let diag = format!("{:?}", sh.diagnostics(&ctx));
        assert!(diag.contains("void ("), "{diag}");
    }

    /// Property test of the input state machine with the control gate: random arrivals (with stamp jitter, some
    /// unpairable), sim-clock steps forward, backwards and undecodable, time jumps, plans and failed frames. An
    /// oracle kept here from the same events says when anything is stale; then the gate must brake, and
    /// otherwise it must drive. The pairing queues never exceed their bound.
    #[test]
    fn property_stale_means_brake_and_queues_stay_bounded() {
        use crate::ros::safety::{Command, Gate, Planned};
        use rand::{Rng, SeedableRng};
        use std::sync::atomic::{AtomicU64, Ordering};
        use std::sync::Arc;
        const DRIVE: Command = Command { throttle: 0.3, steer: 0.0, brake: 0.0, reverse: false, linear_x: 2.0, angular_z: 0.0 };
        let (input_timeout, plan_timeout) = (0.5, 0.3);
        let mut checked = [0usize; 2];
        for seed in 0..200u64 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let sim = rng.gen_bool(0.5);
            let p = NodeParams { sync_queue_size: 4, sync_slop_s: 0.03, use_sim_time: sim, ..Default::default() };
            let sh = Shared::new(&p);
            let t = Arc::new(AtomicU64::new(1.0f64.to_bits()));
            let t2 = t.clone();
            sh.set_clock(Box::new(move || f64::from_bits(t2.load(Ordering::Relaxed))));
            let now = || f64::from_bits(t.load(Ordering::Relaxed));
            let mut gate = Gate::default();
            // Oracle: arrival of each required input, the last clock fault, the plan, the failure flag.
            let (mut cam, mut lid, mut spd, mut tgt, mut clk): (Option<f64>, Option<f64>, Option<f64>, Option<f64>, Option<f64>) = (None, None, None, None, None);
            let (mut valid_since, mut plan_at, mut failed) = (f64::NEG_INFINITY, None::<f64>, false);
            let mut sim_t = Time { sec: 100, nanosec: 0 };
            let mut stamp = 50.0;
            for _ in 0..400 {
                match rng.gen_range(0..100) {
                    0..=19 => {
                        stamp += 0.05;
                        sh.on_camera(img(stamp + rng.gen_range(-0.01..0.01)));
                        cam = Some(now());
                    }
                    20..=39 => {
                        // Sometimes far off the camera stamps: never pairs, must be dropped by the bound.
                        let off = if rng.gen_bool(0.2) { 5.0 } else { rng.gen_range(-0.01..0.01) };
                        sh.on_lidar(cloud(stamp + off));
                        lid = Some(now());
                    }
                    40..=47 => {
                        sh.on_speed(Float32 { data: 3.0 });
                        spd = Some(now());
                    }
                    48..=52 => {
                        sh.on_target(PointStamped { header: Header { frame_id: "base_link".into(), ..Default::default() }, point: Point { x: 20.0, y: 1.0, z: 0.0 } });
                        tgt = Some(now());
                    }
                    53..=64 => {
                        let back = rng.gen_bool(0.1);
                        let next = if back { Time { sec: sim_t.sec - 3, ..sim_t } } else { Time { sec: sim_t.sec, nanosec: (sim_t.nanosec + 50_000_000) % 1_000_000_000 } };
                        let next = if !back && next.nanosec < sim_t.nanosec { Time { sec: sim_t.sec + 1, ..next } } else { next };
                        sh.on_clock(Clock { clock: next });
                        // The first /clock has nothing to go back from.
                        if back && clk.is_some() {
                            valid_since = now();
                        }
                        sim_t = next;
                        clk = Some(now());
                    }
                    65..=66 => {
                        sh.undecodable("clock", "test");
                        valid_since = now();
                    }
                    67..=84 => {
                        let dt = if rng.gen_bool(0.05) { rng.gen_range(0.5..3.0) } else { rng.gen_range(0.0..0.08) };
                        t.store((now() + dt).to_bits(), Ordering::Relaxed);
                    }
                    85..=95 => {
                        if let Some(f) = lock(&sh.slot).0.take() {
                            gate.on_plan(Planned { command: DRIVE, sensor_at: f.ready_at });
                            plan_at = Some(f.ready_at);
                            failed = false;
                        }
                    }
                    _ => {
                        gate.on_failure("test".into());
                        failed = true;
                    }
                }
                let (qc, ql) = lock(&sh.inputs).queued();
                assert!(qc <= 4 && ql <= 4, "queues bounded: {qc} {ql}");
                let n = now();
                let old = |a: Option<f64>| a.is_none_or(|a| a < valid_since || n - a > input_timeout);
                let stale = old(cam) || old(lid) || old(spd) || old(tgt) || (sim && old(clk));
                let plan_stale = plan_at.is_none_or(|a| n - a > plan_timeout);
                let expect_brake = stale || plan_stale || failed;
                let plan_reset = plan_at.is_some_and(|a| a < valid_since);
                let expect_brake = expect_brake || plan_reset;
                let got = gate.decide(n, plan_timeout, &sh.stale_inputs(input_timeout), sh.activity(), sh.valid_since());
                assert_eq!(got.is_err(), expect_brake, "seed {seed}: stale={stale} plan_stale={plan_stale} failed={failed}: {got:?} {:?} {:?}", [old(cam), old(lid), old(spd), old(tgt), old(clk)], sh.stale_inputs(input_timeout));
                checked[got.is_ok() as usize] += 1;
            }
        }
        assert!(checked[0] > 1000 && checked[1] > 1000, "both outcomes exercised: {checked:?}");
    }
}
