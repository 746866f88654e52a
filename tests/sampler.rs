//! The diffusion schedule and the DDIM sampler, checked against closed forms and against the exact x0-predictor
//! (posterior mean) of a known Gaussian mixture. No network is involved: this tests the sampler itself.
use endfuser::model::{DdimSampler, NoiseSchedule};
use tch::{Kind, Tensor};

mod common;
use common::torch_rng_lock;

const K: usize = 100;

/// ā(t) of the squared-cosine schedule, written out independently of the crate.
fn abar(t: f64) -> f64 {
    ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2)
}

#[test]
fn squared_cosine_schedule_telescopes_to_the_closed_form() {
    let s = NoiseSchedule::squared_cosine(K);
    assert_eq!(s.alphas_cumprod.len(), K);
    // Without clipping, Π (1 − β_i) telescopes: ᾱ_k = ā((k+1)/K) / ā(0).
    for k in 0..K - 1 {
        let want = abar((k + 1) as f64 / K as f64) / abar(0.0);
        assert!((s.alphas_cumprod[k] - want).abs() < 1e-12 * want.max(1e-3), "k={k}: {} vs {want}", s.alphas_cumprod[k]);
    }
    // The last β is clipped at 0.999 (ā(1) = 0).
    assert!((s.alphas_cumprod[K - 1] - s.alphas_cumprod[K - 2] * 0.001).abs() < 1e-15);
    assert!(s.alphas_cumprod.windows(2).all(|w| w[1] < w[0]), "ᾱ is strictly decreasing");
}

#[test]
fn trailing_timesteps() {
    assert_eq!(DdimSampler::trailing_timesteps(100, 1), vec![99]);
    assert_eq!(DdimSampler::trailing_timesteps(100, 2), vec![99, 49]);
    assert_eq!(DdimSampler::trailing_timesteps(100, 3), vec![99, 66, 32]);
    assert_eq!(DdimSampler::trailing_timesteps(100, 4), vec![99, 74, 49, 24]);
    assert_eq!(DdimSampler::trailing_timesteps(100, 100), (0..100).rev().collect::<Vec<i64>>());
    let s = NoiseSchedule::squared_cosine(K);
    assert!(DdimSampler::new(&s, 0, 0.0, false).is_err());
    assert!(DdimSampler::new(&s, 101, 0.0, false).is_err());
}

#[test]
fn ddim_coefficients_match_the_closed_form() {
    let s = NoiseSchedule::squared_cosine(K);
    for eta in [0.0, 0.5, 1.0] {
        for steps in [1, 2, 4, 16, 100] {
            let sampler = DdimSampler::new(&s, steps, eta, false).unwrap();
            for (i, st) in sampler.steps.iter().enumerate() {
                let a_t = s.alphas_cumprod[st.k as usize];
                let a_p = if i + 1 < sampler.steps.len() { s.alphas_cumprod[sampler.steps[i + 1].k as usize] } else { 1.0 };
                // Song et al. (2021), Eq. (12) and (16):
                // x_prev = √ā_p x̂0 + √(1 − ā_p − σ²) (x_t − √ā_t x̂0)/√(1 − ā_t) + σ z,
                // σ = η √((1 − ā_p)/(1 − ā_t)) √(1 − ā_t/ā_p).
                let sigma = eta * ((1.0 - a_p) / (1.0 - a_t) * (1.0 - a_t / a_p)).sqrt();
                let c = (1.0 - a_p - sigma * sigma).sqrt();
                assert!((st.sigma - sigma).abs() < 1e-12);
                assert!((st.gamma - c / (1.0 - a_t).sqrt()).abs() < 1e-12);
                assert!((st.xi - (a_p.sqrt() - c * a_t.sqrt() / (1.0 - a_t).sqrt())).abs() < 1e-12);
            }
            // The final step lands on the clean sample: with η = 0 it returns x̂0 itself (γ = 0, ξ = 1).
            let last = sampler.steps.last().unwrap();
            assert_eq!(last.k_prev, -1);
            if eta == 0.0 {
                assert!(last.gamma.abs() < 1e-12 && (last.xi - 1.0).abs() < 1e-12);
            }
        }
    }
}

/// Exact E[x0 | x_t] for a mixture of isotropic 2-D Gaussians N(μ_j, s²I): [`posterior_mean_diag`] with one s.
fn posterior_mean(x: &Tensor, abar: f64, mus: &[[f64; 2]], ws: &[f64], s: f64) -> Tensor {
    let mus: Vec<Vec<f64>> = mus.iter().map(|m| m.to_vec()).collect();
    posterior_mean_diag(x, abar, &mus, ws, &[s, s])
}

