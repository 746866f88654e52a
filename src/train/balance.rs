//! Loss balancing for the auxiliary BEV semantic head: the weight that keeps the weighted auxiliary loss at a fixed
//! fraction of the x0 loss as both fall during training. A fixed weight cannot: the cross-entropy and the x0 loss
//! fall at different rates, so one weight that is right at the start is 2–18× off later.

/// `weight = ratio · m_x0 / m_aux`, with m the exponential moving averages of the two detached per-step losses
/// (decay [`LossBalance::DECAY`], started at the first step's values), so that on average
/// weight · aux ≈ ratio · x0. The averages are part of the run state, so that a resumed run goes on with them.
#[derive(Debug, Clone, PartialEq)]
pub struct LossBalance {
    pub ratio: f64,
    /// (m_x0, m_aux) after the steps so far; `None` before the first.
    pub ema: Option<[f64; 2]>,
}

impl LossBalance {
    /// Averaging over about 50 steps: long enough to smooth the x0 loss's spread over the diffusion steps k in a
    /// batch, short enough to follow an epoch's fall.
    pub const DECAY: f64 = 0.98;

    pub fn new(ratio: f64, ema: Option<[f64; 2]>) -> Self {
        Self { ratio, ema }
    }

    /// Fold in this step's losses and return the weight for its auxiliary loss.
    pub fn weight(&mut self, x0: f64, aux: f64) -> f64 {
        let [m0, ma] = match self.ema {
            None => [x0, aux],
            Some([m0, ma]) => [Self::DECAY * m0 + (1.0 - Self::DECAY) * x0, Self::DECAY * ma + (1.0 - Self::DECAY) * aux],
        };
        self.ema = Some([m0, ma]);
        if ma > 0.0 && ma.is_finite() && m0.is_finite() { self.ratio * m0 / ma } else { 0.0 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weight_by_hand() {
        let mut b = LossBalance::new(0.5, None);
        // First step: the step's own ratio, 0.5 · 0.02 / 1.0.
        assert!((b.weight(0.02, 1.0) - 0.01).abs() < 1e-15);
        // Second: m_x0 = 0.98·0.02 + 0.02·0.01 = 0.0198, m_aux = 0.98·1.0 + 0.02·0.5 = 0.99 → 0.5·0.0198/0.99 = 0.01.
        assert!((b.weight(0.01, 0.5) - 0.01).abs() < 1e-15);
        let [m0, ma] = b.ema.unwrap();
        assert!((m0 - 0.0198).abs() < 1e-15 && (ma - 0.99).abs() < 1e-15, "{m0} {ma}");
        // Held losses: the weighted auxiliary loss converges to ratio · x0.
        let mut b = LossBalance::new(0.5, None);
        let mut w = 0.0;
        for _ in 0..2000 {
            w = b.weight(0.004, 0.8);
        }
        assert!((w * 0.8 - 0.5 * 0.004).abs() < 1e-12, "{w}");
        // A zero or broken auxiliary loss gives no weight rather than an infinite one.
        assert_eq!(LossBalance::new(0.5, None).weight(0.01, 0.0), 0.0);
        assert_eq!(LossBalance::new(0.5, None).weight(f64::NAN, 1.0), 0.0);
    }
}
