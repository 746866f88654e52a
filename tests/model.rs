//! Model structure and weight-file tests: TF++ names and shapes, strict loading, reproducible sampling, and the
//! candidate batch sharing one memory.
use endfuser::model::{command_one_hot, Config, DdimSampler, Model, WeightsError};
use std::path::Path;
use tch::{Device, Kind, Tensor};

mod common;
use common::torch_rng_lock;

/// (key, shape, dtype) rows of the TF++ backbone state dict (a copy of ../shared/reference's file).
fn tfpp_keys() -> Vec<(String, Vec<i64>, Kind)> {
    let text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/tfpp_backbone_state_dict.tsv")).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let c: Vec<&str> = l.split('\t').collect();
            let shape = c[1].trim_matches(['[', ']']).split(',').filter(|s| !s.trim().is_empty()).map(|s| s.trim().parse().unwrap()).collect();
            let kind = if c[3] == "int64" { Kind::Int64 } else { Kind::Float };
            (c[0].to_string(), shape, kind)
        })
        .collect()
}

/// A TF++-named backbone file with the TSV's shapes and deterministic values.
fn write_tfpp_file(path: &Path, skip: Option<&str>, extra: Option<&str>) {
    let mut named: Vec<(String, Tensor)> = tfpp_keys()
        .into_iter()
        .filter(|(k, _, _)| Some(k.as_str()) != skip)
        .map(|(k, shape, kind)| {
            let t = if kind == Kind::Int64 { Tensor::zeros(shape.as_slice(), (kind, Device::Cpu)) } else { Tensor::full(shape.as_slice(), 0.01, (kind, Device::Cpu)) };
            (k, t)
        })
        .collect();
    if let Some(e) = extra {
        named.push((e.to_string(), Tensor::zeros([3], (Kind::Float, Device::Cpu))));
    }
    Tensor::write_safetensors(&named, path).unwrap();
}

#[test]
fn tfpp_backbone_names_shapes_and_parameter_count() {
    let _rng = torch_rng_lock();
    let model = Model::new_init(&Config::tfpp(), Device::Cpu, 0).unwrap();
    // tfpp.md: backbone total 106,262,148 trainable parameters (+ BatchNorm buffers).
    assert_eq!(model.num_params("backbone."), 106_262_148);
    let vars = model.vs.variables();
    let keys = tfpp_keys();
    assert_eq!(keys.len(), 1146);
    for (k, shape, kind) in &keys {
        let v = vars.get(&format!("backbone.{k}")).unwrap_or_else(|| panic!("model has no backbone.{k}"));
        assert_eq!(&v.size(), shape, "{k}");
        assert_eq!(v.kind(), *kind, "{k}");
    }
    let n_backbone = vars.keys().filter(|k| k.starts_with("backbone.")).count();
    assert_eq!(n_backbone, keys.len(), "no backbone variable outside the TF++ state dict");
}

#[test]
fn tfpp_backbone_file_loads_strictly_and_errors_name_tensors() {
    let _rng = torch_rng_lock();
    let dir = tempfile::tempdir().unwrap();
    let mut model = Model::new_init(&Config::tfpp(), Device::Cpu, 0).unwrap();
    let good = dir.path().join("tfpp_backbone.safetensors");
    write_tfpp_file(&good, None, None);
    model.load_backbone(&good).expect("a file with exactly the TSV's names loads");
    let w = model.vs.variables()["backbone.transformers.3.blocks.1.attn.proj.weight"].shallow_clone();
    assert!((w - 0.01).abs().max().double_value(&[]) < 1e-9, "values were copied in");

    let missing = "lidar_encoder.s3.b7.se.fc2.bias";
    let bad = dir.path().join("missing_one.safetensors");
    write_tfpp_file(&bad, Some(missing), Some("head.not_ours"));
    let err = model.load_backbone(&bad).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, WeightsError::Mismatch { .. }));
    assert!(msg.contains("missing_one.safetensors"), "names the file: {msg}");
    assert!(msg.contains(missing), "names the missing tensor: {msg}");
    assert!(msg.contains("head.not_ours"), "names the unexpected tensor: {msg}");

    // Shape mismatch and NaN are reported by name too.
    let mut named: Vec<(String, Tensor)> = Tensor::read_safetensors(&good).unwrap();
    for (k, t) in named.iter_mut() {
        if k == "c5_conv.bias" {
            *t = Tensor::zeros([63], (Kind::Float, Device::Cpu));
        }
        if k == "up_conv4.weight" {
            *t = t.fill(f64::NAN);
        }
    }
    let odd = dir.path().join("odd.safetensors");
    Tensor::write_safetensors(&named, &odd).unwrap();
    let msg = model.load_backbone(&odd).unwrap_err().to_string();
    assert!(msg.contains("c5_conv.bias: model [64], file [63]"), "{msg}");
    assert!(msg.contains("up_conv4.weight") && msg.contains("NaN"), "{msg}");
}

