//! Input augmentation: colour jitter on the camera and Gaussian noise on the ego-speed input (against copycat).
use tch::{Kind, Tensor};

/// Colour augmentation on a float RGB batch (B, 3, H, W) in 0..255.
pub fn color_augment(img: &Tensor, amount: f64) -> Tensor {
    if amount <= 0.0 {
        return img.shallow_clone();
    }
    let (b, dev) = (img.size()[0], img.device());
    let u = |shape: &[i64]| Tensor::rand(shape, (Kind::Float, dev)) * (2.0 * amount) + (1.0 - amount);
    let brightness = u(&[b, 1, 1, 1]);
    let contrast = u(&[b, 1, 1, 1]);
    let gain = Tensor::rand([b, 3, 1, 1], (Kind::Float, dev)) * amount + (1.0 - amount / 2.0);
    let mean = img.mean_dim(&[1i64, 2, 3][..], true, Kind::Float);
    (((img - &mean) * contrast + &mean) * brightness * gain).clamp(0.0, 255.0)
}

/// The ego-speed input with N(0, std²) noise, clamped at 0 m/s (see `TrainConfig::speed_noise`).
pub fn noisy_speed(speed: &Tensor, std: f64) -> Tensor {
    if std <= 0.0 {
        return speed.shallow_clone();
    }
    (speed + speed.randn_like() * std).clamp_min(0.0)
}


#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn speed_noise_is_gaussian_and_clamped_at_zero() {
        tch::manual_seed(3);
        let n = 40_000;
        let fast = noisy_speed(&Tensor::full([n, 1], 5.0, (Kind::Float, Device::Cpu)), 1.0);
        let (mean, std) = (f64::try_from(fast.mean(Kind::Float)).unwrap(), f64::try_from(fast.std(true)).unwrap());
        assert!((mean - 5.0).abs() < 0.03 && (std - 1.0).abs() < 0.03, "mean {mean}, std {std}");
        // From standstill, half the draws are negative and clamp to exactly 0; the rest follow |N(0, 1)|.
        let still = noisy_speed(&Tensor::zeros([n, 1], (Kind::Float, Device::Cpu)), 1.0);
        let zeros = f64::try_from(still.eq(0.0).to_kind(Kind::Float).mean(Kind::Float)).unwrap();
        assert!((zeros - 0.5).abs() < 0.02, "{zeros}");
        assert!(f64::try_from(still.min()).unwrap() >= 0.0);
        // E[max(0, N(0,1))] = 1/√(2π) ≈ 0.3989.
        let m = f64::try_from(still.mean(Kind::Float)).unwrap();
        assert!((m - 0.3989).abs() < 0.01, "{m}");
        // Off: the input passes through unchanged.
        let s = Tensor::from_slice(&[0.0f32, 3.0, 8.0]);
        assert!(noisy_speed(&s, 0.0).equal(&s));
    }
}
