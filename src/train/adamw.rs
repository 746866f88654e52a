//! AdamW with amsgrad (TF++'s optimiser) whose moments can be saved and restored, so that `endfuser train --resume`
//! continues the run it stopped instead of restarting Adam from zero moments. tch's `nn::AdamW` keeps its state
//! inside libtorch, where it cannot be read: a resumed run then took full-size steps (Adam's first steps are ~lr per
//! weight whatever the gradient) and lost an epoch's progress (minADE 0.376 → 0.511 m in the epoch after a
//! resume, docs/experiments.md).
//!
//! The update is libtorch's `AdamW::step` (torch/csrc/api/src/optim/adamw.cpp), with the scalings folded into
//! fewer in-place ops; it agrees with `nn::AdamW` to rounding (`tests` checks the two against each other), not bit
//! for bit, since tch has no `add_(alpha)` / `addcdiv_(value)`.
use anyhow::{bail, Context, Result};
use std::path::Path;
use tch::{nn, Kind, Tensor};

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPS: f64 = 1e-8;

/// libtorch's `nn::AdamW` with the same settings as [`AdamW::new`] (the trainer's `--libtorch-adamw`, and what the
/// tests and `examples/adamw_bench` compare against).
pub fn libtorch(vs: &nn::VarStore, lr: f64, weight_decay: f64) -> Result<nn::Optimizer> {
    use nn::OptimizerConfig;
    Ok(nn::AdamW { beta1: BETA1, beta2: BETA2, wd: weight_decay, eps: EPS, amsgrad: true }.build(vs, lr)?)
}

/// One trainable weight and its moments.
struct Slot {
    name: String,
    param: Tensor,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
    max_exp_avg_sq: Tensor,
}

/// AdamW (decoupled weight decay) with amsgrad over every trainable variable of a VarStore.
pub struct AdamW {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Optimiser steps taken (Adam's bias correction counts them).
    pub step: i64,
    slots: Vec<Slot>,
}

impl AdamW {
    /// Zero moments for every variable of `vs` that requires a gradient, in name order. β₁ 0.9, β₂ 0.999, ε 1e-8:
    /// PyTorch's defaults, which TF++ keeps.
    pub fn new(vs: &nn::VarStore, lr: f64, weight_decay: f64) -> Self {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let slots = vars
            .into_iter()
            .map(|(name, param)| {
                let z = || param.zeros_like().detach();
                Slot { exp_avg: z(), exp_avg_sq: z(), max_exp_avg_sq: z(), name, param }
            })
            .collect();
        Self { lr, beta1: BETA1, beta2: BETA2, eps: EPS, weight_decay, step: 0, slots }
    }

    pub fn zero_grad(&mut self) {
        for s in &mut self.slots {
            let mut g = s.param.grad();
            if g.defined() {
                let _ = g.detach_().zero_();
            }
        }
    }

    /// One update from the gradients in the variables' `.grad`; weights without a gradient are left alone, as
    /// libtorch does.
    pub fn step(&mut self) {
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        let step_size = self.lr / bc1;
        tch::no_grad(|| {
            for s in &mut self.slots {
                let g = s.param.grad();
                if !g.defined() {
                    continue;
                }
                // In place, with two temporaries per weight (g², the denominator); β m + (1 − β) g as a lerp.
                let _ = s.param.g_mul_scalar_(1.0 - self.lr * self.weight_decay);
                let _ = s.exp_avg.lerp_(&g, 1.0 - self.beta1);
                let _ = s.exp_avg_sq.lerp_(&g.square(), 1.0 - self.beta2);
                let _ = s.max_exp_avg_sq.maximum_out(&s.max_exp_avg_sq, &s.exp_avg_sq);
                // p − step_size · m / d  =  p + m / (d / −step_size)
                let mut denom = s.max_exp_avg_sq.sqrt();
                let _ = denom.g_div_scalar_(bc2.sqrt()).g_add_scalar_(self.eps).g_div_scalar_(-step_size);
                let _ = s.param.addcdiv_(&s.exp_avg, &denom);
            }
        });
    }

