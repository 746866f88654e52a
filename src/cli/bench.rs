//! `endfuser bench`: the paper's runtime table (steps × N) with a per-stage split.
use super::common::{parse_floats, ModelArgs};
use anyhow::Result;
use clap::Args;
use endfuser::frames::XyRos;
use endfuser::pipeline::{Pipeline, SamplingConfig, SensorFrame, StageTimes};
use endfuser::planning::{quantile_sorted, PlanningConfig, RoadOption};
use endfuser::preprocess::lidar::{pack_xyzi, xyzi_fields};
use endfuser::preprocess::{CloudView, Encoding, ImageView, LidarConfig};
use endfuser::scene;
use serde_json::json;
use std::path::PathBuf;

#[derive(Args)]
pub struct BenchArgs {
    #[command(flatten)]
    model: ModelArgs,
    #[arg(long, default_value_t = 20)]
    runs: usize,
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// Write the table as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Points in the synthetic sweep.
    #[arg(long, default_value_t = 30000)]
    points: usize,
    /// Run only this row, "STEPS,N" (e.g. 2,1 to time the backbone with a negligible decoder).
    #[arg(long)]
    only: Option<String>,
}

fn median_of(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    quantile_sorted(v, 0.5)
}

pub fn run(a: BenchArgs) -> Result<()> {
    let (model, origin) = a.model.load()?;
    let cfg = model.net.config().clone();
    let device = a.model.device.clone();
    let image = scene::camera_bgra();
    let pts = scene::lidar_xyzi(a.points.saturating_sub(scene::OBJECT_POINTS));
    let cloud = pack_xyzi(&pts);
    let fields = xyzi_fields();
    let frame = SensorFrame {
        image: ImageView { width: scene::WIDTH, height: scene::HEIGHT, step: scene::WIDTH * 4, encoding: Encoding::Bgra8, data: &image },
        cloud: CloudView::unorganized(&fields, 16, &cloud),
        pose: None,
        target: XyRos { x: 20.0, y: 1.0 },
        speed: 4.0,
        command: RoadOption::LaneFollow,
        stamp_s: None,
    };
    let mut configs: Vec<(i64, i64)> = vec![(2, 128), (4, 128), (8, 128), (16, 128), (2, 1), (2, 256)];
    if let Some(only) = &a.only {
        let v = parse_floats::<2>(only, "--only")?;
        configs = vec![(v[0] as i64, v[1] as i64)];
    }
    let mut pipe = Pipeline::new(model, SamplingConfig { num_candidates: 128, ddim_steps: 2, eta: 0.0, seed: Some(0) }, LidarConfig::default(), PlanningConfig::default())?;
    println!("endfuser bench: preset `{}`, device {device}, weights: {origin}", cfg.name);
    println!("input: {}x{} bgra8 image, {}-point cloud; {} warm-up + {} timed runs per row; times in ms", scene::WIDTH, scene::HEIGHT, pts.len(), a.warmup, a.runs);
    println!("{:>5} {:>5} | {:>9} {:>9} {:>8} | {:>10} {:>9} {:>8} {:>8}", "steps", "N", "median", "p90", "FPS", "preprocess", "backbone", "decoder", "post");
    let mut rows = vec![];
    for (steps, n) in configs {
        pipe.set_sampling(SamplingConfig { num_candidates: n, ddim_steps: steps, eta: 0.0, seed: Some(0) })?;
        for _ in 0..a.warmup {
            pipe.run(&frame)?;
        }
        let times: Vec<StageTimes> = (0..a.runs).map(|_| pipe.run(&frame).map(|r| r.times)).collect::<Result<_, _>>()?;
        let mut total: Vec<f64> = times.iter().map(|t| t.total_ms()).collect();
        total.sort_by(f64::total_cmp);
        let med = quantile_sorted(&total, 0.5);
        let p90 = quantile_sorted(&total, 0.9);
        let stage = |f: fn(&StageTimes) -> f64| median_of(&mut times.iter().map(f).collect::<Vec<_>>());
        let (pre, bb, dec, post) = (stage(|t| t.preprocess_ms), stage(|t| t.backbone_ms), stage(|t| t.decoder_ms), stage(|t| t.postprocess_ms));
        println!("{steps:>5} {n:>5} | {med:>9.2} {p90:>9.2} {:>8.2} | {pre:>10.2} {bb:>9.2} {dec:>8.2} {post:>8.2}", 1000.0 / med);
        rows.push(json!({"steps": steps, "n": n, "median_ms": med, "p90_ms": p90, "fps": 1000.0 / med,
            "stage_median_ms": {"preprocess": pre, "backbone": bb, "decoder": dec, "postprocess": post}}));
    }
    let med = |s: i64, n: i64| rows.iter().find(|r| r["steps"] == s && r["n"] == n).and_then(|r| r["median_ms"].as_f64());
    let ratio = med(2, 128).zip(med(2, 1)).map(|(a, b)| a / b);
    if let Some(r) = ratio {
        println!("N=128 vs N=1 at S=2: {r:.3}x");
    }
    if let Some(path) = a.json {
        let out = json!({"preset": cfg.name, "device": device, "weights": origin, "threads": tch::get_num_threads(),
            "runs": a.runs, "warmup": a.warmup, "points": pts.len(), "rows": rows, "n128_vs_n1": ratio});
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        std::fs::write(&path, serde_json::to_string_pretty(&out)?)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
