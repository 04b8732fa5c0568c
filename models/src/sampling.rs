//! Seeded Gaussian noise for the stochastic samplers (flow matching, DDPM).
//!
//! A request either carries explicit noise (parity checks), a seed (reproducible runs) or
//! neither (fresh OS entropy). The generator is ChaCha8 so that a seed means the same numbers
//! on every platform and version of this crate.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// `n` standard-normal floats from `seed`, or from OS entropy when `seed` is `None`.
pub fn gaussian(seed: Option<u64>, n: usize) -> Vec<f32> {
    let mut rng = match seed {
        Some(s) => ChaCha8Rng::seed_from_u64(s),
        None => ChaCha8Rng::from_os_rng(),
    };
    (0..n).map(|_| rng.sample::<f32, _>(StandardNormal)).collect()
}

/// `n` floats uniform in `[-bound, bound)` from `seed`: PyTorch's default `nn.Linear` init
/// draws weight and bias this way with `bound = 1/√fan_in` (Kaiming-uniform with `a = √5`).
pub fn uniform(seed: u64, n: usize, bound: f32) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| rng.random_range(-bound..bound)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeded_noise_is_reproducible_and_standard() {
        let a = gaussian(Some(7), 20_000);
        assert_eq!(a, gaussian(Some(7), 20_000));
        assert_ne!(a, gaussian(Some(8), 20_000));
        let mean = a.iter().sum::<f32>() / a.len() as f32;
        let var = a.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / a.len() as f32;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
    }

    #[test]
    fn uniform_is_reproducible_and_bounded() {
        let a = uniform(3, 10_000, 0.25);
        assert_eq!(a, uniform(3, 10_000, 0.25));
        assert!(a.iter().all(|x| (-0.25..0.25).contains(x)));
        let var = a.iter().map(|x| x * x).sum::<f32>() / a.len() as f32;
        // Uniform on [-b, b): variance b²/3.
        assert!((var - 0.25 * 0.25 / 3.0).abs() < 1e-3, "var {var}");
    }
}
