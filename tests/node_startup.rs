//! Start-up failures of the node: bad weights or params stop it with a non-zero exit and a message naming the file
//! and the offending tensor or parameter. All of these fail before any DDS participant exists.
use std::process::Command;

fn node(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_endfuser_node")).arg("--ros-args").args(args).env("RUST_LOG", "error").output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned() + &String::from_utf8_lossy(&out.stdout))
}

#[test]
fn bad_weights_and_params_stop_start_up_with_names() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, msg) = node(&["-p", "weights:=/nonexistent/lite.safetensors"]);
    assert!(!ok && msg.contains("/nonexistent/lite.safetensors"), "{msg}");

    // A weights file missing one tensor.
    let w = dir.path().join("lite.safetensors");
    let m = endfuser::model::Model::new_init(&endfuser::model::Config::lite(), tch::Device::Cpu, 0).unwrap();
    m.save(&w).unwrap();
    let kept: Vec<(String, tch::Tensor)> = tch::Tensor::read_safetensors(&w).unwrap().into_iter().filter(|(k, _)| k != "denoiser.head.bias").collect();
    tch::Tensor::write_safetensors(&kept, &w).unwrap();
    let (ok, msg) = node(&["-p", &format!("weights:={}", w.display())]);
    assert!(!ok && msg.contains("lite.safetensors") && msg.contains("denoiser.head.bias"), "{msg}");

    let p = dir.path().join("bad.yaml");
    std::fs::write(&p, "/**:\n  ros__parameters:\n    num_candidats: 64\n").unwrap();
    let (ok, msg) = node(&["--params-file", p.to_str().unwrap()]);
    assert!(!ok && msg.contains("bad.yaml") && msg.contains("num_candidats"), "{msg}");

    let (ok, msg) = node(&["-p", "selection:=best"]);
    assert!(!ok && msg.contains("selection"), "{msg}");
    let (ok, msg) = node(&["-p"]);
    assert!(!ok && msg.contains("-p"), "{msg}");
}