#[test]
fn tfpp_forward_shapes() {
    let _rng = torch_rng_lock();
    let model = Model::new_init(&Config::tfpp(), Device::Cpu, 0).unwrap();
    let image = Tensor::rand([1, 3, 256, 1024], (Kind::Float, Device::Cpu)) * 255.0;
    let lidar = Tensor::rand([1, 1, 256, 256], (Kind::Float, Device::Cpu));
    let tp = Tensor::from_slice(&[10.0f32, -2.0]).view([1, 2]);
    let sp = Tensor::from_slice(&[3.0f32]).view([1, 1]);
    tch::no_grad(|| {
        let enc = model.net.encode(&image, &lidar, &tp, &sp, &command_one_hot(&[1], Device::Cpu));
        let b = &enc.backbone;
        let img_hw = [[64, 256], [32, 128], [16, 64], [8, 32]];
        let lid_hw = [[64, 64], [32, 32], [16, 16], [8, 8]];
        for (i, c) in [72i64, 216, 576, 1512].iter().enumerate() {
            assert_eq!(b.stage_image[i].size(), vec![1, *c, img_hw[i][0], img_hw[i][1]]);
            assert_eq!(b.stage_lidar[i].size(), vec![1, *c, lid_hw[i][0], lid_hw[i][1]]);
        }
        assert_eq!(b.lidar_features.size(), vec![1, 1512, 8, 8]);
        assert_eq!(b.image_grid.size(), vec![1, 1512, 8, 32]);
        assert_eq!(model.net.backbone.bev_features(&b.lidar_features).unwrap().size(), vec![1, 64, 64, 64]);
        // 64 BEV tokens + target point + speed; the step token joins per DDIM step.
        assert_eq!(enc.memory.tokens.size(), vec![1, 66, 256]);
        let sampler = DdimSampler::new(&model.net.schedule, 2, 0.0, true).unwrap();
        let c = model.net.sample(&enc.memory, 4, &sampler, None);
        assert_eq!(c.size(), vec![4, 8, 2]);
    });
}

/// TF++'s extra-sensor token: with `use_discrete_command` the speed token reads [speed, 6-way one-hot] and only
/// it changes with the command; without, the command is ignored bit for bit. The switch is in the sidecar only
/// when on, so sidecars written before it existed still describe their models.
#[test]
fn the_command_enters_the_speed_token_only_when_the_model_has_it() {
    let _rng = torch_rng_lock();
    let (img, lid, tp, sp) = lite_inputs();
    let memory = |m: &Model, code: i64| tch::no_grad(|| m.net.encode(&img, &lid, &tp, &sp, &command_one_hot(&[code], Device::Cpu)).memory.tokens);
    let plain = Model::new_init(&Config::lite(), Device::Cpu, 5).unwrap();
    assert!(memory(&plain, 1).equal(&memory(&plain, 2)));
    assert_eq!(plain.vs.variables()["cond.speed_mlp.0.weight"].size(), vec![96, 1]);
    let mut cfg = Config::lite();
    cfg.denoiser.use_discrete_command = true;
    let with = Model::new_init(&cfg, Device::Cpu, 5).unwrap();
    assert_eq!(with.vs.variables()["cond.speed_mlp.0.weight"].size(), vec![96, 7]);
    let (left, right, void, follow) = (memory(&with, 1), memory(&with, 2), memory(&with, -1), memory(&with, 4));
    // Tokens 0..64 are the BEV grid, 64 the target point, 65 the speed (+ command) token.
    assert!(left.narrow(1, 0, 65).equal(&right.narrow(1, 0, 65)));
    assert!((left.narrow(1, 65, 1) - right.narrow(1, 65, 1)).abs().max().double_value(&[]) > 1e-4);
    assert!(void.equal(&follow), "VOID is coded as LANEFOLLOW");
    assert!(!serde_yaml::to_string(&Config::lite()).unwrap().contains("use_discrete_command"));
    assert!(serde_yaml::to_string(&Config::tfpp()).unwrap().contains("use_discrete_command: true"));
}

