//! Scaled dot-product attention over an explicit additive mask, with grouped/multi-query K/V,
//! and the big_vision block-mask scheme (`make_att_2d_masks`) used by prefix-LM models.

use candle_core::{CpuStorage, CustomOp2, DType, Device, Layout, Result, Shape, Tensor};
use half::slice::HalfFloatSliceExt;

use super::gemm::{self, GemmPath, PackedBf16};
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
    let k = k.contiguous()?;
    let scores =
        if is_power_of_two(scale) { product(&(q * scale)?, &k, true)? } else { (product(&q, &k, true)? * scale)? };
    let scores = match mask {
        Some(mask) => scores
            .reshape((b_sz, n_kv_heads, n_rep, q_len, kv_len))?
            .broadcast_add(&mask.unsqueeze(1)?)?
            .reshape((b_sz, n_kv_heads, n_rep * q_len, kv_len))?,
        None => scores,
    };
    let probs = softmax_last_dim(&scores)?;
    product(&probs, &v.contiguous()?, false)?.reshape((b_sz, n_heads, q_len, head_dim))?.transpose(1, 2)?.reshape((
        b_sz,
        q_len,
        n_heads * head_dim,
    ))
}

/// `a · bᵀ` (`transpose_b`, `b` `[.., N, K]`) or `a · b` (`b` `[.., K, N]`) over the leading
/// axes of contiguous `a` `[.., M, K]` and `b`: for BF16 on a CPU with a packed path, the packed
/// kernel with `b` packed per call (one F32 sum rounded once, as the references' BF16 `matmul`),
/// else candle's matmul.
fn product(a: &Tensor, b: &Tensor, transpose_b: bool) -> Result<Tensor> {
    match gemm::activation_path() {
        Some(path) if a.dtype() == DType::BF16 && b.dtype() == DType::BF16 && a.device().is_cpu() => {
            a.contiguous()?.apply_op2_no_bwd(b, &ActivationProduct { path, transpose_b })
        }
        _ if transpose_b => a.matmul(&b.t()?),
        _ => a.matmul(b),
    }
}

/// [`product`]'s packed form.
struct ActivationProduct {
    path: GemmPath,
    transpose_b: bool,
}

impl CustomOp2 for ActivationProduct {
    fn name(&self) -> &'static str {
        "packed-bf16-product"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::BF16(a), CpuStorage::BF16(b), Some((a0, a1)), Some((b0, b1))) =
            (s1, s2, l1.contiguous_offsets(), l2.contiguous_offsets())
        else {
            candle_core::bail!("{}: needs contiguous BF16 operands", self.name());
        };
        let (da, db) = (l1.dims(), l2.dims());
        let rank = da.len();
        if rank < 2 || db.len() != rank || da[..rank - 2] != db[..rank - 2] {
            candle_core::bail!("{}: operands of shapes {da:?} and {db:?}", self.name());
        }
        let (m, k) = (da[rank - 2], da[rank - 1]);
        let (n, kb) = if self.transpose_b { (db[rank - 2], db[rank - 1]) } else { (db[rank - 1], db[rank - 2]) };
        if kb != k {
            candle_core::bail!(
                "{}: operands of shapes {da:?} and {db:?} (transposed: {})",
                self.name(),
                self.transpose_b
            );
        }
        let (a, b): (&[u16], &[u16]) = (a[a0..a1].reinterpret_cast(), b[b0..b1].reinterpret_cast());
        let batches: usize = da[..rank - 2].iter().product();
        let mut out = vec![half::bf16::ZERO; batches * m * n];
        let threads = candle_core::utils::get_num_threads();
        for (i, out) in out.chunks_exact_mut((m * n).max(1)).enumerate().take(batches) {
            let bi = &b[i * n * k..(i + 1) * n * k];
            let packed =
                if self.transpose_b { PackedBf16::pack(bi, n, k, None) } else { PackedBf16::pack_kn(bi, k, n).into() };
            packed.matmul(self.path, &a[i * m * k..(i + 1) * m * k], m, out.reinterpret_cast_mut(), threads);
        }
        let mut dims = da.to_vec();
        dims[rank - 1] = n;
        Ok((CpuStorage::BF16(out), Shape::from(dims)))
    }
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

    /// BF16 products on the packed path equal F32 products of the same BF16 values rounded once.
    #[test]
    fn bf16_products_round_once_on_every_layout() -> Result<()> {
        let dev = Device::Cpu;
        let a = Tensor::randn(0f32, 1., (2, 3, 37, 65), &dev)?.to_dtype(DType::BF16)?;
        let bt = Tensor::randn(0f32, 1., (2, 3, 41, 65), &dev)?.to_dtype(DType::BF16)?;
        let bn = Tensor::randn(0f32, 1., (2, 3, 65, 41), &dev)?.to_dtype(DType::BF16)?;
        for (b, transpose) in [(&bt, true), (&bn, false)] {
            let got = product(&a, b, transpose)?;
            assert_eq!(got.dims(), &[2, 3, 37, 41]);
            let (a32, b32) = (a.to_dtype(DType::F32)?, b.to_dtype(DType::F32)?);
            let want = if transpose { a32.matmul(&b32.t()?)? } else { a32.matmul(&b32)? };
            let err = (got.to_dtype(DType::F32)? - &want)?.abs()?;
            // One BF16 rounding: 2⁻⁸ of the value, plus F32 summation order.
            let bound = ((want.abs()? * (1.0 / 256.0))? + 1e-4)?;
            assert_eq!((err.ge(&bound)?).to_dtype(DType::F32)?.sum_all()?.to_scalar::<f32>()?, 0.0, "{transpose}");
        }
        assert!(product(&a, &bn, true).is_err());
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
