//! The trainer on our own data: the TF++-layout reader loads a collected drive through the inference
//! preprocessing and its labels agree with the speedometer; collection and training are bit-for-bit reproducible.
mod common;
use common::torch_rng_lock;
use endfuser::sim::collect::{collect_route, CameraShift, CollectConfig};
use endfuser::sim::episode::EpisodeConfig;
use endfuser::sim::town::TownConfig;
use endfuser::dataset::reader::{find_routes, load_route};
use endfuser::dataset::SKIP_FIRST;
use endfuser::train::cache::Cache;
use std::io::Write;

#[test]
fn the_reader_loads_a_collected_drive_and_labels_match_the_speedometer() {
    let dir = tempfile::tempdir().unwrap();
    let episode = EpisodeConfig { town: TownConfig { seed: 3, ..Default::default() }, route_seed: 9, vehicles: 4, walkers: 0, max_seconds: 12.0, scenarios: vec![], noise: Default::default(), route_targets: Default::default() };
    collect_route(&CollectConfig { out: dir.path().into(), episode, save_every: 5, bag: false, shift_camera: Some(CameraShift::TFPP), perturb: None, rollout_labels: false }, 0).unwrap();
    // 12 s is too short to finish the route: TF++'s score filter drops it, `all` keeps it.
    assert!(find_routes(&[dir.path().into()], false).unwrap().is_empty());
    let routes = find_routes(&[dir.path().into()], true).unwrap();
    assert_eq!(routes.len(), 1);
    assert_eq!(routes[0].frames, 48);
    let samples = load_route(&routes[0]).unwrap();
    assert_eq!(samples.len(), 48 - SKIP_FIRST - 9);
    for s in &samples {
        // Algorithm 1's speed of the label, |wp1 − wp3|·2, is the mean speed over 0.5–0.75 s; from rest the ego
        // accelerates at ≤ 3 m/s², so it can exceed the current speed by at most ~2.3 m/s and never be below it
        // by more than braking allows.
        let v = ((s.waypoints[1][0] - s.waypoints[3][0]).hypot(s.waypoints[1][1] - s.waypoints[3][1]) * 2.0) as f64;
        assert!(v - s.speed as f64 <= 2.3 + 0.1 && s.speed as f64 - v <= 8.0 * 0.75, "label {v} vs speed {}", s.speed);
        assert!(s.points.len() > 20_000 && s.rgb.dimensions() == (1024, 256));
    }
    let cache = Cache::build(&routes, [128, 512], 2, "test").unwrap();
    assert_eq!(cache.len(), samples.len() as i64);
    assert_eq!(cache.images.size(), vec![samples.len() as i64, 3, 128, 512]);
    assert_eq!(cache.bevs.size(), vec![samples.len() as i64, 1, 256, 256]);
    // BEV counts are integers ≤ 5, and a drive through a town has plenty of occupied cells.
    let max = i64::try_from(cache.bevs.max()).unwrap();
    assert!(max <= 5 && i64::try_from(cache.bevs.gt(0).sum(tch::Kind::Int64)).unwrap() > 1000 * samples.len() as i64 / 10);
    // With the camera-shift twins: 2N rows, row i + N is frame i seen from the shifted camera, its waypoints moved
    // by the augmentation recorded in that frame's measurements.
    let n = samples.len() as i64;
    let twins = Cache::build_with(&routes, [128, 512], 2, "test", true).unwrap();
    assert_eq!((twins.len(), twins.images.size()[0], twins.waypoints.size()[0]), (n, 2 * n, 2 * n));
    let measurement = |i: usize| -> serde_json::Value { serde_json::from_reader(flate2::read::GzDecoder::new(std::fs::File::open(routes[0].dir.join(format!("measurements/{i:04}.json.gz"))).unwrap())).unwrap() };
    let m = measurement(SKIP_FIRST);
    let (t, r) = (m["augmentation_translation"].as_f64().unwrap() as f32, m["augmentation_rotation"].as_f64().unwrap() as f32);
    let wp = Vec::<f32>::try_from(twins.waypoints.get(n).flatten(0, -1)).unwrap();
    for k in 0..8 {
        let p = endfuser::dataset::reader::into_shifted_frame(samples[0].waypoints[k], t, r);
        assert!((wp[2 * k] - p[0]).abs() < 1e-4 && (wp[2 * k + 1] - p[1]).abs() < 1e-4, "waypoint {k}");
    }
    assert!((twins.images.get(n).to_kind(tch::Kind::Float) - twins.images.get(0).to_kind(tch::Kind::Float)).abs().mean(tch::Kind::Float).double_value(&[]) > 1.0, "the twin image differs");
    // One situation per frame (not per twin), frame k's from measurements/{SKIP_FIRST + k}: the flags read here by
    // hand, in the stop probe's order (a red light first, then a vehicle, a stop sign, a walker).
    assert_eq!((cache.situations.len(), twins.situations.len()), (n as usize, n as usize));
    for (k, s) in twins.situations.iter().enumerate() {
        let m = measurement(SKIP_FIRST + k);
        let hazard = ["light_hazard", "vehicle_hazard", "stop_sign_hazard", "walker_hazard"].into_iter().find(|h| m[*h] == true);
        assert_eq!((s.hazard, s.junction), (hazard, m["junction"] == true), "frame {k}");
        assert_eq!(cache.situations[k], *s);
    }
    // `--frame-stride 2`: every other sample, each with the very image and labels of the full read (the labels
    // still come from every saved frame), and each twin still after its own frame.
    let strided = endfuser::dataset::reader::Route { stride: 2, ..routes[0].clone() };
    let half = load_route(&strided).unwrap();
    assert_eq!(half.len(), samples.len().div_ceil(2));
    for (h, s) in half.iter().zip(samples.iter().step_by(2)) {
        assert_eq!((h.rgb.as_raw(), h.target_point, h.speed, h.waypoints), (s.rgb.as_raw(), s.target_point, s.speed, s.waypoints));
    }
    let half_twins = Cache::build_with(&[strided], [128, 512], 2, "test", true).unwrap();
    let m = half.len() as i64;
    assert_eq!((half_twins.len(), half_twins.images.size()[0]), (m, 2 * m));
    for k in 0..m {
        for (row, full_row) in [(k, 2 * k), (m + k, n + 2 * k)] {
            assert!(half_twins.images.get(row).equal(&twins.images.get(full_row)) && half_twins.waypoints.get(row).equal(&twins.waypoints.get(full_row)), "row {row}");
        }
    }
}