/// Sample with the exact predictor and report (weights, max |mean error|) after nearest-mean assignment.
fn sample_mixture(steps: i64, mus: &[[f64; 2]], ws: &[f64], s: f64) -> (Vec<f64>, f64) {
    let sched = NoiseSchedule::squared_cosine(K);
    let sampler = DdimSampler::new(&sched, steps, 0.0, false).unwrap();
    tch::manual_seed(7);
    let m = 20_000;
    let x = Tensor::randn([m, 2], (Kind::Float, tch::Device::Cpu));
    let out = sampler.sample(x, |x, k| posterior_mean(x, sched.alphas_cumprod[k as usize], mus, ws, s));
    let pts: Vec<f32> = Vec::try_from(out.flatten(0, -1)).unwrap();
    let mut count = vec![0usize; mus.len()];
    let mut sum = vec![[0f64; 2]; mus.len()];
    for p in pts.chunks_exact(2) {
        let (x, y) = (p[0] as f64, p[1] as f64);
        let j = (0..mus.len()).min_by(|&a, &b| ((x - mus[a][0]).powi(2) + (y - mus[a][1]).powi(2)).total_cmp(&((x - mus[b][0]).powi(2) + (y - mus[b][1]).powi(2)))).unwrap();
        count[j] += 1;
        sum[j][0] += x;
        sum[j][1] += y;
    }
    let weights: Vec<f64> = count.iter().map(|&c| c as f64 / m as f64).collect();
    let mean_err = (0..mus.len())
        .map(|j| {
            let c = count[j].max(1) as f64;
            ((sum[j][0] / c - mus[j][0]).powi(2) + (sum[j][1] / c - mus[j][1]).powi(2)).sqrt()
        })
        .fold(0.0, f64::max);
    (weights, mean_err)
}

/// Two components inside the normalised trajectory range, 1.22 apart, weights 0.3 / 0.7, std 0.1.
///
/// Tolerances (M = 20 000 samples, so the Monte-Carlo std of a weight is √(0.21/M) ≈ 0.003):
/// - S = 100 (the DDIM ODE at full resolution): weights ±0.01, means ±0.015.
/// - S = 16: weights ±0.02, means ±0.04. The residual is ODE discretisation; an independent numpy run of the same
///   maths gives 0.295 / 0.705 and a mean error of about 0.02.
/// - S = 2: weights ±0.15, means ±0.5 (Euclidean). With trailing steps {99, 49}, the first evaluation is at ᾱ₉₉ ≈ 1e−5, where
///   the posterior mean is the global mean for every sample; all mode separation then happens in one jump from
///   k = 49 (ᾱ ≈ 0.5), where the components overlap (1.2 noise σ apart), so the posterior mean is pulled towards
///   the global mean. That is an O(1) bias of the 2-step discretisation, not of the implementation (numpy, same
///   maths: weights 0.174 / 0.826, largest mean error 0.43). The bound still demands that both modes are found and that
///   each recovered mean is closer to its own component than half the separation (0.61).
#[test]
fn ddim_reproduces_a_gaussian_mixture() {
    let _rng = torch_rng_lock();
    let mus = [[-0.5, 0.4], [0.5, -0.3]];
    let ws = [0.3, 0.7];
    for (steps, tol_w, tol_m) in [(100, 0.01, 0.015), (16, 0.02, 0.04), (2, 0.15, 0.5)] {
        let (w, err) = sample_mixture(steps, &mus, &ws, 0.1);
        eprintln!("S={steps}: weights {w:?}, max mean error {err:.4}");
        for (got, want) in w.iter().zip(ws) {
            assert!((got - want).abs() <= tol_w, "S={steps}: weight {got} vs {want} (tol {tol_w})");
        }
        assert!(err <= tol_m, "S={steps}: mean error {err} > {tol_m}");
    }
}

#[test]
fn eta_one_adds_fresh_noise_and_is_seeded() {
    let _rng = torch_rng_lock();
    let sched = NoiseSchedule::squared_cosine(K);
    let mus = [[-0.5, 0.4], [0.5, -0.3]];
    let ws = [0.3, 0.7];
    let run = |eta: f64, seed: i64| {
        let sampler = DdimSampler::new(&sched, 8, eta, false).unwrap();
        tch::manual_seed(seed);
        let x = Tensor::randn([256, 2], (Kind::Float, tch::Device::Cpu));
        sampler.sample(x, |x, k| posterior_mean(x, sched.alphas_cumprod[k as usize], &mus, &ws, 0.1))
    };
    assert!(run(1.0, 3).allclose(&run(1.0, 3), 0.0, 0.0, false), "same seed, same samples");
    assert!((run(1.0, 3) - run(0.0, 3)).abs().max().double_value(&[]) > 1e-3, "η = 1 differs from η = 0");
}

