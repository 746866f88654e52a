//! What the trainer's own AdamW (`endfuser::train::adamw`, whose moments are saved for `--resume`) costs per step
//! against libtorch's `nn::AdamW`, on a model's weights; median and p90 over the runs, in ms per optimiser step.
//!
//!     cargo run --release --example adamw_bench -- [weights.safetensors] [runs]
//!
//! The gradient is that of Σ w² over every weight (one cheap backward), so the table is the update alone; a
//! training step of the `lite` model on this CPU is ~700 ms.
use anyhow::Result;
use endfuser::model::Model;
use endfuser::planning::quantile_sorted;
use endfuser::train::adamw::{self, AdamW};
use std::path::Path;
use std::time::Instant;
use tch::{nn, Device, Kind, Tensor};

fn quantiles(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (quantile_sorted(&v, 0.5), quantile_sorted(&v, 0.9))
}

fn squares(vs: &nn::VarStore) -> Tensor {
    vs.trainable_variables().iter().map(|w| w.square().sum(Kind::Float)).fold(Tensor::zeros([], (Kind::Float, Device::Cpu)), |a, b| a + b)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let weights = args.first().map_or("weights/lite.safetensors", String::as_str);
    let runs: usize = args.get(1).map_or(Ok(50), |r| r.parse())?;
    let ours_model = Model::load(Path::new(weights), Device::Cpu)?;
    let theirs_model = Model::load(Path::new(weights), Device::Cpu)?;
    let params: i64 = ours_model.vs.trainable_variables().iter().map(|t| t.numel() as i64).sum();
    let mut ours = AdamW::new(&ours_model.vs, 1e-6, 0.01);
    let mut theirs = adamw::libtorch(&theirs_model.vs, 1e-6, 0.01)?;
    let (mut t_ours, mut t_theirs) = (vec![], vec![]);
    for i in 0..runs + 5 {
        ours.zero_grad();
        squares(&ours_model.vs).backward();
        let t = Instant::now();
        ours.step();
        let a = t.elapsed().as_secs_f64() * 1e3;
        theirs.zero_grad();
        squares(&theirs_model.vs).backward();
        let t = Instant::now();
        theirs.step();
        let b = t.elapsed().as_secs_f64() * 1e3;
        if i >= 5 {
            t_ours.push(a);
            t_theirs.push(b);
        }
    }
    println!("{weights}: {} trainable tensors, {params} weights, {runs} steps after 5 warm-up steps, {} threads\n", ours_model.vs.trainable_variables().len(), tch::get_num_threads());
    println!("| optimiser | median ms / step | p90 ms / step |\n|---|---:|---:|");
    for (name, t) in [("endfuser::train::adamw::AdamW (state saved)", t_ours), ("tch nn::AdamW (libtorch)", t_theirs)] {
        let (m, p) = quantiles(t);
        println!("| {name} | {m:.2} | {p:.2} |");
    }
    Ok(())
}
