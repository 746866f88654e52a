//! DDPM noise schedule and the DDIM sampler.
//!
//! The sampler is independent of the network: it takes any x0-predictor `f(τᵏ, k) → τ⁰`. That is what lets the
//! tests check it against the exact posterior mean of a known Gaussian mixture.
use tch::Tensor;

/// ᾱ_k for k = 0..K−1.
#[derive(Debug, Clone)]
pub struct NoiseSchedule {
    pub alphas_cumprod: Vec<f64>,
}

impl NoiseSchedule {
    /// The squared-cosine schedule of Nichol & Dhariwal (diffusers `squaredcos_cap_v2`):
    /// β_k = min(1 − ā((k+1)/K) / ā(k/K), 0.999) with ā(t) = cos²((t + 0.008)/1.008 · π/2), ᾱ_k = Π_{j≤k} (1 − β_j).
    pub fn squared_cosine(train_steps: usize) -> Self {
        let abar = |t: f64| ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
        let k = train_steps as f64;
        let mut prod = 1.0;
        let alphas_cumprod = (0..train_steps)
            .map(|i| {
                let beta = (1.0 - abar((i as f64 + 1.0) / k) / abar(i as f64 / k)).min(0.999);
                prod *= 1.0 - beta;
                prod
            })
            .collect();
        Self { alphas_cumprod }
    }

    pub fn train_steps(&self) -> usize {
        self.alphas_cumprod.len()
    }

    /// Forward process, Eq. (1): τᵏ = √ᾱ_k τ⁰ + √(1−ᾱ_k) ε. `k` is (B,) int64; x0 and eps are (B, ...).
    pub fn add_noise(&self, x0: &Tensor, eps: &Tensor, k: &Tensor) -> Tensor {
        let table = Tensor::from_slice(&self.alphas_cumprod).to_device(x0.device()).to_kind(x0.kind());
        let ab = table.index_select(0, k);
        let mut shape = vec![-1i64];
        shape.extend(std::iter::repeat_n(1, x0.dim() - 1));
        let ab = ab.view(shape.as_slice());
        x0 * ab.sqrt() + eps * (-ab + 1.0).sqrt()
    }
}

/// One DDIM update in the paper's Eq. (2) form: τ^{prev} = γ τᵏ + ξ τ̂⁰ + σ z.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DdimStep {
    /// The diffusion step the network is evaluated at.
    pub k: i64,
    /// The step it lands on; −1 means the clean sample (ᾱ = 1).
    pub k_prev: i64,
    pub gamma: f64,
    pub xi: f64,
    pub sigma: f64,
}

#[derive(Debug, Clone)]
pub struct DdimSampler {
    pub steps: Vec<DdimStep>,
    pub clip_sample: bool,
}

#[derive(Debug, thiserror::Error)]
#[error("DDIM steps must be in 1..={max}, got {got}")]
pub struct StepsOutOfRange {
    pub got: i64,
    pub max: usize,
}

impl DdimSampler {
    /// "Trailing" timestep spacing (Lin et al. 2024; diffusers `timestep_spacing="trailing"`): the first step is
    /// always k = K−1, so sampling starts where the prior N(0, I) actually is. S=2 at K=100 gives k = 99, 49.
    pub fn new(schedule: &NoiseSchedule, n_steps: i64, eta: f64, clip_sample: bool) -> Result<Self, StepsOutOfRange> {
        let kmax = schedule.train_steps();
        if n_steps < 1 || n_steps as usize > kmax {
            return Err(StepsOutOfRange { got: n_steps, max: kmax });
        }
        let ks = Self::trailing_timesteps(kmax, n_steps as usize);
        let steps = ks
            .iter()
            .enumerate()
            .map(|(i, &k)| {
                let k_prev = ks.get(i + 1).copied().unwrap_or(-1);
                let a_t = schedule.alphas_cumprod[k as usize];
                let a_prev = if k_prev >= 0 { schedule.alphas_cumprod[k_prev as usize] } else { 1.0 };
                let sigma = eta * ((1.0 - a_prev) / (1.0 - a_t)).sqrt() * (1.0 - a_t / a_prev).sqrt();
                let c = (1.0 - a_prev - sigma * sigma).max(0.0).sqrt();
                let gamma = c / (1.0 - a_t).sqrt();
                let xi = a_prev.sqrt() - gamma * a_t.sqrt();
                DdimStep { k, k_prev, gamma, xi, sigma }
            })
            .collect();
        Ok(Self { steps, clip_sample })
    }

    /// round(arange(K, 0, −K/S)) − 1, as diffusers computes it.
    pub fn trailing_timesteps(k: usize, s: usize) -> Vec<i64> {
        let ratio = k as f64 / s as f64;
        (0..s).map(|i| (k as f64 - i as f64 * ratio).round() as i64 - 1).collect()
    }

    /// Run the reverse process from `x` (usually N(0, I)). `predict_x0(τᵏ, k)` returns τ̂⁰ of the same shape.
    /// With σ > 0 the fresh noise comes from libtorch's global generator (seed it for reproducibility).
    pub fn sample(&self, mut x: Tensor, mut predict_x0: impl FnMut(&Tensor, i64) -> Tensor) -> Tensor {
        for st in &self.steps {
            let mut x0 = predict_x0(&x, st.k);
            if self.clip_sample {
                x0 = x0.clamp(-1.0, 1.0);
            }
            let mut next = &x * st.gamma + x0 * st.xi;
            if st.sigma > 0.0 {
                next += x.randn_like() * st.sigma;
            }
            x = next;
        }
        x
    }
}