fn lite_inputs() -> (Tensor, Tensor, Tensor, Tensor) {
    tch::manual_seed(11);
    (
        Tensor::rand([1, 3, 128, 512], (Kind::Float, Device::Cpu)) * 255.0,
        (Tensor::rand([1, 1, 256, 256], (Kind::Float, Device::Cpu)) * 5.0).floor() / 5.0,
        Tensor::from_slice(&[15.0f32, 3.0]).view([1, 2]),
        Tensor::from_slice(&[4.0f32]).view([1, 1]),
    )
}

#[test]
fn same_seed_same_candidates_on_cpu() {
    let _rng = torch_rng_lock();
    let model = Model::new_init(&Config::lite(), Device::Cpu, 5).unwrap();
    let (img, lid, tp, sp) = lite_inputs();
    let sampler = DdimSampler::new(&model.net.schedule, 2, 0.0, true).unwrap();
    let run = |seed: i64| {
        tch::no_grad(|| {
            let enc = model.net.encode(&img, &lid, &tp, &sp, &command_one_hot(&[4], Device::Cpu));
            tch::manual_seed(seed);
            model.net.sample(&enc.memory, 128, &sampler, None)
        })
    };
    let (a, b, c) = (run(1), run(1), run(2));
    assert!(a.equal(&b), "same seed → bit-identical candidates");
    assert!(!a.equal(&c), "different seed → different candidates");
    // Two models built from the same init seed are identical too.
    let again = Model::new_init(&Config::lite(), Device::Cpu, 5).unwrap();
    for (k, v) in model.vs.variables() {
        assert!(v.equal(&again.vs.variables()[&k]), "{k}");
    }
}

#[test]
fn candidates_share_one_memory_and_do_not_interact() {
    let _rng = torch_rng_lock();
    let model = Model::new_init(&Config::lite(), Device::Cpu, 5).unwrap();
    let (img, lid, tp, sp) = lite_inputs();
    let sampler = DdimSampler::new(&model.net.schedule, 4, 0.0, true).unwrap();
    tch::no_grad(|| {
        let enc = model.net.encode(&img, &lid, &tp, &sp, &command_one_hot(&[4], Device::Cpu));
        // The memory is per frame, not per candidate.
        assert_eq!(enc.memory.tokens.size()[0], 1);
        tch::manual_seed(3);
        let noise = Tensor::randn([64, 8, 2], (Kind::Float, Device::Cpu));
        let all = model.net.sample(&enc.memory, 64, &sampler, Some(&noise));
        // Sampling each candidate alone gives the same trajectory: the batch is N independent chains.
        for i in [0i64, 17, 63] {
            let one = model.net.sample(&enc.memory, 1, &sampler, Some(&noise.narrow(0, i, 1)));
            let d = (one - all.narrow(0, i, 1)).abs().max().double_value(&[]);
            assert!(d < 1e-4, "candidate {i} differs by {d} m when sampled alone");
        }
    });
}

#[test]
fn weights_roundtrip_with_yaml_sidecar() {
    let _rng = torch_rng_lock();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("lite.safetensors");
    let a = Model::new_init(&Config::lite(), Device::Cpu, 9).unwrap();
    a.save(&path).unwrap();
    assert!(dir.path().join("lite.yaml").exists());
    let b = Model::load(&path, Device::Cpu).unwrap();
    assert_eq!(b.net.config(), &Config::lite());
    for (k, v) in a.vs.variables() {
        assert!(v.equal(&b.vs.variables()[&k]), "{k}");
    }
    // A config that does not match the file fails with the tensors named.
    let mut cfg = Config::lite();
    cfg.denoiser.n_layers = 3;
    std::fs::write(dir.path().join("lite.yaml"), serde_yaml::to_string(&cfg).unwrap()).unwrap();
    let msg = Model::load(&path, Device::Cpu).unwrap_err().to_string();
    assert!(msg.contains("denoiser.layers.2.linear1.weight"), "{msg}");
    // A config with an unknown key fails naming the file.
    std::fs::write(dir.path().join("lite.yaml"), "name: lite\nbogus: 1\n").unwrap();
    let msg = Model::load(&path, Device::Cpu).unwrap_err().to_string();
    assert!(msg.contains("lite.yaml"), "{msg}");
}