/// Every file of a collected dataset, relative path → bytes.
fn tree(root: &std::path::Path) -> std::collections::BTreeMap<std::path::PathBuf, Vec<u8>> {
    let mut out = std::collections::BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(p.strip_prefix(root).unwrap().to_path_buf(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

#[test]
fn collection_training_and_resume_are_reproducible_from_the_seed() {
    let _rng = torch_rng_lock();
    // What `train_lite.sh` relies on for "retraining reproduces the shipped model": the same seeds give the same
    // dataset, byte for byte, and the same weights; another training seed gives other weights.
    let collect = |dir: &std::path::Path| {
        for (i, (town, route)) in [(3u64, 9u64), (4, 10), (5, 11)].into_iter().enumerate() {
            let episode = EpisodeConfig { town: TownConfig { seed: town, ..Default::default() }, route_seed: route, vehicles: 4, walkers: 2, max_seconds: 8.0, scenarios: vec![], noise: Default::default(), route_targets: Default::default() };
            collect_route(&CollectConfig { out: dir.into(), episode, save_every: 5, bag: false, shift_camera: Some(CameraShift::TFPP), perturb: None, rollout_labels: false }, i).unwrap();
        }
    };
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    collect(a.path());
    collect(b.path());
    let (ta, tb) = (tree(a.path()), tree(b.path()));
    assert!(ta.len() > 3 * 4 * 30, "{} files", ta.len());
    assert!(ta == tb, "the two collections differ");

    let train_for = |seed: u64, epochs: usize, out: &std::path::Path, resume: bool| {
        let cfg = endfuser::train::TrainConfig {
            data: vec![a.path().into()],
            out: out.into(),
            epochs,
            batch_size: 8,
            noises_per_frame: 2,
            seed,
            all_routes: true,
            val_every_nth_route: 3,
            val_frames: 4,
            val_candidates: 8,
            ..Default::default()
        };
        std::fs::read(endfuser::train::train(&cfg, tch::Device::Cpu, resume).unwrap()).unwrap()
    };
    let train = |seed: u64, out: &std::path::Path| train_for(seed, 1, out, false);
    let runs = tempfile::tempdir().unwrap();
    let w0 = train(0, &runs.path().join("a"));
    let w0_again = train(0, &runs.path().join("b"));
    let w1 = train(1, &runs.path().join("c"));
    assert!(w0 == w0_again, "same seed, different weights");
    assert!(w0 != w1, "another seed gave the same weights");

    // A run stopped after one of two epochs and resumed ends where the uninterrupted run does, byte for byte:
    // the checkpoint holds the weights, AdamW's moments and the step count, and each epoch reseeds.
    let straight = train_for(0, 2, &runs.path().join("d"), false);
    let stopped = runs.path().join("e");
    train_for(0, 1, &stopped, false);
    assert!(stopped.join("optimizer.safetensors").exists());
    // As a kill during epoch 2 leaves it: rows logged after the checkpoint, the last one torn.
    let mut log = std::fs::OpenOptions::new().append(true).open(stopped.join("metrics.jsonl")).unwrap();
    writeln!(log, "{{\"kind\":\"train\",\"epoch\":1,\"step\":100000,\"loss\":9.0}}\n{{\"kind\":\"val\",\"ep").unwrap();
    drop(log);
    let resumed = train_for(0, 2, &stopped, true);
    assert!(straight != w0, "the second epoch changed nothing");
    assert!(straight == resumed, "the resumed run differs from the uninterrupted one");
    // Its log is the uninterrupted run's, row for row, but for the wall times.
    let rows = |dir: &std::path::Path| -> Vec<serde_json::Value> {
        let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
        text.lines().map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()).map(|mut v| { v.as_object_mut().unwrap().remove("wall_s"); v }).collect()
    };
    let straight_rows = rows(&runs.path().join("d"));
    assert_eq!(straight_rows.iter().filter(|r| r["kind"] == "val").count(), 2);
    assert_eq!(rows(&stopped), straight_rows);
    // Without the optimiser state (a checkpoint from before it was saved) the run goes on from zero moments.
    let old_style = runs.path().join("f");
    train_for(0, 1, &old_style, false);
    std::fs::remove_file(old_style.join("optimizer.safetensors")).unwrap();
    assert!(train_for(0, 2, &old_style, true) != straight, "zero moments gave the same weights");
}

#[test]
fn the_bev_semantic_head_trains_on_collected_labels_and_bad_setups_are_errors() {
    let _rng = torch_rng_lock();
    let dir = tempfile::tempdir().unwrap();
    for (i, (town, route)) in [(3u64, 9u64), (4, 10)].into_iter().enumerate() {
        let episode = EpisodeConfig { town: TownConfig { seed: town, ..Default::default() }, route_seed: route, vehicles: 4, walkers: 2, max_seconds: 8.0, scenarios: vec![], noise: Default::default(), route_targets: Default::default() };
        collect_route(&CollectConfig { out: dir.path().into(), episode, save_every: 5, bag: false, shift_camera: Some(CameraShift::TFPP), perturb: None, rollout_labels: false }, i).unwrap();
    }
    let runs = tempfile::tempdir().unwrap();
    let cfg = |preset: &str, out: &str| endfuser::train::TrainConfig {
        data: vec![dir.path().into()],
        out: runs.path().join(out),
        preset: preset.into(),
        epochs: 1,
        batch_size: 8,
        noises_per_frame: 2,
        all_routes: true,
        val_every_nth_route: 2,
        val_frames: 4,
        val_candidates: 8,
        bev_semantic_weight: 0.1,
        ..Default::default()
    };
    // A model without the head cannot take the loss: an error that says so, not a silent no-op.
    let err = endfuser::train::train(&cfg("lite", "a"), tch::Device::Cpu, false).unwrap_err().to_string();
    assert!(err.contains("no BEV semantic head"), "{err}");
    // With the head: the validation row carries the BEV loss and mIoU, and the weights hold TF++'s head names.
    let w = endfuser::train::train(&cfg("lite_bev", "b"), tch::Device::Cpu, false).unwrap();
    let rows: Vec<serde_json::Value> = std::fs::read_to_string(runs.path().join("b/metrics.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let val = rows.iter().find(|r| r["kind"] == "val").unwrap();
    let (ce, miou) = (val["val"]["bev_loss"].as_f64().unwrap(), val["val"]["bev_miou"].as_f64().unwrap());
    // Untrained 11-way logits score about ln 11 = 2.4; the loss must be finite and the IoU a fraction.
    assert!(ce.is_finite() && ce > 0.0 && (0.0..=1.0).contains(&miou), "{ce} {miou}");
    let names: Vec<String> = tch::Tensor::read_safetensors(&w).unwrap().into_iter().map(|(n, _)| n).collect();
    assert!(names.iter().any(|n| n == "bev_semantic_decoder.2.weight") && names.iter().any(|n| n == "backbone.up_conv4.weight"), "{names:?}");
    // Balanced instead of fixed: the moving averages of both losses are in the run state (for resume), and their
    // ratio gives the weight; both ways at once is an error.
    let balanced = endfuser::train::TrainConfig { bev_semantic_weight: 0.0, bev_semantic_balance: 0.5, ..cfg("lite_bev", "d") };
    endfuser::train::train(&balanced, tch::Device::Cpu, false).unwrap();
    let st: endfuser::train::RunState = serde_json::from_str(&std::fs::read_to_string(runs.path().join("d/state.json")).unwrap()).unwrap();
    let [m0, ma] = st.bev_balance_ema.expect("the balance's averages are saved");
    // Early in training: an x0 loss well under 1, and the 11-way cross-entropy above ln 11 = 2.4.
    assert!(m0 > 0.0 && m0 < 1.0 && ma > 2.4 && ma.is_finite(), "{m0} {ma}");
    let both = endfuser::train::TrainConfig { bev_semantic_balance: 0.5, ..cfg("lite_bev", "e") };
    let err = endfuser::train::train(&both, tch::Device::Cpu, false).unwrap_err().to_string();
    assert!(err.contains("both given"), "{err}");
    // Data without the labels (collected before they existed): an error naming the missing labels.
    for r in find_routes(&[dir.path().into()], true).unwrap() {
        std::fs::remove_dir_all(r.dir.join("bev_semantics")).unwrap();
    }
    let err = endfuser::train::train(&cfg("lite_bev", "c"), tch::Device::Cpu, false).unwrap_err().to_string();
    assert!(err.contains("bev_semantics"), "{err}");
}
