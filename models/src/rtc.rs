//! Real-time chunking (Black, Galliker and Levine 2025, arXiv 2506.07339) as lerobot 0.6.1
//! computes it (`policies/rtc/modeling_rtc.py`): the next chunk is inpainted so that its first
//! `delay` actions equal the previous chunk's and the overlap up to `horizon` is pulled toward
//! it, inside the flow-matching Euler loop.
//!
//! lerobot takes the velocity before enabling gradients, so its "vector-Jacobian product" is
//! the weighted error itself; the closed form below needs no autograd (spec_rtc.md §1.3–1.6):
//!
//! ```text
//! x1  = x − t·v                     (t: 1 = noise → 0 = data)
//! err = (Y − x1) ⊙ W                (Y: the prefix zero-padded to [chunk, max_action_dim])
//! v'  = v − g(1 − t)·err            (g clipped at the max guidance weight β)
//! ```
//!
//! Everything here is per batch item: each row has its own prefix, weights and β, so guided and
//! unguided requests share one forward pass (a row without prefix has W = 0, which leaves its
//! velocity bit-for-bit unchanged).

use candle_core::{Device, Tensor};

use crate::error::{PolicyError, Result};

/// lerobot's `RTCConfig.max_guidance_weight` default (β).
pub const DEFAULT_MAX_GUIDANCE_WEIGHT: f32 = 10.0;
/// lerobot's `RTCConfig.execution_horizon` default: the end of the guided prefix.
pub const DEFAULT_GUIDED_HORIZON: usize = 10;

/// How the prefix weights fall off between the frozen region and the guided horizon
/// (lerobot's `RTCAttentionSchedule`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PrefixSchedule {
    /// Hard mask: 1 on the frozen region, 0 after it.
    Zeros,
    /// 1 up to the guided horizon.
    Ones,
    /// Linear decay from 1 to 0 between the delay and the horizon (lerobot's default).
    #[default]
    Linear,
    /// The paper's soft mask: `c·(e^c − 1)/(e − 1)` of the linear value `c`.
    Exp,
}

/// Which space a prefix is expressed in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ActionSpace {
    /// Robot units, as chunks are returned; the policy normalises it with its own statistics.
    #[default]
    Robot,
    /// The sampler's space (normalised), as lerobot's `prev_chunk_left_over`.
    Model,
}

/// Real-time chunking inputs of one request.
#[derive(Debug, Clone, PartialEq)]
pub struct Guidance {
    /// The earlier chunk's actions from the observation's step on, `rows × action_dim`,
    /// row-major; row 0 is the action executed when the observation was taken.
    pub prefix: Vec<f32>,
    /// Rows of `prefix`.
    pub rows: usize,
    /// Which space `prefix` is in.
    pub space: ActionSpace,
    /// Actions executed while this chunk is computed (d): fully pinned to the prefix.
    pub delay: usize,
    /// End of the guided region (lerobot's `execution_horizon`, the paper's H − s); clamped to
    /// the prefix rows.
    pub horizon: usize,
    /// Weight fall-off between `delay` and `horizon`.
    pub schedule: PrefixSchedule,
    /// Clip of the guidance weight (β).
    pub max_guidance_weight: f32,
}

impl Guidance {
    /// Checks the shape and values against a model with `chunk_size` actions of `action_dim`;
    /// fields are named under `field`.
    pub fn validate(&self, chunk_size: usize, action_dim: usize, field: &str) -> Result<()> {
        if self.rows == 0 || self.rows > chunk_size {
            return Err(PolicyError::invalid(
                format!("{field}.prefix"),
                format!("{} rows, expected 1..={chunk_size}", self.rows),
            ));
        }
        if self.prefix.len() != self.rows * action_dim {
            return Err(PolicyError::invalid(
                format!("{field}.prefix"),
                format!("{} values, expected {} rows of {action_dim}", self.prefix.len(), self.rows),
            ));
        }
        crate::policy::check_finite(&self.prefix, &format!("{field}.prefix"))?;
        if !(self.max_guidance_weight.is_finite() && self.max_guidance_weight > 0.0) {
            return Err(PolicyError::invalid(
                format!("{field}.max_guidance_weight"),
                format!("{} is not a positive number", self.max_guidance_weight),
            ));
        }
        Ok(())
    }
}

