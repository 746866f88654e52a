//! Our own data: the TF++-layout reader loads a collected drive through the inference preprocessing and its labels
//! agree with the speedometer; a collection is byte-for-byte reproducible from its seeds (what the from-nothing
//! recipe, `endfuser_torch.recipe`, relies on; the trainer's own reproducibility is tests/python/test_trainer.py's).
use endfuser::sim::collect::{collect_route, CameraShift, CollectConfig};
use endfuser::sim::episode::EpisodeConfig;
use endfuser::sim::town::TownConfig;
use endfuser::dataset::reader::{find_routes, load_route};
use endfuser::dataset::SKIP_FIRST;
use endfuser::samples::SampleSet;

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
    let cache = SampleSet::build(&routes, [128, 512], 2, "test").unwrap();
    assert_eq!(cache.len(), samples.len() as i64);
    assert_eq!(cache.images.size(), vec![samples.len() as i64, 3, 128, 512]);
    assert_eq!(cache.bevs.size(), vec![samples.len() as i64, 1, 256, 256]);
    // BEV counts are integers ≤ 5, and a drive through a town has plenty of occupied cells.
    let max = i64::try_from(cache.bevs.max()).unwrap();
    assert!(max <= 5 && i64::try_from(cache.bevs.gt(0).sum(tch::Kind::Int64)).unwrap() > 1000 * samples.len() as i64 / 10);
    // With the camera-shift twins: 2N rows, row i + N is frame i seen from the shifted camera, its waypoints moved
    // by the augmentation recorded in that frame's measurements.
    let n = samples.len() as i64;
    let twins = SampleSet::build_with(&routes, [128, 512], 2, "test", true).unwrap();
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
    // Each sample's situation, frame k's from measurements/{SKIP_FIRST + k}: the flags read here by hand, in the
    // reader's order (a red light first, then a vehicle, a stop sign, a walker).
    for (k, s) in samples.iter().enumerate() {
        let m = measurement(SKIP_FIRST + k);
        let hazard = ["light_hazard", "vehicle_hazard", "stop_sign_hazard", "walker_hazard"].into_iter().find(|h| m[*h] == true);
        assert_eq!((s.situation.hazard, s.situation.junction), (hazard, m["junction"] == true), "frame {k}");
    }
    // `--frame-stride 2`: every other sample, each with the very image and labels of the full read (the labels
    // still come from every saved frame), and each twin still after its own frame.
    let strided = endfuser::dataset::reader::Route { stride: 2, ..routes[0].clone() };
    let half = load_route(&strided).unwrap();
    assert_eq!(half.len(), samples.len().div_ceil(2));
    for (h, s) in half.iter().zip(samples.iter().step_by(2)) {
        assert_eq!((h.rgb.as_raw(), h.target_point, h.speed, h.waypoints), (s.rgb.as_raw(), s.target_point, s.speed, s.waypoints));
    }
    let half_twins = SampleSet::build_with(&[strided], [128, 512], 2, "test", true).unwrap();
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
fn a_collection_is_reproducible_from_its_seeds() {
    // What the recipe relies on for "collecting again gives the same data": the same seeds give the same dataset,
    // byte for byte.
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
}
