//! `endfuser recordings DIR`: the node recorder's segments (cause, duration, peak σ²_s), and a segment's frames
//! exported to the TF++ dataset layout, to be labelled and trained on.
use anyhow::{bail, Context, Result};
use clap::Args;
use endfuser::bag::from_cdr;
use endfuser::dataset::writer::{write_gz, write_jpg, write_laz};
use endfuser::frames::{ros_xy_to_carla_f64, ros_xyz_to_carla_f64, yaw_ros_to_carla};
use endfuser::preprocess::lidar::{Extrinsics, LidarConfig, LidarPreprocessor};
use endfuser::preprocess::{ImagePreprocessor, ImageView};
use endfuser::ros::msgs::{Float32, Image, Odometry, PointCloud2, PointStamped, TrajectoryCandidates};
use endfuser::ros::recorder::segments;
use serde_json::json;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct RecordingsArgs {
    /// The recorder's directory (`recorder.directory`).
    dir: PathBuf,
    /// Export this segment (its directory name) to the TF++ dataset layout under `--out`.
    #[arg(long)]
    export: Option<String>,
    #[arg(long, requires = "export")]
    out: Option<PathBuf>,
}

/// A segment's messages (topic, schema, log time, CDR) and its MCAP metadata records.
struct Segment {
    messages: Vec<(String, String, u64, Vec<u8>)>,
    meta: BTreeMap<String, BTreeMap<String, String>>,
}

fn read(seg: &Path) -> Result<Segment> {
    let name = seg.file_name().and_then(|n| n.to_str()).context("segment name")?;
    let path = seg.join(format!("{name}.mcap"));
    let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
    let mut messages = vec![];
    for m in mcap::MessageStream::new(&bytes)? {
        let m = m.with_context(|| format!("{}", path.display()))?;
        let schema = m.channel.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default();
        messages.push((m.channel.topic.clone(), schema, m.log_time, m.data.into_owned()));
    }
    let mut meta = BTreeMap::new();
    if let Some(summary) = mcap::Summary::read(&bytes)? {
        for i in &summary.metadata_indexes {
            let m = mcap::read::metadata(&bytes, i)?;
            meta.insert(m.name, m.metadata);
        }
    }
    Ok(Segment { messages, meta })
}

pub fn run(a: RecordingsArgs) -> Result<()> {
    match (&a.export, &a.out) {
        (Some(name), Some(out)) => export(&a.dir.join(name), out),
        (Some(_), None) => bail!("--export needs --out"),
        _ => list(&a.dir),
    }
}

fn list(dir: &Path) -> Result<()> {
    let segs = segments(dir);
    if segs.is_empty() {
        println!("no segments in {}", dir.display());
        return Ok(());
    }
    println!("| segment | causes | duration s | frames | peak σ²_s | MB |\n|---|---|---:|---:|---:|---:|");
    for (p, bytes) in segs {
        let s = read(&p)?;
        let rec = s.meta.get("endfuser_recorder").cloned().unwrap_or_default();
        let (t0, t1) = s.messages.iter().fold((u64::MAX, 0), |(a, b), m| (a.min(m.2), b.max(m.2)));
        let frames = s.messages.iter().filter(|m| m.1 == "sensor_msgs/msg/Image").count();
        let dur = if t1 >= t0 { (t1 - t0) as f64 / 1e9 } else { 0.0 };
        let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        println!("| {name} | {} | {dur:.1} | {frames} | {} | {:.1} |", rec.get("causes").map_or("", |c| c.as_str()), rec.get("peak_speed_variance").map_or("", |c| c.as_str()), bytes as f64 / 1e6);
    }
    Ok(())
}

/// The newest message of `schema` (on a topic `keep` accepts) at or before `t`.
fn latest<'a>(s: &'a Segment, schema: &str, t: u64, keep: impl Fn(&str) -> bool) -> Option<&'a [u8]> {
    s.messages.iter().filter(|m| m.1 == schema && keep(&m.0) && m.2 <= t).max_by_key(|m| m.2).map(|m| m.3.as_slice())
}