/// lerobot's `get_prefix_weights(start=delay, end=horizon, total)`: 1 on `[0, min(delay,
/// horizon))`, the schedule's fall-off up to `horizon`, 0 after it.
pub fn prefix_weights(delay: usize, horizon: usize, total: usize, schedule: PrefixSchedule) -> Vec<f32> {
    let start = delay.min(horizon);
    let mut w = vec![0.0f32; total];
    let ones = match schedule {
        PrefixSchedule::Ones => horizon,
        _ => start,
    };
    w.iter_mut().take(ones).for_each(|x| *x = 1.0);
    if matches!(schedule, PrefixSchedule::Linear | PrefixSchedule::Exp) {
        let end = horizon.min(total);
        let n = end.saturating_sub(start);
        for (i, x) in w.iter_mut().skip(start).take(n).enumerate() {
            // `torch.linspace(1, 0, n + 2)[1:-1]`, computed as torch does in F32.
            let c = linspace_interior(n, i);
            *x = match schedule {
                PrefixSchedule::Exp => c * c.exp_m1() / (std::f64::consts::E - 1.0) as f32,
                _ => c,
            };
        }
    }
    w
}

/// Element `i + 1` of `torch.linspace(1, 0, n + 2)` in F32 (torch fills the first half from the
/// start and the second half from the end).
fn linspace_interior(n: usize, i: usize) -> f32 {
    let steps = n + 2;
    let step = (0.0f32 - 1.0) / (steps - 1) as f32;
    let k = i + 1;
    if k < steps / 2 { 1.0 + step * k as f32 } else { 0.0 - step * (steps - 1 - k) as f32 }
}

/// The guidance weight at paper time `tau` (0 = noise): `min(β, (1−τ)/τ · ((1−τ)² + τ²)/(1−τ)²)`,
/// β where it is infinite (τ = 0), in F32 as lerobot computes it.
pub fn guidance_weight(tau: f32, max_guidance_weight: f32) -> f32 {
    let beta = max_guidance_weight;
    let sq = (1.0 - tau) * (1.0 - tau);
    let inv_r2 = (sq + tau * tau) / sq;
    let c = (1.0 - tau) / tau;
    let c = if c == f32::INFINITY { beta } else { c };
    let g = c * inv_r2;
    let g = if g == f32::INFINITY { beta } else { g };
    g.min(beta)
}

/// One request's guidance prepared for the sampler: the zero-padded target in model space and
/// the per-step weights.
#[derive(Debug, Clone, PartialEq)]
pub struct ItemGuidance {
    /// `[chunk, max_action_dim]` target, row-major (zeros past the prefix and the real dims).
    pub target: Vec<f32>,
    /// `[chunk]` prefix weights.
    pub weights: Vec<f32>,
    /// β.
    pub max_guidance_weight: f32,
}

impl ItemGuidance {
    /// Builds the sampler inputs from a prefix already in model space (`rows × action_dim`).
    /// The horizon is clamped to the prefix rows, as lerobot's `denoise_step` does.
    pub fn new(g: &Guidance, model_prefix: &[f32], action_dim: usize, chunk: usize, max_action_dim: usize) -> Self {
        let mut target = vec![0.0f32; chunk * max_action_dim];
        for (r, row) in model_prefix.chunks(action_dim).take(chunk).enumerate() {
            target[r * max_action_dim..r * max_action_dim + row.len().min(max_action_dim)]
                .copy_from_slice(&row[..row.len().min(max_action_dim)]);
        }
        let horizon = g.horizon.min(g.rows);
        let weights = prefix_weights(g.delay, horizon, chunk, g.schedule);
        ItemGuidance { target, weights, max_guidance_weight: g.max_guidance_weight }
    }
}

/// Guidance of one batch, stacked: rows without guidance get W = 0.
#[derive(Debug)]
pub struct BatchGuidance {
    target: Tensor,
    weights: Tensor,
    betas: Vec<f32>,
    device: Device,
}

impl BatchGuidance {
    /// Stacks the items of one batch; `None` when no item is guided (the plain loop runs).
    pub fn stack(
        items: &[Option<&ItemGuidance>],
        chunk: usize,
        max_action_dim: usize,
        device: &Device,
    ) -> Result<Option<Self>> {
        if items.iter().all(Option::is_none) {
            return Ok(None);
        }
        let b_sz = items.len();
        let mut target = Vec::with_capacity(b_sz * chunk * max_action_dim);
        let mut weights = Vec::with_capacity(b_sz * chunk);
        let mut betas = Vec::with_capacity(b_sz);
        for item in items {
            match item {
                Some(g) => {
                    if g.target.len() != chunk * max_action_dim || g.weights.len() != chunk {
                        return Err(PolicyError::Internal("guidance prepared for another chunk shape".into()));
                    }
                    target.extend_from_slice(&g.target);
                    weights.extend_from_slice(&g.weights);
                    betas.push(g.max_guidance_weight);
                }
                None => {
                    target.extend(std::iter::repeat_n(0.0, chunk * max_action_dim));
                    weights.extend(std::iter::repeat_n(0.0, chunk));
                    betas.push(DEFAULT_MAX_GUIDANCE_WEIGHT);
                }
            }
        }
        Ok(Some(BatchGuidance {
            target: Tensor::from_vec(target, (b_sz, chunk, max_action_dim), device)?,
            weights: Tensor::from_vec(weights, (b_sz, chunk, 1), device)?,
            betas,
            device: device.clone(),
        }))
    }

