//! `endfuser infer`: plan one frame from an image file and a point-cloud file; prints JSON.
use super::common::{parse_floats, ModelArgs, SamplingArgs};
use anyhow::{Context, Result};
use clap::Args;
use endfuser::frames::{carla_xy_to_ros, yaw_carla_to_ros, XyRos};
use endfuser::pipeline::{Pipeline, SensorFrame};
use endfuser::planning::{RoadOption, Trajectory, WAYPOINT_DT};
use endfuser::preprocess::lidar::{xyz_f32_fields, Extrinsics};
use endfuser::preprocess::{files, CloudView, Encoding, ImageView, LidarConfig};
use serde_json::json;
use std::path::PathBuf;

#[derive(Args)]
pub struct InferArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Camera image (png or jpg), any size; resized to the model input.
    #[arg(long)]
    image: PathBuf,
    /// Point cloud in the LiDAR frame: KITTI .bin (4 × f32), .npy (N × ≥3) or .pcd (ascii/binary).
    #[arg(long)]
    points: PathBuf,
    /// LiDAR → base_link mount pose "x,y,z,roll,pitch,yaw" (m, rad; REP-103).
    #[arg(long, default_value = "0,0,2.5,0,0,0")]
    lidar_extrinsics: String,
    /// Target point "x,y" in base_link (REP-103: x forward, y left), metres.
    #[arg(long, allow_hyphen_values = true)]
    target: String,
    /// Ego speed, m/s.
    #[arg(long, default_value_t = 0.0)]
    speed: f64,
    /// TF++'s driving command, a CARLA road option by name (left, right, straight, lane_follow, change_lane_left,
    /// change_lane_right, void) or code (−1, 1..6). Read only by a model with `use_discrete_command`.
    #[arg(long, default_value = "lane_follow", allow_hyphen_values = true)]
    command: RoadOption,
    #[command(flatten)]
    sampling: SamplingArgs,
    #[arg(long, short)]
    output: Option<PathBuf>,
}

impl InferArgs {
    #[cfg(test)]
    pub fn sampling_planning(&self) -> endfuser::planning::PlanningConfig {
        self.sampling.planning()
    }
}

fn to_ros(t: &Trajectory) -> Vec<[f32; 2]> {
    t.iter().map(|p| carla_xy_to_ros(*p)).collect()
}

pub fn run(a: InferArgs) -> Result<()> {
    let (model, origin) = a.model.load()?;
    if origin.starts_with("UNTRAINED") {
        log::warn!("running with {origin}: the candidates are not a driving policy");
    }
    let img = image::open(&a.image).with_context(|| format!("reading image {}", a.image.display()))?.to_rgb8();
    let points = files::load_points(&a.points)?;
    let e = parse_floats::<6>(&a.lidar_extrinsics, "--lidar-extrinsics")?;
    let lidar = LidarConfig { extrinsics: Extrinsics { translation: [e[0], e[1], e[2]], rpy: [e[3], e[4], e[5]] }, ..Default::default() };
    let tp = parse_floats::<2>(&a.target, "--target")?;
    let sampling = a.sampling.overrides().resolve(&model);
    let preset = model.net.config().name.clone();
    let mut pipe = Pipeline::new(model, sampling.clone(), lidar, a.sampling.planning())?;
    let fields = xyz_f32_fields();
    let frame = SensorFrame {
        image: ImageView { width: img.width(), height: img.height(), step: img.width() * 3, encoding: Encoding::Rgb8, data: img.as_raw() },
        cloud: CloudView::unorganized(&fields, 12, &points),
        pose: None,
        target: XyRos { x: tp[0] as f32, y: tp[1] as f32 },
        speed: a.speed,
        command: a.command,
        stamp_s: None,
    };
    let r = pipe.run(&frame)?;
    let p = &r.plan;
    let out = json!({
        "frame": "base_link (REP-103: x forward, y left, metres); yaws in degrees, positive = left",
        "weights": origin,
        "preset": preset,
        "num_candidates": sampling.num_candidates,
        "ddim_steps": sampling.ddim_steps,
        "eta": sampling.eta,
        "seed": sampling.seed,
        "waypoint_dt_s": WAYPOINT_DT,
        "candidates": r.candidates.iter().map(to_ros).collect::<Vec<_>>(),
        "speeds": p.speeds,
        "yaws_deg": p.yaws_deg.iter().map(|y| yaw_carla_to_ros(*y)).collect::<Vec<_>>(),
        "uncertainty": p.uncertainty,
        "lambda": pipe.planner.cfg.lambda,
        "safety_brake": p.safety_brake,
        "selection": a.sampling.selection,
        "speed_from": a.sampling.speed_from,
        "selected_index": p.selected,
        "chosen": to_ros(&p.chosen),
        "planned_speed": p.planned_speed,
        "desired_speed": p.desired_speed,
        "control": {"steer": p.control.steer, "throttle": p.control.throttle, "brake": p.control.brake,
                    "convention": "carla_msgs/CarlaEgoVehicleControl: steer positive = right"},
        "twist": {"linear_x": p.twist.linear_x, "angular_z": p.twist.angular_z},
        "lidar": r.cloud,
        "timing_ms": r.times,
    });
    let text = serde_json::to_string_pretty(&out)?;
    match a.output {
        Some(path) => std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?,
        None => println!("{text}"),
    }
    Ok(())
}