    /// `zero_grad`, backward, `step`.
    pub fn backward_step(&mut self, loss: &Tensor) {
        self.zero_grad();
        loss.backward();
        self.step();
    }

    /// The moments and step count as safetensors: `<weight>.exp_avg`, `.exp_avg_sq`, `.max_exp_avg_sq`, and `step`.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut named: Vec<(String, Tensor)> = vec![("step".into(), Tensor::from_slice(&[self.step]))];
        for s in &self.slots {
            for (what, t) in [("exp_avg", &s.exp_avg), ("exp_avg_sq", &s.exp_avg_sq), ("max_exp_avg_sq", &s.max_exp_avg_sq)] {
                named.push((format!("{}.{what}", s.name), t.shallow_clone()));
            }
        }
        Tensor::write_safetensors(&named, path).with_context(|| format!("writing {}", path.display()))
    }

    /// Restore what [`AdamW::save`] wrote; an error names the file and the missing or misshapen tensor.
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let file = path.display();
        let tensors: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(path).with_context(|| format!("reading optimiser state {file}"))?.into_iter().collect();
        let get = |name: &str| tensors.get(name).with_context(|| format!("{file}: no tensor `{name}` (saved for another model?)"));
        let step = get("step")?;
        if step.kind() != Kind::Int64 || step.numel() != 1 {
            bail!("{file}: `step` must be one int64, is {:?} {:?}", step.kind(), step.size());
        }
        let step = step.int64_value(&[0]);
        for s in &mut self.slots {
            for (what, t) in [("exp_avg", &mut s.exp_avg), ("exp_avg_sq", &mut s.exp_avg_sq), ("max_exp_avg_sq", &mut s.max_exp_avg_sq)] {
                let name = format!("{}.{what}", s.name);
                let v = get(&name)?;
                if v.size() != t.size() || v.kind() != t.kind() {
                    bail!("{file}: `{name}` is {:?} {:?}, the model's weight is {:?} {:?}", v.kind(), v.size(), t.kind(), t.size());
                }
                tch::no_grad(|| t.copy_(v));
            }
        }
        let expected = 1 + 3 * self.slots.len();
        if tensors.len() != expected {
            bail!("{file}: {} tensors, this model's optimiser has {expected} (saved for another model?)", tensors.len());
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::Module;
    use tch::Device;

    /// A small net, with a variable that takes no gradient (as BatchNorm's running statistics), which AdamW must
    /// neither update nor decay.
    fn net(vs: &nn::VarStore) -> impl Module {
        let p = vs.root();
        let _ = p.ones_no_train("buffer", &[3]);
        nn::seq().add(nn::linear(&p / "a", 5, 7, Default::default())).add_fn(|x| x.tanh()).add(nn::linear(&p / "b", 7, 3, Default::default()))
    }

    /// Two VarStores holding the same net with the same weights.
    fn twins() -> (nn::VarStore, impl Module, nn::VarStore, impl Module) {
        let (va, mut vb) = (nn::VarStore::new(Device::Cpu), nn::VarStore::new(Device::Cpu));
        let (ma, mb) = (net(&va), net(&vb));
        vb.copy(&va).unwrap();
        (va, ma, vb, mb)
    }

    /// Batch `i` of a fixed sequence.
    fn loss(m: &impl Module, i: i64) -> Tensor {
        let x = Tensor::from_slice(&(0..20).map(|k| ((k * 7 + i * 3) % 11) as f32 / 5.0 - 1.0).collect::<Vec<_>>()).view([4, 5]);
        (m.forward(&x) - 0.5).square().mean(Kind::Float)
    }

    fn weights(vs: &nn::VarStore) -> Vec<(String, Vec<f32>)> {
        let mut v: Vec<(String, Vec<f32>)> = vs.variables().into_iter().map(|(n, t)| (n, Vec::try_from(t.flatten(0, -1)).unwrap())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    #[test]
    fn matches_libtorch_adamw_with_amsgrad() {
        let (va, ma, vb, mb) = twins();
        let before = weights(&va);
        let mut ours = AdamW::new(&va, 3e-2, 0.01);
        let mut theirs = libtorch(&vb, 3e-2, 0.01).unwrap();
        for i in 0..30 {
            ours.backward_step(&loss(&ma, i));
            theirs.backward_step(&loss(&mb, i));
        }
        let (after, libtorch) = (weights(&va), weights(&vb));
        for ((name, a), (_, b)) in after.iter().zip(&libtorch) {
            let d = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
            assert!(d < 1e-6, "{name}: differs from libtorch's AdamW by {d}");
        }
        // Every trainable weight moved (a step that did nothing would match too); the buffer did not.
        for ((name, a), (_, b)) in before.iter().zip(&after) {
            let moved = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
            assert_eq!(name == "buffer", moved == 0.0, "{name} moved by {moved}");
        }
    }

    #[test]
    fn saved_and_restored_moments_continue_the_run_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let (va, ma, vb, mb) = twins();
        let mut straight = AdamW::new(&va, 1e-2, 0.01);
        let mut first = AdamW::new(&vb, 1e-2, 0.01);
        for i in 0..10 {
            straight.backward_step(&loss(&ma, i));
            first.backward_step(&loss(&mb, i));
        }
        let path = dir.path().join("optimizer.safetensors");
        first.save(&path).unwrap();
        drop(first);
        let mut resumed = AdamW::new(&vb, 1e-2, 0.01);
        resumed.load(&path).unwrap();
        assert_eq!(resumed.step, 10);
        for i in 10..20 {
            straight.backward_step(&loss(&ma, i));
            resumed.backward_step(&loss(&mb, i));
        }
        assert_eq!(weights(&va), weights(&vb), "a resumed run must continue bit for bit");
        // Restarting from zero moments (what `nn::AdamW` forced) does not.
        let (vc, mc, vd, md) = twins();
        let (mut a, mut b) = (AdamW::new(&vc, 1e-2, 0.01), AdamW::new(&vd, 1e-2, 0.01));
        for i in 0..20 {
            if i == 10 {
                b = AdamW::new(&vd, 1e-2, 0.01);
            }
            a.backward_step(&loss(&mc, i));
            b.backward_step(&loss(&md, i));
        }
        assert_ne!(weights(&vc), weights(&vd));
    }

    #[test]
    fn loading_state_of_another_model_names_the_file_and_the_tensor() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("opt.safetensors");
        let vs = nn::VarStore::new(Device::Cpu);
        let _ = net(&vs);
        AdamW::new(&vs, 1e-3, 0.0).save(&path).unwrap();
        let other = nn::VarStore::new(Device::Cpu);
        let _ = nn::linear(&other.root() / "a", 5, 8, Default::default());
        let e = format!("{:#}", AdamW::new(&other, 1e-3, 0.0).load(&path).unwrap_err());
        assert!(e.contains("opt.safetensors") && e.contains("`a.bias.exp_avg` is Float [7]") && e.contains("[8]"), "{e}");
        let bigger = nn::VarStore::new(Device::Cpu);
        let _ = net(&bigger);
        let _ = bigger.root().zeros("c", &[2]);
        let e = format!("{:#}", AdamW::new(&bigger, 1e-3, 0.0).load(&path).unwrap_err());
        assert!(e.contains("opt.safetensors") && e.contains("no tensor `c.exp_avg`"), "{e}");
        let e = format!("{:#}", AdamW::new(&other, 1e-3, 0.0).load(&dir.path().join("missing.safetensors")).unwrap_err());
        assert!(e.contains("missing.safetensors"), "{e}");
    }
}