    /// The guided velocity `v − g·(Y − (x − t·v))⊙W` at flow time `t` (1 = noise).
    pub fn guide(&self, x_t: &Tensor, v: &Tensor, t: f64) -> Result<Tensor> {
        let t32 = t as f32;
        let x1 = (x_t - (v * f64::from(t32))?)?;
        let err = (&self.target - x1)?.broadcast_mul(&self.weights)?;
        let tau = (1.0 - t) as f32;
        let g: Vec<f32> = self.betas.iter().map(|&b| guidance_weight(tau, b)).collect();
        let g = Tensor::from_vec(g, (self.betas.len(), 1, 1), &self.device)?;
        Ok((v - err.broadcast_mul(&g)?)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f32], b: &[f32]) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-4, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn prefix_weights_match_the_values_lerobot_prints() {
        use PrefixSchedule::*;
        close(&prefix_weights(2, 5, 8, Linear), &[1.0, 1.0, 0.75, 0.5, 0.25, 0.0, 0.0, 0.0]);
        close(&prefix_weights(2, 5, 8, Exp), &[1.0, 1.0, 0.4876, 0.1888, 0.0413, 0.0, 0.0, 0.0]);
        close(&prefix_weights(0, 5, 8, Linear), &[0.8333, 0.6667, 0.5, 0.3333, 0.1667, 0.0, 0.0, 0.0]);
        for d in [5, 7] {
            close(&prefix_weights(d, 5, 8, Linear), &[1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]);
        }
        assert_eq!(prefix_weights(3, 0, 8, Linear), vec![0.0; 8]);
        assert_eq!(prefix_weights(2, 12, 8, Linear).iter().filter(|&&w| w == 0.0).count(), 0);
        let lin = prefix_weights(3, 10, 50, Linear);
        close(&lin[..11], &[1.0, 1.0, 1.0, 0.875, 0.75, 0.625, 0.5, 0.375, 0.25, 0.125, 0.0]);
        let exp = prefix_weights(3, 10, 50, Exp);
        close(&exp[..11], &[1.0, 1.0, 1.0, 0.7123, 0.4876, 0.3158, 0.1888, 0.0993, 0.0413, 0.0097, 0.0]);
        assert_eq!(prefix_weights(2, 5, 8, Zeros), vec![1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(prefix_weights(2, 5, 8, Ones), vec![1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn guidance_weights_follow_the_schedule_of_lerobot() {
        let n = 10;
        let g: Vec<f32> = (0..n).map(|k| guidance_weight((-(k as f64) * (-1.0 / n as f64)) as f32, 10.0)).collect();
        close(&g, &[10.0, 9.1111, 4.25, 2.7619, 2.1667, 2.0, 2.1667, 2.7619, 4.25, 9.1111]);
        let g: Vec<f32> = (0..5).map(|k| guidance_weight(k as f32 / 5.0, 5.0)).collect();
        close(&g, &[5.0, 4.25, 2.1667, 2.1667, 4.25]);
    }

    #[test]
    fn unguided_rows_keep_their_velocity_bit_for_bit() {
        let dev = Device::Cpu;
        let (chunk, width) = (4, 3);
        let g = Guidance {
            prefix: vec![0.5; 2 * 2],
            rows: 2,
            space: ActionSpace::Model,
            delay: 1,
            horizon: 3,
            schedule: PrefixSchedule::Linear,
            max_guidance_weight: 10.0,
        };
        let item = ItemGuidance::new(&g, &g.prefix, 2, chunk, width);
        assert_eq!(item.weights, vec![1.0, 0.5, 0.0, 0.0], "horizon clamped to the two prefix rows");
        let batch = BatchGuidance::stack(&[None, Some(&item)], chunk, width, &dev).unwrap().unwrap();
        let x = Tensor::arange(0f32, 24.0, &dev).unwrap().reshape((2, chunk, width)).unwrap();
        let v = ((&x * 0.3).unwrap() - 1.7).unwrap();
        let out = batch.guide(&x, &v, 0.7).unwrap();
        let out = out.to_vec3::<f32>().unwrap();
        let v = v.to_vec3::<f32>().unwrap();
        assert_eq!(out[0], v[0]);
        assert_ne!(out[1][0], v[1][0]);
        assert_eq!(out[1][2..], v[1][2..]);
        assert!(BatchGuidance::stack(&[None, None], chunk, width, &dev).unwrap().is_none());
    }
}
