//! Softmax over the last axis with an exponential the compiler can vectorise.
//!
//! candle's CPU softmax calls the scalar libm `expf` per element, which made it a fifth of an
//! attention block at π0's sequence lengths. This kernel keeps the same math (max-subtracted
//! exponentials divided by their sum) with a Cody–Waite range reduction and a degree-7
//! polynomial, accurate to about one F32 ulp. Other devices use candle's kernel. Half-precision
//! inputs are widened first: the softmax always accumulates in F32, as the references do.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};

use super::cpu::{contiguous_f32, par_chunks, round_bf16, widen};

/// Below this, `exp` underflows F32's normal range; the result is flushed to 0, so masked
/// logits (-2.38e38) still get exactly zero weight.
const EXP_MIN: f32 = -87.336_54;
const LOG2_E: f32 = std::f32::consts::LOG2_E;
/// ln 2 split in a part exact in few bits and the remainder (Cody–Waite).
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// 1.5 * 2^23: adding and subtracting it rounds to the nearest integer in one vector op.
const ROUND_MAGIC: f32 = 12_582_912.0;
const LANES: usize = 16;

/// `exp(x)` for `x <= 0`, ~1 ulp; 0 below [`EXP_MIN`].
#[inline(always)]
pub(crate) fn exp_nonpositive(x: f32) -> f32 {
    let xc = x.max(EXP_MIN);
    let n = (xc * LOG2_E + ROUND_MAGIC) - ROUND_MAGIC;
    let r = (xc - n * LN2_HI) - n * LN2_LO;
    let p = 1.0 / 5040.0;
    let p = p * r + 1.0 / 720.0;
    let p = p * r + 1.0 / 120.0;
    let p = p * r + 1.0 / 24.0;
    let p = p * r + 1.0 / 6.0;
    let p = p * r + 0.5;
    let p = p * r + 1.0;
    let p = p * r + 1.0;
    let scale = f32::from_bits(((n as i32 + 127) << 23) as u32);
    if x < EXP_MIN { 0.0 } else { p * scale }
}

fn max_of(row: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let chunks = row.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = a.max(v);
        }
    }
    tail.iter().fold(acc.iter().copied().fold(f32::NEG_INFINITY, f32::max), |m, &v| m.max(v))
}

fn sum_of(row: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let chunks = row.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += v;
        }
    }
    acc.iter().sum::<f32>() + tail.iter().sum::<f32>()
}

fn softmax_row(src: &[f32], dst: &mut [f32]) {
    let max = max_of(src);
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = exp_nonpositive(s - max);
    }
    let sum = sum_of(dst);
    for d in dst.iter_mut() {
        *d /= sum;
    }
}

struct SoftmaxLastDim;

impl CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "a4a-softmax-last-dim"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let dim = layout.shape().dims().last().copied().unwrap_or(1).max(1);
        // Rows per thread task: about 32k values.
        let per = (1 << 15) / dim + 1;
        if let (CpuStorage::BF16(src), Some((a, b))) = (storage, layout.contiguous_offsets()) {
            // Widened per row, rounded once: the F32 softmax of the BF16 values, as the
            // references' `softmax(w, dtype=float32).to(bfloat16)`.
            let src = &src[a..b];
            let mut dst = vec![half::bf16::ZERO; src.len()];
            par_chunks(&mut dst, per * dim, |c, rows| {
                let mut wide = vec![0f32; dim];
                let mut probs = vec![0f32; dim];
                for (r, d) in rows.chunks_exact_mut(dim).enumerate() {
                    let s = &src[(c * per + r) * dim..(c * per + r + 1) * dim];
                    for (w, v) in wide.iter_mut().zip(s) {
                        *w = widen(v.to_bits());
                    }
                    softmax_row(&wide, &mut probs);
                    for (d, &p) in d.iter_mut().zip(&probs) {
                        *d = half::bf16::from_bits(round_bf16(p));
                    }
                }
            });
            return Ok((CpuStorage::BF16(dst), layout.shape().clone()));
        }
        let src = contiguous_f32(storage, layout, self.name())?;
        let mut dst = vec![0f32; src.len()];
        par_chunks(&mut dst, per * dim, |c, rows| {
            for (r, d) in rows.chunks_exact_mut(dim).enumerate() {
                softmax_row(&src[(c * per + r) * dim..(c * per + r + 1) * dim], d);
            }
        });
        Ok((CpuStorage::F32(dst), layout.shape().clone()))
    }
}

/// Softmax over the last axis, accumulated in F32 whatever `xs`'s dtype (the result has `xs`'s
/// dtype): the vectorisable kernel on CPU (BF16 and F32 read as they are), candle's elsewhere.
pub fn softmax_last_dim(xs: &Tensor) -> Result<Tensor> {
    let dtype = xs.dtype();
    if xs.device().is_cpu() && matches!(dtype, DType::BF16 | DType::F32) {
        return xs.contiguous()?.apply_op1_no_bwd(&SoftmaxLastDim);
    }
    let xs32 = xs.to_dtype(DType::F32)?;
    let probs = if xs.device().is_cpu() {
        xs32.contiguous()?.apply_op1_no_bwd(&SoftmaxLastDim)?
    } else {
        candle_nn::ops::softmax_last_dim(&xs32)?
    };
    probs.to_dtype(dtype)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn exp_is_within_an_ulp_or_two_and_flushes_masked_logits() {
        let mut worst = 0f32;
        for i in 0..200_000 {
            let x = -(i as f32) * 4.3e-4;
            let (got, want) = (exp_nonpositive(x), x.exp());
            worst = worst.max((got - want).abs() / want.max(f32::MIN_POSITIVE));
        }
        assert!(worst < 3e-7, "relative error {worst}");
        assert_eq!(exp_nonpositive(-2.381_976_3e38), 0.0);
        assert_eq!(exp_nonpositive(0.0), 1.0);
    }

    #[test]
    fn matches_candle_including_masked_and_fully_masked_rows() -> Result<()> {
        let dev = Device::Cpu;
        let xs = (Tensor::randn(0f32, 3., (3, 5, 37), &dev)? * 1.0)?;
        let mask: Vec<f32> = (0..3 * 5 * 37)
            .map(|i| if i % 7 == 0 || (4 * 37..5 * 37).contains(&i) { -2.381_976_3e38 } else { 0.0 })
            .collect();
        let xs = (xs + Tensor::from_vec(mask, (3, 5, 37), &dev)?)?;
        let d = (softmax_last_dim(&xs)? - candle_nn::ops::softmax_last_dim(&xs)?)?.abs()?.flatten_all()?.max(0)?;
        assert!(d.to_scalar::<f32>()? < 5e-7, "{d}");
        // BF16: the F32 softmax of the widened values, rounded once; rows split over threads.
        let big = Tensor::randn(0f32, 3., (300, 517), &dev)?.to_dtype(DType::BF16)?;
        let want = softmax_last_dim(&big.to_dtype(DType::F32)?)?.to_dtype(DType::BF16)?;
        let got = softmax_last_dim(&big)?;
        assert_eq!(got.dtype(), DType::BF16);
        let same = got.flatten_all()?.to_vec1::<half::bf16>()? == want.flatten_all()?.to_vec1::<half::bf16>()?;
        assert!(same, "BF16 softmax differs from the rounded F32 softmax");
        Ok(())
    }
}