/// Exact E[x0 | x_t] for a mixture of diagonal Gaussians N(μ_j, diag(s²)) (x0 is (M, D); s per dimension), under
/// x_t = √ā x0 + √(1 − ā) ε: responsibilities from N(x_t; √ā μ_j, diag(ā s² + 1 − ā)), then per-component
/// linear-Gaussian posterior means μ_j + (√ā s² / v)(x_t − √ā μ_j).
fn posterior_mean_diag(x: &Tensor, abar: f64, mus: &[Vec<f64>], ws: &[f64], s: &[f64]) -> Tensor {
    let s2 = Tensor::from_slice(&s.iter().map(|v| (v * v) as f32).collect::<Vec<_>>());
    let v = &s2 * abar + (1.0 - abar);
    let (mut logr, mut means) = (vec![], vec![]);
    for (mu, w) in mus.iter().zip(ws) {
        let m = Tensor::from_slice(&mu.iter().map(|&v| v as f32).collect::<Vec<_>>());
        let d = x - &m * abar.sqrt();
        logr.push((d.square() / &v).sum_dim_intlist([1i64].as_slice(), false, Kind::Float) * -0.5 + w.ln());
        means.push(m + d * (&s2 * abar.sqrt() / &v));
    }
    let r = Tensor::stack(&logr, 1).softmax(1, Kind::Float);
    (Tensor::stack(&means, 1) * r.unsqueeze(-1)).sum_dim_intlist([1i64].as_slice(), false, Kind::Float)
}

/// Why `diffusion.waypoint_ranges` exists. Half the expert's futures stand, half drive at 5 m/s (8 waypoints' x,
/// 0.25 s apart, 0.1 m std): Algorithm 1's speeds 0 and 5 m/s, variance 6.25. Two DDIM steps with the *exact*
/// x0-predictor, in `lite`'s normalisation (x ∈ [−4, 28] for every waypoint) and in per-waypoint ranges
/// (waypoint k: x ∈ [−1, 2(k+1)+1]), both written out here, clipped as the model clips. An independent numpy run
/// of the same maths (4000 samples) keeps 1.23 and 3.14 of the 6.25: under the global range even a perfect model's
/// 2-step candidates are mostly blends of the two modes, so σ²_s understates the ambiguity.
#[test]
fn two_ddim_steps_keep_more_of_a_stop_or_go_mixture_under_per_waypoint_ranges() {
    let _rng = torch_rng_lock();
    let sched = NoiseSchedule::squared_cosine(K);
    let sampler = DdimSampler::new(&sched, 2, 0.0, true).unwrap();
    let go: Vec<f64> = (0..8).map(|k| 1.25 * (k + 1) as f64).collect();
    let var_kept = |centre: &dyn Fn(usize) -> f64, half: &dyn Fn(usize) -> f64| {
        let mus: Vec<Vec<f64>> = [vec![0.0; 8], go.clone()].iter().map(|m| (0..8).map(|k| (m[k] - centre(k)) / half(k)).collect()).collect();
        let s: Vec<f64> = (0..8).map(|k| 0.1 / half(k)).collect();
        tch::manual_seed(5);
        let x = Tensor::randn([8000, 8], (Kind::Float, tch::Device::Cpu));
        let out = sampler.sample(x, |x, k| posterior_mean_diag(x, sched.alphas_cumprod[k as usize], &mus, &[0.5, 0.5], &s));
        let v: Vec<f32> = Vec::try_from(out.flatten(0, -1)).unwrap();
        let speeds: Vec<f64> = v.chunks_exact(8).map(|t| {
            let m = |k: usize| t[k] as f64 * half(k) + centre(k);
            (m(3) - m(1)).abs() * 2.0
        }).collect();
        let mean = speeds.iter().sum::<f64>() / speeds.len() as f64;
        speeds.iter().map(|s| (s - mean).powi(2)).sum::<f64>() / speeds.len() as f64
    };
    let global = var_kept(&|_| 12.0, &|_| 16.0);
    let per_wp = var_kept(&|k| (k + 1) as f64, &|k| (k + 2) as f64);
    eprintln!("speed variance kept of 6.25: global range {global:.2}, per-waypoint ranges {per_wp:.2}");
    assert!((global - 1.23).abs() < 0.25, "global range: {global}");
    assert!((per_wp - 3.14).abs() < 0.35, "per-waypoint ranges: {per_wp}");
}
