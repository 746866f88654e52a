//! End to end through the pipeline and the CLI: a frame of the generated scene in, a plan out; bad input is an
//! error, never a panic, and the pipeline keeps working after it.
mod common;
use common::torch_rng_lock;
use endfuser::frames::XyRos;
use endfuser::model::{Config, Model};
use endfuser::pipeline::{Pipeline, PipelineError, SamplingConfig, SensorFrame};
use endfuser::planning::{PlanningConfig, RoadOption};
use endfuser::preprocess::{CloudView, Encoding, ImageView, LidarConfig, PreprocessError};
use endfuser::preprocess::lidar;
use endfuser::scene;
use std::process::Command;

/// Untrained weights from seed 0, built under the generator lock: `seeded_sampling_is_the_same_in_parallel_threads`
/// compares three models built here.
fn pipeline() -> Pipeline {
    let model = {
        let _rng = torch_rng_lock();
        Model::new_init(&Config::lite(), tch::Device::Cpu, 0).unwrap()
    };
    Pipeline::new(model, SamplingConfig { num_candidates: 128, ddim_steps: 2, eta: 0.0, seed: Some(0) }, LidarConfig::default(), PlanningConfig::default()).unwrap()
}

/// The generated scene's camera image and LiDAR sweep, packed as the node receives them.
struct SceneData {
    image: Vec<u8>,
    pts: Vec<[f32; 4]>,
    cloud: Vec<u8>,
    fields: Vec<endfuser::preprocess::PointField>,
}

impl SceneData {
    fn new() -> Self {
        let pts = scene::lidar_xyzi(20_000);
        Self { image: scene::camera_bgra(), cloud: lidar::pack_xyzi(&pts), pts, fields: lidar::xyzi_fields() }
    }

    fn frame(&self, target: XyRos, speed: f64) -> SensorFrame<'_> {
        SensorFrame {
            image: ImageView { width: scene::WIDTH, height: scene::HEIGHT, step: scene::WIDTH * 4, encoding: Encoding::Bgra8, data: &self.image },
            cloud: CloudView::unorganized(&self.fields, 16, &self.cloud),
            pose: None,
            target,
            speed,
            command: RoadOption::LaneFollow,
            stamp_s: None,
        }
    }
}

#[test]
fn scene_frame_plans_and_bad_input_is_an_error() {
    let data = SceneData::new();
    let (image, pts, fields) = (&data.image, &data.pts, &data.fields);
    let good = data.frame(XyRos { x: 25.0, y: 0.0 }, 3.0);
    let mut p = pipeline();
    let r = p.run(&good).unwrap();
    assert_eq!(r.candidates.len(), 128);
    assert_eq!(r.plan.speeds.len(), 128);
    // Ground rings are below the split height; only the car and the poles inside ±32 m are binned.
    assert_eq!(r.cloud.points_in, pts.len());
    let expect = pts.iter().filter(|p| p[2] + 2.5 > 0.2 && p[0].abs() <= 32.0 && p[1].abs() <= 32.0).count();
    assert_eq!(r.cloud.binned, expect);

    let short = &image[..image.len() - 1];
    let e = p.run(&SensorFrame { image: ImageView { data: short, ..good.image }, ..good }).unwrap_err();
    assert!(matches!(e, PipelineError::Image(PreprocessError::DataTooShort { .. })), "{e}");
    let e = p.run(&SensorFrame { speed: f64::NAN, ..good }).unwrap_err();
    assert!(matches!(e, PipelineError::NonFinite("ego speed")), "{e}");
    let e = p.run(&SensorFrame { target: XyRos { x: f32::INFINITY, y: 0.0 }, ..good }).unwrap_err();
    assert!(matches!(e, PipelineError::NonFinite("target point")), "{e}");
    let e = p.run(&SensorFrame { cloud: CloudView { fields: &fields[..2], ..good.cloud }, ..good }).unwrap_err();
    assert!(matches!(e, PipelineError::Cloud(PreprocessError::MissingField("z"))), "{e}");
    // ... and the next good frame still plans.
    assert_eq!(p.run(&good).unwrap().candidates.len(), 128);
}

