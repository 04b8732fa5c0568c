//! Scaled dot-product attention over an explicit additive mask, with grouped/multi-query K/V,
//! and the big_vision block-mask scheme (`make_att_2d_masks`) used by prefix-LM models.

use candle_core::{DType, Device, Result, Tensor};

use super::softmax::softmax_last_dim;

/// Additive value of a masked position (openpi's `OPENPI_ATTENTION_MASK_VALUE`); finite so that
/// fully masked (padding) query rows stay NaN-free.
pub const MASK_VALUE: f32 = -2.381_976_3e38;
/// [`MASK_VALUE`] for F16, whose range ends at 65504: −2.38e38 would become −inf and turn fully
/// masked rows into NaN. −2¹⁵ is exact, leaves headroom for `score + mask` not to overflow, and
/// still underflows `exp` to exactly 0 in the F32 softmax.
pub const F16_MASK_VALUE: f32 = -32_768.0;

/// The additive mask value for scores of `dtype`.
pub fn mask_value(dtype: DType) -> f32 {
    if dtype == DType::F16 { F16_MASK_VALUE } else { MASK_VALUE }
}

/// Attention of `q` `[B, H, Lq, D]` over `k`, `v` `[B, Hkv, Lk, D]` (`H` a multiple of `Hkv`),
/// with an optional additive `mask` `[B, 1, Lq, Lk]`; returns `[B, Lq, H * D]`.
///
/// Query heads `g * H/Hkv .. (g+1) * H/Hkv` share K/V head `g` (the `repeat_kv` order); they are
/// folded into the query axis instead of copying K/V. Scores and `mask` are in `q`'s dtype (the
/// mask adds 0 or a value that zeroes the weight, so adding before or after widening is the
/// same); the softmax accumulates in F32 and its weights return to `q`'s dtype.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>, scale: f64) -> Result<Tensor> {
    let (b_sz, n_heads, q_len, head_dim) = q.dims4()?;
    let (_, n_kv_heads, kv_len, _) = k.dims4()?;
    if n_kv_heads == 0 || n_heads % n_kv_heads != 0 {
        candle_core::bail!("{n_heads} query heads cannot share {n_kv_heads} key/value heads");
    }
    let n_rep = n_heads / n_kv_heads;
    let q = q.contiguous()?.reshape((b_sz, n_kv_heads, n_rep * q_len, head_dim))?;
    // The reference scales the product (`q @ kᵀ * scaling`); scaling q instead is bit-identical
    // when the scale is a power of two (Gemma's 1/16) and touches fewer values.
    let scores = if is_power_of_two(scale) { (q * scale)?.matmul(&k.t()?)? } else { (q.matmul(&k.t()?)? * scale)? };
    let scores = match mask {
        Some(mask) => scores
            .reshape((b_sz, n_kv_heads, n_rep, q_len, kv_len))?
            .broadcast_add(&mask.unsqueeze(1)?)?
            .reshape((b_sz, n_kv_heads, n_rep * q_len, kv_len))?,
        None => scores,
    };
    let probs = softmax_last_dim(&scores)?;
    probs.matmul(&v.contiguous()?)?.reshape((b_sz, n_heads, q_len, head_dim))?.transpose(1, 2)?.reshape((
        b_sz,
        q_len,
        n_heads * head_dim,
    ))
}

fn is_power_of_two(x: f64) -> bool {
    x > 0.0 && x.is_finite() && x.to_bits() & ((1u64 << 52) - 1) == 0
}

/// Which keys each query may see, big_vision style: token `i` sees token `j` iff both are valid
/// (`pad`) and `cumsum(ar)[j] <= cumsum(ar)[i]`, where `ar[j] = true` starts a block that
/// earlier tokens cannot see. Returns `allowed[i][j]` for one sequence.
pub fn block_mask(pad: &[bool], ar: &[bool]) -> Vec<Vec<bool>> {
    let mut cum = Vec::with_capacity(ar.len());
    let mut c = 0usize;
    for &a in ar {
        c += usize::from(a);
        cum.push(c);
    }
    (0..pad.len()).map(|i| (0..pad.len()).map(|j| pad[i] && pad[j] && cum[j] <= cum[i]).collect()).collect()
}

