//! Score weights on the validation routes `endfuser train` holds out of a dataset, exactly as the trainer does after
//! every epoch (same frames, candidates, DDIM steps and seed), and print the numbers as JSON, one line per weights
//! file: minADE / minFDE, selected ADE, the σ²_s distribution, and the controller's stop agreement.
//!
//!     cargo run --release --example validate -- [--frames N] [--steps S] [--every-route] <dataset dir> <weights.safetensors>...
//!
//! `--every-route` scores every route of the directory instead of the trainer's held-out split: for a dataset the
//! weights were not trained on, such as routes in towns outside their training data.
//! `--frames` scores the first N validation frames instead of the trainer's 256 (which come from the first one or
//! two validation routes only). On stderr: the stop agreement per hazard the expert's measurements name on the
//! stop frames (a red light, a leading vehicle, a stop sign, a walker, or none of these), and how often the
//! controller would pull away where the car stands and the expert drives off; and σ²_s by the situation the
//! measurements name (a hazard, else in a junction, else straight road), as `sim eval`'s uncertainty summary
//! compares them closed loop. `--steps` samples with S DDIM steps instead of the trainer's 2: whether more steps
//! reveal a spread that 2 steps hide.
use anyhow::{bail, Result};
use endfuser::model::Model;
use endfuser::planning::ControllerConfig;
use endfuser::dataset::reader::Situation;
use endfuser::train::cache::{Cache, Preprocessor};
use endfuser::train::validate::{split_routes, validate, FrameSpeeds};
use endfuser::train::TrainConfig;
use std::path::{Path, PathBuf};
use tch::Device;

fn main() -> Result<()> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let mut cfg = TrainConfig::default();
    let mut every_route = false;
    loop {
        match args.first().map(String::as_str) {
            Some("--frames") if args.len() > 1 => {
                cfg.val_frames = args[1].parse()?;
                args.drain(..2);
            }
            Some("--steps") if args.len() > 1 => {
                cfg.val_steps = args[1].parse()?;
                args.drain(..2);
            }
            Some("--every-route") => {
                every_route = true;
                args.remove(0);
            }
            _ => break,
        }
    }
    let (data_dir, weights) = match args.as_slice() {
        [data_dir, weights @ ..] if !weights.is_empty() => (data_dir, weights),
        _ => bail!("usage: validate [--frames N] [--steps S] [--every-route] <dataset dir> <weights.safetensors>..."),
    };
    cfg.data = vec![PathBuf::from(data_dir)];
    if every_route {
        // A dataset the model never trained on (e.g. routes in other towns): every route of it is validation.
        cfg.val_data = cfg.data.clone();
    }
    let (_, val_routes) = split_routes(&cfg)?;
    let mut cache = None;
    for w in weights {
        let model = Model::load(Path::new(w), Device::Cpu)?;
        let hw = model.net.config().backbone.image_size;
        let val = cache.get_or_insert_with(|| Cache::build(&val_routes, hw, 2, "validation"));
        let val = val.as_ref().map_err(|e| anyhow::anyhow!("{e:#}"))?;
        let max_hits = Preprocessor::new(hw).max_hits() as f64;
        let v = validate(&model, val, &cfg, max_hits)?;
        println!("{}", serde_json::json!({ "weights": w, "steps": cfg.val_steps, "val": v, "sigma2_s_by_situation": sigma2_by_situation(&val.situations, &v.frame_speeds) }));
        stops_by_hazard(&val.situations, &v.frame_speeds, ControllerConfig::default().brake_speed);
        let pct = |x: Option<f64>| x.map_or("-".into(), |x| format!("{:.0} %", 100.0 * x));
        eprintln!("pull-away frames (standing, the expert drives off): {}; the controller drives off on {} (selected), {} (median)", v.stop.pull_away_frames, pct(v.stop.pull_away_recall), pct(v.stop_by_median.pull_away_recall));
    }
    Ok(())
}

/// Mean σ²_s (and mean ego speed, m/s) per situation group over the scored frames: each hazard, junction without a
/// hazard, straight road (neither), and every hazard-or-junction frame against straight road as a ratio.
fn sigma2_by_situation(sits: &[Situation], speeds: &[FrameSpeeds]) -> serde_json::Value {
    let mut groups: std::collections::BTreeMap<&str, Vec<&FrameSpeeds>> = Default::default();
    for (s, f) in sits.iter().zip(speeds) {
        let group = s.hazard.unwrap_or(if s.junction { "junction" } else { "straight" });
        groups.entry(group).or_default().push(f);
        if group != "straight" {
            groups.entry("junction_or_hazard").or_default().push(f);
        }
    }
    let mean = |v: &[&FrameSpeeds], x: fn(&FrameSpeeds) -> f64| v.iter().map(|f| x(f)).sum::<f64>() / v.len() as f64;
    let mut out = serde_json::Map::new();
    for (g, v) in &groups {
        out.insert(g.to_string(), serde_json::json!({ "frames": v.len(), "sigma2_s_mean": mean(v, |f| f.sigma2_s), "ego_speed_mean": mean(v, |f| f.ego) }));
    }
    if let (Some(a), Some(b)) = (groups.get("junction_or_hazard"), groups.get("straight")) {
        out.insert("ratio_junction_or_hazard_to_straight".into(), (mean(a, |f| f.sigma2_s) / mean(b, |f| f.sigma2_s)).into());
    }
    out.into()
}

/// The stop frames (label speed under `brake_speed`) grouped by the hazard flag of the expert's measurements (or
/// none), with the share the controller would brake on with the selected candidate's speed and with the median speed.
fn stops_by_hazard(sits: &[Situation], speeds: &[FrameSpeeds], brake_speed: f64) {
    let mut rows: std::collections::BTreeMap<&str, [usize; 3]> = Default::default();
    for (s, f) in sits.iter().zip(speeds).filter(|(_, f)| f.label < brake_speed) {
        let e = rows.entry(s.hazard.unwrap_or("none")).or_default();
        e[0] += 1;
        e[1] += (f.selected < brake_speed) as usize;
        e[2] += (f.median < brake_speed) as usize;
    }
    eprintln!("| stop frames by hazard | frames | brakes (selected) | brakes (median) |\n|---|---:|---:|---:|");
    for (h, [n, a, b]) in rows {
        eprintln!("| {h} | {n} | {:.0} % | {:.0} % |", 100.0 * a as f64 / n as f64, 100.0 * b as f64 / n as f64);
    }
}