#[test]
fn cli_infer_writes_rep103_json_and_runs_in_a_clean_shell() {
    let bin = env!("CARGO_BIN_EXE_endfuser");
    // No LD_LIBRARY_PATH, no venv on PATH: the rpath must find libtorch.
    let help = Command::new(bin).arg("--help").env_clear().output().unwrap();
    assert!(help.status.success(), "{}", String::from_utf8_lossy(&help.stderr));
    let dir = tempfile::tempdir().unwrap();
    let st = Command::new(bin).args(["scene", "--out-dir"]).arg(dir.path()).env_clear().status().unwrap();
    assert!(st.success());
    let out = dir.path().join("plan.json");
    let st = Command::new(bin)
        .args(["infer", "--init-random", "lite", "--target", "20,-3", "--speed", "2", "--candidates", "16", "--selection", "medoid", "--lambda", "none"])
        .arg("--image")
        .arg(dir.path().join("camera.png"))
        .arg("--points")
        .arg(dir.path().join("lidar.bin"))
        .arg("-o")
        .arg(&out)
        .env_clear()
        .status()
        .unwrap();
    assert!(st.success());
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let cands = j["candidates"].as_array().unwrap();
    assert_eq!(cands.len(), 16);
    assert_eq!(cands[0].as_array().unwrap().len(), 8);
    let sel = j["selected_index"].as_u64().unwrap() as usize;
    assert_eq!(j["chosen"], cands[sel], "the chosen trajectory is the selected candidate");
    assert_eq!(j["safety_brake"], false);
    // Yaws are reported in REP-103: positive = left, i.e. the same sign as atan2(y_ros, x) of the aim point.
    assert!(j["frame"].as_str().unwrap().contains("REP-103"));
    assert_eq!(j["speeds"].as_array().unwrap().len(), 16);
}

/// The candidates of three consecutive frames of the generated scene.
fn three_frames(p: &mut Pipeline) -> Vec<Vec<[[f32; 2]; 8]>> {
    let data = SceneData::new();
    let frame = data.frame(XyRos { x: 25.0, y: -4.0 }, 4.0);
    (0..3).map(|_| p.run(&frame).unwrap().candidates).collect()
}

#[test]
fn seeded_sampling_is_the_same_in_parallel_threads() {
    // `sim eval --jobs 2` runs one pipeline per route in parallel threads. Their noise must not come from
    // libtorch's process-wide generator, where one thread's reseed lands between the other's seed and draw.
    let serial = three_frames(&mut pipeline());
    assert!(serial[0] != serial[1], "frame i draws with seed + i");
    // The (untrained) weights come from libtorch's generator: made here, before the threads start.
    let pipelines = [pipeline(), pipeline()];
    let done = std::sync::atomic::AtomicBool::new(false);
    let parallel: Vec<_> = std::thread::scope(|s| {
        // A third thread keeps reseeding and drawing from the global generator meanwhile.
        s.spawn(|| {
            let mut i = 0;
            while !done.load(std::sync::atomic::Ordering::Relaxed) {
                tch::manual_seed(i);
                let _ = tch::Tensor::randn([4096], (tch::Kind::Float, tch::Device::Cpu));
                i += 1;
            }
        });
        let runs: Vec<_> = pipelines.into_iter().map(|mut p| s.spawn(move || three_frames(&mut p))).collect();
        let out = runs.into_iter().map(|h| h.join().unwrap()).collect();
        done.store(true, std::sync::atomic::Ordering::Relaxed);
        out
    });
    for p in &parallel {
        assert!(p == &serial, "bit-identical candidates in every thread");
    }
}

/// A candidate count past the bound is refused before anything is allocated, and the pipeline keeps its sampling.
#[test]
fn candidate_counts_past_the_bound_are_refused() {
    let mut p = pipeline();
    for n in [0, endfuser::pipeline::MAX_CANDIDATES + 1, 2_000_000_000] {
        let e = p.set_sampling(SamplingConfig { num_candidates: n, ddim_steps: 2, eta: 0.0, seed: Some(0) }).unwrap_err();
        assert!(matches!(e, PipelineError::Candidates(m) if m == n), "{e}");
        assert_eq!(p.sampling().num_candidates, 128);
    }
}