/// One route folder of the TF++ layout from a segment: each camera frame with the LiDAR sweep of its stamp (moved to
/// the ego frame with the segment's `lidar.extrinsics`), the speed, target point and pose the node had then, and
/// what the node planned. Waypoint labels are left for a labeller: the recording has none.
fn export(seg: &Path, out: &Path) -> Result<()> {
    let s = read(seg).with_context(|| format!("segment {}", seg.display()))?;
    let params = s.meta.get("endfuser_parameters").cloned().unwrap_or_default();
    let ext: Vec<f64> = params.get("lidar.extrinsics").map(|v| serde_yaml::from_str(v)).transpose()?.unwrap_or_else(|| vec![0.0, 0.0, 2.5, 0.0, 0.0, 0.0]);
    anyhow::ensure!(ext.len() == 6, "lidar.extrinsics in the segment's metadata: {ext:?}");
    let mut lidar_pre = LidarPreprocessor::new(LidarConfig { extrinsics: Extrinsics { translation: [ext[0], ext[1], ext[2]], rpy: [ext[3], ext[4], ext[5]] }, ..Default::default() });
    let mut image_pre = ImagePreprocessor::default();
    for sub in ["rgb", "lidar", "measurements"] {
        std::fs::create_dir_all(out.join(sub)).with_context(|| format!("creating {}", out.display()))?;
    }
    let clouds: BTreeMap<(i32, u32), &[u8]> = s.messages.iter().filter(|m| m.1 == "sensor_msgs/msg/PointCloud2").filter_map(|m| from_cdr::<PointCloud2>(&m.3).ok().map(|c| ((c.header.stamp.sec, c.header.stamp.nanosec), m.3.as_slice()))).collect();
    let plans: BTreeMap<(i32, u32), TrajectoryCandidates> = s.messages.iter().filter(|m| m.1 == "endfuser_msgs/msg/TrajectoryCandidates").filter_map(|m| from_cdr::<TrajectoryCandidates>(&m.3).ok()).map(|c| ((c.header.stamp.sec, c.header.stamp.nanosec), c)).collect();
    let mut frame = 0usize;
    for (_, _, t, cdr) in s.messages.iter().filter(|m| m.1 == "sensor_msgs/msg/Image") {
        let img: Image = from_cdr(cdr)?;
        let key = (img.header.stamp.sec, img.header.stamp.nanosec);
        let Some(cloud) = clouds.get(&key).map(|c| from_cdr::<PointCloud2>(c)).transpose()? else { continue };
        let (Some(speed), Some(target)) = (latest(&s, "std_msgs/msg/Float32", *t, |tp| !tp.ends_with("speed_variance")), latest(&s, "geometry_msgs/msg/PointStamped", *t, |_| true)) else { continue };
        let speed: Float32 = from_cdr(speed)?;
        let target: PointStamped = from_cdr(target)?;
        let view = ImageView { width: img.width, height: img.height, step: img.step, encoding: img.encoding.parse().context("camera encoding")?, data: &img.data };
        let planar = image_pre.to_rgb_planar(&view)?;
        let n = (img.width * img.height) as usize;
        let rgb: Vec<u8> = (0..n).flat_map(|i| [planar[i], planar[n + i], planar[2 * n + i]]).collect();
        write_jpg(&out.join(format!("rgb/{frame:04}.jpg")), rgb, img.width, img.height)?;
        let fields = endfuser::ros::state::fields(&cloud);
        let pts: Vec<[f64; 3]> = lidar_pre.base_points(&endfuser::ros::state::cloud_view(&cloud, &fields))?.iter().map(|p| ros_xyz_to_carla_f64([p.x as f64, p.y as f64, p.z as f64])).collect();
        write_laz(&out.join(format!("lidar/{frame:04}.laz")), &pts)?;
        let tp = ros_xy_to_carla_f64([target.point.x, target.point.y]);
        let mut meas = json!({"speed": speed.data, "target_point": tp, "stamp": [key.0, key.1], "target_frame": target.header.frame_id});
        if let Some(o) = latest(&s, "nav_msgs/msg/Odometry", *t, |_| true).map(from_cdr::<Odometry>).transpose()? {
            meas["pos_global"] = json!(ros_xy_to_carla_f64([o.pose.pose.position.x, o.pose.pose.position.y]));
            meas["theta"] = json!(yaw_ros_to_carla(o.pose.pose.orientation.yaw()));
        }
        if let Some(p) = plans.get(&key) {
            let sel = p.selected_index.max(0) as usize * 2 * p.num_waypoints as usize;
            let wps: Vec<[f64; 2]> = p.waypoints.get(sel..sel + 2 * p.num_waypoints as usize).unwrap_or(&[]).chunks(2).map(|w| ros_xy_to_carla_f64([w[0] as f64, w[1] as f64])).collect();
            meas["endfuser"] = json!({"speed_variance": p.speed_variance, "safety_brake": p.safety_brake, "selected_waypoints": wps});
        }
        write_gz(&out.join(format!("measurements/{frame:04}.json.gz")), &meas)?;
        frame += 1;
    }
    let rec = s.meta.get("endfuser_recorder").cloned().unwrap_or_default();
    write_gz(&out.join("results.json.gz"), &json!({"meta": {"source": "endfuser recorder", "segment": seg.file_name().map(|n| n.to_string_lossy().into_owned()), "causes": rec.get("causes"), "peak_speed_variance": rec.get("peak_speed_variance"), "labels": "none"}}))?;
    println!("{frame} frames of {} → {}", seg.display(), out.display());
    Ok(())
}