#[test]
fn per_waypoint_ranges_normalise_each_waypoint_by_its_own_range() {
    let _rng = torch_rng_lock();
    let cfg = Config::preset("lite_wpnorm").unwrap();
    let model = Model::new_init(&cfg, Device::Cpu, 3).unwrap();
    // By hand: waypoint k spans x ∈ [−1, 2(k+1)+1] and |y| ≤ 1.5 + 8.5k/7, so its x_max, y_min corner is (1, −1)
    // for every k, and (3.5, 0.75) at k = 1 (x ∈ [−1, 5]) is ((3.5 − 2)/3, 0.75/(1.5 + 8.5/7)) = (0.5, 0.2763…).
    let corners: Vec<f32> = (0..8).flat_map(|k| [2.0 * (k + 1) as f32 + 1.0, -(1.5 + 8.5 * k as f32 / 7.0)]).collect();
    let t = Tensor::from_slice(&corners).view([1, 8, 2]);
    let n = model.net.normalize(&t);
    assert!((n.narrow(2, 0, 1) - 1.0).abs().max().double_value(&[]) < 1e-6, "{n}");
    assert!((n.narrow(2, 1, 1) + 1.0).abs().max().double_value(&[]) < 1e-6, "{n}");
    let mut pt = vec![0f32; 16];
    pt[2] = 3.5;
    pt[3] = 0.75;
    let n = model.net.normalize(&Tensor::from_slice(&pt).view([1, 8, 2]));
    let got = [n.double_value(&[0, 1, 0]), n.double_value(&[0, 1, 1])];
    let want = [0.5, 0.75 / (1.5 + 8.5 / 7.0)];
    assert!((got[0] - want[0]).abs() < 1e-6 && (got[1] - want[1]).abs() < 1e-6, "{got:?} vs {want:?}");
    // The global range of `lite`: x ∈ [−4, 28], y ∈ [−16, 16], the same for all waypoints.
    let lite = Model::new_init(&Config::lite(), Device::Cpu, 3).unwrap();
    let n = lite.net.normalize(&Tensor::from_slice(&pt).view([1, 8, 2]));
    assert!((n.double_value(&[0, 1, 0]) - (3.5 - 12.0) / 16.0).abs() < 1e-6 && (n.double_value(&[0, 1, 1]) - 0.75 / 16.0).abs() < 1e-6);
    assert!((n.double_value(&[0, 5, 0]) + 0.75).abs() < 1e-6, "a zero waypoint is (0 − 12)/16 at every k");
    // denormalize undoes it.
    let back = model.net.denormalize(&model.net.normalize(&t));
    assert!((back - &t).abs().max().double_value(&[]) < 1e-5);
}

#[test]
fn per_waypoint_ranges_survive_the_sidecar_and_are_checked() {
    let _rng = torch_rng_lock();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("w.safetensors");
    Model::new_init(&Config::lite_wpnorm(), Device::Cpu, 9).unwrap().save(&path).unwrap();
    assert_eq!(Model::load(&path, Device::Cpu).unwrap().net.config(), &Config::lite_wpnorm());
    // The field is written when set, and `lite`'s sidecar stays as every file before it (without the field).
    let yaml = std::fs::read_to_string(dir.path().join("w.yaml")).unwrap();
    assert!(yaml.contains("waypoint_ranges"));
    assert!(!serde_yaml::to_string(&Config::lite()).unwrap().contains("waypoint_ranges"), "lite's sidecar is unchanged");
    let mut cfg = Config::lite_wpnorm();
    cfg.diffusion.waypoint_ranges.pop();
    assert!(cfg.validate().unwrap_err().contains("7 rows but there are 8 waypoints"));
    let mut cfg = Config::lite_wpnorm();
    cfg.diffusion.waypoint_ranges[3] = [1.0, 1.0, -1.0, 1.0];
    assert!(cfg.validate().unwrap_err().contains("waypoint_ranges[3]"));
}
