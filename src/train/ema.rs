//! An exponential moving average of the weights, validated next to the raw ones and shipped when asked for.
use anyhow::{Context, Result};
use tch::{nn, Tensor};

/// An exponential moving average of a VarStore's weights, `shadow ← decay · shadow + (1 − decay) · weights` after
/// every optimiser step (Polyak averaging, as diffusion models are usually shipped). Starts as a copy.
pub struct Ema {
    pub decay: f64,
    /// (shadow, live) tensor pairs, matched by variable name.
    pairs: Vec<(Tensor, Tensor)>,
}

impl Ema {
    /// Track `live` in `shadow` (same variable names), copying `live` into `shadow` first unless `keep_shadow`.
    pub fn new(shadow: &nn::VarStore, live: &nn::VarStore, decay: f64, keep_shadow: bool) -> Result<Self> {
        let (sv, lv) = (shadow.variables(), live.variables());
        let mut names: Vec<&String> = lv.keys().collect();
        names.sort();
        let mut pairs = vec![];
        for n in names {
            let s = sv.get(n).with_context(|| format!("EMA: no shadow for `{n}`"))?;
            pairs.push((s.shallow_clone(), lv[n].shallow_clone()));
        }
        let ema = Self { decay, pairs };
        if !keep_shadow {
            tch::no_grad(|| ema.pairs.iter().for_each(|(s, l)| s.shallow_clone().copy_(l)));
        }
        Ok(ema)
    }

    pub fn update(&self) {
        tch::no_grad(|| {
            for (s, l) in &self.pairs {
                if s.is_floating_point() {
                    let _ = s.shallow_clone().lerp_(l, 1.0 - self.decay);
                } else {
                    s.shallow_clone().copy_(l);
                }
            }
        });
    }
}


#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn ema_starts_as_a_copy_and_moves_by_one_minus_decay_per_step() {
        let (live, shadow) = (nn::VarStore::new(Device::Cpu), nn::VarStore::new(Device::Cpu));
        let w = live.root().var("w", &[2], nn::Init::Const(0.0));
        tch::no_grad(|| w.shallow_clone().copy_(&Tensor::from_slice(&[1.0f32, 2.0])));
        let _ = shadow.root().var("w", &[2], nn::Init::Const(-7.0));
        let ema = Ema::new(&shadow, &live, 0.9, false).unwrap();
        let get = || Vec::<f32>::try_from(&shadow.variables()["w"]).unwrap();
        assert_eq!(get(), vec![1.0, 2.0], "starts as a copy of the live weights");
        tch::no_grad(|| w.shallow_clone().copy_(&Tensor::from_slice(&[3.0f32, 4.0])));
        ema.update();
        // By hand: 0.9 · [1, 2] + 0.1 · [3, 4] = [1.2, 2.2], then 0.9 · [1.2, 2.2] + 0.1 · [3, 4] = [1.38, 2.38].
        let g = get();
        assert!((g[0] - 1.2).abs() < 1e-6 && (g[1] - 2.2).abs() < 1e-6, "{g:?}");
        ema.update();
        let g = get();
        assert!((g[0] - 1.38).abs() < 1e-6 && (g[1] - 2.38).abs() < 1e-6, "{g:?}");
        assert_eq!(Vec::<f32>::try_from(&w).unwrap(), vec![3.0, 4.0], "the live weights are untouched");
        // A resumed shadow is kept, not overwritten; a missing name is an error that names it.
        let kept = Ema::new(&shadow, &live, 0.9, true).unwrap();
        drop(kept);
        assert!((get()[0] - 1.38).abs() < 1e-6);
        let _ = live.root().var("extra", &[1], nn::Init::Const(0.0));
        let err = Ema::new(&shadow, &live, 0.9, false).err().unwrap().to_string();
        assert!(err.contains("extra"), "{err}");
    }
}