/// Turns per-sequence `allowed[i][j]` tables (equal sizes) into an additive mask
/// `[B, 1, Lq, Lk]` of `dtype` (the scores' dtype): 0 where allowed, [`mask_value`] elsewhere.
pub fn additive_mask(allowed: &[Vec<Vec<bool>>], dtype: DType, dev: &Device) -> Result<Tensor> {
    let b_sz = allowed.len();
    let q_len = allowed.first().map_or(0, Vec::len);
    let kv_len = allowed.first().and_then(|a| a.first()).map_or(0, Vec::len);
    let mut data = Vec::with_capacity(b_sz * q_len * kv_len);
    for rows in allowed {
        if rows.len() != q_len || rows.iter().any(|r| r.len() != kv_len) {
            candle_core::bail!("attention masks of different sizes in one batch");
        }
        let masked = mask_value(dtype);
        data.extend(rows.iter().flatten().map(|&a| if a { 0.0 } else { masked }));
    }
    Tensor::from_vec(data, (b_sz, 1, q_len, kv_len), dev)?.to_dtype(dtype)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn block_mask_matches_prefix_lm_and_causal_blocks() {
        // [0 0 1 1]: a bidirectional prefix of two, then two causal tokens; last token padding.
        let m = block_mask(&[true, true, true, false], &[false, false, true, true]);
        assert_eq!(m[0], vec![true, true, false, false]);
        assert_eq!(m[2], vec![true, true, true, false]);
        assert_eq!(m[3], vec![false, false, false, false]);
    }

    #[test]
    fn grouped_attention_equals_repeated_kv() -> Result<()> {
        let dev = Device::Cpu;
        let q = Tensor::randn(0f32, 1., (2, 4, 3, 8), &dev)?;
        let k = Tensor::randn(0f32, 1., (2, 2, 5, 8), &dev)?;
        let v = Tensor::randn(0f32, 1., (2, 2, 5, 8), &dev)?;
        let allowed = vec![vec![vec![true, true, false, true, true]; 3]; 2];
        let mask = additive_mask(&allowed, DType::F32, &dev)?;
        let got = attention(&q, &k, &v, Some(&mask), 0.25)?;
        // Reference: repeat each K/V head twice (repeat_interleave) and run plain MHA.
        let rep = |t: &Tensor| -> Result<Tensor> {
            let (b, h, l, d) = t.dims4()?;
            t.unsqueeze(2)?.broadcast_as((b, h, 2, l, d))?.reshape((b, h * 2, l, d))
        };
        let (k4, v4) = (rep(&k)?, rep(&v)?);
        let w = (q.matmul(&k4.t()?)? * 0.25)?.broadcast_add(&mask)?;
        let want = candle_nn::ops::softmax_last_dim(&w)?.matmul(&v4)?.transpose(1, 2)?.reshape((2, 3, 32))?;
        let diff = (got - want)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-6, "{diff}");
        Ok(())
    }

    /// Half-precision attention with a padded (fully masked) query row stays finite and
    /// matches F32 to the half types' resolution.
    #[test]
    fn half_precision_masks_stay_finite() -> Result<()> {
        let dev = Device::Cpu;
        let q = Tensor::randn(0f32, 1., (1, 2, 3, 8), &dev)?;
        let k = Tensor::randn(0f32, 1., (1, 1, 4, 8), &dev)?;
        let v = Tensor::randn(0f32, 1., (1, 1, 4, 8), &dev)?;
        let pad = [true, true, true, false];
        let allowed = vec![block_mask(&pad, &[false; 4])[..3].to_vec()];
        let mut fully_masked = allowed.clone();
        fully_masked[0][2] = vec![false; 4];
        let want = attention(&q, &k, &v, Some(&additive_mask(&fully_masked, DType::F32, &dev)?), 0.25)?;
        for (dtype, tol) in [(DType::BF16, 3e-2), (DType::F16, 4e-3)] {
            let mask = additive_mask(&fully_masked, dtype, &dev)?;
            let (qh, kh, vh) = (q.to_dtype(dtype)?, k.to_dtype(dtype)?, v.to_dtype(dtype)?);
            let got = attention(&qh, &kh, &vh, Some(&mask), 0.25)?;
            assert_eq!(got.dtype(), dtype);
            let got = got.to_dtype(DType::F32)?;
            let finite = got.flatten_all()?.to_vec1::<f32>()?.iter().all(|x| x.is_finite());
            assert!(finite, "{dtype:?}: non-finite attention output");
            let diff = (got - &want)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(diff < tol, "{dtype:?}: {diff}");
        }
        Ok(())
    }
}
