//! GELU, exact (erf) and tanh forms, with functions the compiler can vectorise.
//!
//! candle's CPU `gelu_erf` evaluates a scalar f64 `erf` per element (~25 ns each: 82 ms for the
//! 2088 × 1536 activations of one OpenVLA ViT MLP at batch 8), a large share of the vision
//! towers; its tanh `gelu` calls the scalar libm `tanhf` (through `expm1f`), ~10% of a π0
//! forward. Both kernels here are branch-free loops over F32:
//!
//! - erf as `x·P(x²)/Q(x²)` on `[-4, 4]` (beyond it erf rounds to ±1 in F32), an odd degree-13
//!   numerator over an even degree-8 denominator: max |Δerf| 4.5e-7 against the exact function;
//!   the GELU it feeds differs from candle's by at most ~3.5e-7·|x| (tested);
//! - the tanh form as `0.5x(1 + tanh z) = x·σ(2z)`, z = √(2/π)(x + 0.044715x³), with σ from the
//!   softmax kernel's exponential of a non-positive argument (~1 ulp), so it never overflows.
//!
//! Large tensors are split over candle's thread count. Half-precision CPU inputs run through the
//! same kernels widened to F32; other devices use candle's kernels.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};

use super::cpu::{contiguous_f32, par_chunks, par_rows, round_bf16, widen};
use super::softmax::exp_nonpositive;

/// Numerator coefficients of x, x³, …, x¹³.
const ERF_P: [f32; 7] =
    [-1.609_603_3e-2, -2.954_6e-3, -7.349_906_3e-4, -5.692_506_4e-5, -2.101_024e-6, 2.770_681_4e-8, -2.726_142_3e-10];
/// Denominator coefficients of 1, x², …, x⁸.
const ERF_Q: [f32; 5] = [-1.426_473_9e-2, -7.373_329_2e-3, -1.682_827e-3, -2.133_740_6e-4, -1.456_607_2e-5];
/// Elements per thread below which splitting the work costs more than it saves (the split's
/// unit: a tensor of fewer elements runs inline).
const MIN_PER_THREAD: usize = 1 << 15;

#[inline(always)]
fn erf(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = ERF_P[6];
    for &c in ERF_P[..6].iter().rev() {
        p = p * x2 + c;
    }
    let mut q = ERF_Q[4];
    for &c in ERF_Q[..4].iter().rev() {
        q = q * x2 + c;
    }
    (x * p / q).clamp(-1.0, 1.0)
}

fn gelu_erf_in_place(xs: &mut [f32]) {
    for v in xs {
        let x = *v;
        *v = 0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2));
    }
}

fn gelu_tanh_in_place(xs: &mut [f32]) {
    // 2·√(2/π)
    const TWO_SQRT_2_OVER_PI: f32 = std::f32::consts::FRAC_2_SQRT_PI * std::f32::consts::SQRT_2;
    for v in xs {
        let x = *v;
        let t = TWO_SQRT_2_OVER_PI * (x + 0.044_715 * x * x * x);
        // σ(t) = 1/(1 + e^-t) for t ≥ 0 and e^t/(1 + e^t) otherwise, both from e^-|t| ≤ 1.
        let e = exp_nonpositive(-t.abs());
        let sigma = if t >= 0.0 { 1.0 } else { e } / (1.0 + e);
        *v = x * sigma;
    }
}

/// An element-wise F32 map on CPU.
struct Gelu {
    name: &'static str,
    f: fn(&mut [f32]),
}

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        self.name
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let mut out = contiguous_f32(storage, layout, self.name)?.to_vec();
        // Element-wise, so the split never changes a value.
        par_rows(&mut out, MIN_PER_THREAD, |_, chunk| (self.f)(chunk));
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }
}

fn apply(xs: &Tensor, op: &Gelu, fallback: impl Fn(&Tensor) -> Result<Tensor>) -> Result<Tensor> {
    match (xs.device().is_cpu(), xs.dtype()) {
        (true, DType::F32) => xs.contiguous()?.apply_op1_no_bwd(op),
        // candle's CPU half-precision GELU rounds after every operation; PyTorch computes in
        // F32 and rounds once, which widening around the F32 kernel reproduces.
        (true, dtype @ (DType::BF16 | DType::F16)) => {
            xs.to_dtype(DType::F32)?.contiguous()?.apply_op1_no_bwd(op)?.to_dtype(dtype)
        }
        _ => fallback(xs),
    }
}

/// `0.5·x·(1 + erf(x/√2))` (PyTorch's `nn.GELU()`), vectorised for F32 on CPU.
pub fn gelu_erf(xs: &Tensor) -> Result<Tensor> {
    apply(xs, &Gelu { name: "a4a-gelu-erf", f: gelu_erf_in_place }, Tensor::gelu_erf)
}

/// `0.5·x·(1 + tanh(√(2/π)(x + 0.044715x³)))` (`gelu_pytorch_tanh`, flax's default
/// `nn.gelu`), vectorised for F32 on CPU.
pub fn gelu_tanh(xs: &Tensor) -> Result<Tensor> {
    apply(xs, &Gelu { name: "a4a-gelu-tanh", f: gelu_tanh_in_place }, Tensor::gelu)
}

/// `gelu_tanh(gate) · up` (Gemma's MLP: `act(gate_proj(x)) * up_proj(x)`) in one pass over both
/// inputs, the roundings of the reference kept: for BF16 the GELU's output is rounded to BF16
/// and the product computed in F32 and rounded again, as two PyTorch BF16 kernels in a row do.
/// Against the three passes (and two widenings) of the composition it is a fifth of Gemma's
/// non-GEMM time at π0's prefix length. F32 and BF16 on CPU; other dtypes and devices compose
/// candle's ops.
pub fn gelu_tanh_mul(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    if gate.dims() != up.dims() || gate.dtype() != up.dtype() {
        candle_core::bail!(
            "gelu·up: gate {:?} {:?} and up {:?} {:?}",
            gate.dims(),
            gate.dtype(),
            up.dims(),
            up.dtype()
        );
    }
    match (gate.device().is_cpu(), gate.dtype()) {
        (true, DType::F32 | DType::BF16) => gate.contiguous()?.apply_op2_no_bwd(&up.contiguous()?, &GeluTanhMul),
        _ => gelu_tanh(gate)? * up,
    }
}

/// [`gelu_tanh_mul`] of the two halves of the last axis of `x` (`[.., 2F]` → `[.., F]`, gate
/// first): the output of a fused gate/up projection, read in place.
pub fn gelu_tanh_mul_halves(x: &Tensor) -> Result<Tensor> {
    let width = x.dims().last().copied().unwrap_or(0);
    if width % 2 == 1 {
        candle_core::bail!("gelu·up: a fused gate/up output of odd width {width}");
    }
    match (x.device().is_cpu(), x.dtype()) {
        (true, DType::F32 | DType::BF16) => x.contiguous()?.apply_op1_no_bwd(&GeluTanhMulHalves),
        _ => {
            let f = width / 2;
            gelu_tanh_mul(&x.narrow(candle_core::D::Minus1, 0, f)?, &x.narrow(candle_core::D::Minus1, f, f)?)
        }
    }
}

struct GeluTanhMulHalves;

impl CustomOp1 for GeluTanhMulHalves {
    fn name(&self) -> &'static str {
        "a4a-gelu-tanh-mul-halves"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let Some((a, b)) = layout.contiguous_offsets() else {
            candle_core::bail!("gelu·up: needs a contiguous input")
        };
        let mut dims = layout.dims().to_vec();
        let Some(last) = dims.last_mut() else { candle_core::bail!("gelu·up: a scalar input") };
        let f = *last / 2;
        *last = f;
        let rows = (b - a).checked_div(2 * f).unwrap_or(0);
        Ok((gelu_mul_rows((storage, a, 2 * f), (storage, a + f, 2 * f), rows, f)?, Shape::from(dims)))
    }
}

struct GeluTanhMul;

impl candle_core::CustomOp2 for GeluTanhMul {
    fn name(&self) -> &'static str {
        "a4a-gelu-tanh-mul"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (Some((a1, b1)), Some((a2, _))) = (l1.contiguous_offsets(), l2.contiguous_offsets()) else {
            candle_core::bail!("gelu·up: needs contiguous inputs");
        };
        let f = l1.dims().last().copied().unwrap_or(1);
        let rows = (b1 - a1).checked_div(f).unwrap_or(0);
        Ok((gelu_mul_rows((s1, a1, f), (s2, a2, f), rows, f)?, l1.shape().clone()))
    }
}

/// `gelu(gate)·up` over `rows` rows of `f` values, split over the threads; each operand is
/// `(storage, offset of row 0, distance between rows)`, so that separate tensors and the two
/// halves of one stacked output are read the same way.
fn gelu_mul_rows(
    gate: (&CpuStorage, usize, usize),
    up: (&CpuStorage, usize, usize),
    rows: usize,
    f: usize,
) -> Result<CpuStorage> {
    let ((gs, ga, gd), (us, ua, ud)) = (gate, up);
    // Rows per thread task: about MIN_PER_THREAD outputs.
    let per = (MIN_PER_THREAD / f.max(1)).max(1);
    fn each_row<T: Copy + Default + Send + Sync>(
        (g, ga, gd): (&[T], usize, usize),
        (u, ua, ud): (&[T], usize, usize),
        (rows, f, per): (usize, usize, usize),
        kernel: fn(&[T], &[T], &mut [T]),
    ) -> Vec<T> {
        let mut out = vec![T::default(); rows * f];
        if f > 0 {
            par_chunks(&mut out, per * f, |c, chunk| {
                for (i, o) in chunk.chunks_exact_mut(f).enumerate() {
                    let r = c * per + i;
                    kernel(&g[ga + r * gd..][..f], &u[ua + r * ud..][..f], o);
                }
            });
        }
        out
    }
    let shape = (rows, f, per);
    Ok(match (gs, us) {
        (CpuStorage::BF16(g), CpuStorage::BF16(u)) => {
            CpuStorage::BF16(each_row((g, ga, gd), (u, ua, ud), shape, gelu_mul_bf16))
        }
        (CpuStorage::F32(g), CpuStorage::F32(u)) => {
            CpuStorage::F32(each_row((g, ga, gd), (u, ua, ud), shape, gelu_mul_f32))
        }
        _ => candle_core::bail!("gelu·up: F32 or BF16 inputs of one dtype"),
    })
}

fn gelu_mul_f32(gate: &[f32], up: &[f32], out: &mut [f32]) {
    out.copy_from_slice(gate);
    gelu_tanh_in_place(out);
    for (o, &u) in out.iter_mut().zip(up) {
        *o *= u;
    }
}

fn gelu_mul_bf16(gate: &[half::bf16], up: &[half::bf16], out: &mut [half::bf16]) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F.
        return unsafe { gelu_mul_bf16_avx512(gate, up, out) };
    }
    gelu_mul_bf16_body(gate, up, out)
}

/// The same loop compiled for AVX-512 (the build's baseline is SSE2).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gelu_mul_bf16_avx512(gate: &[half::bf16], up: &[half::bf16], out: &mut [half::bf16]) {
    gelu_mul_bf16_body(gate, up, out)
}

#[inline(always)]
fn gelu_mul_bf16_body(gate: &[half::bf16], up: &[half::bf16], out: &mut [half::bf16]) {
    const BLOCK: usize = 256;
    let mut buf = [0f32; BLOCK];
    for ((g, u), o) in gate.chunks(BLOCK).zip(up.chunks(BLOCK)).zip(out.chunks_mut(BLOCK)) {
        let buf = &mut buf[..g.len()];
        for (b, &g) in buf.iter_mut().zip(g) {
            *b = widen(g.to_bits());
        }
        gelu_tanh_in_place(buf);
        for ((o, &b), &u) in o.iter_mut().zip(buf.iter()).zip(u) {
            *o = half::bf16::from_bits(round_bf16(widen(round_bf16(b)) * widen(u.to_bits())));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn bf16_rounding_matches_half() {
        let mut s = 1u64;
        for _ in 0..200_000 {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let x = f32::from_bits((s >> 32) as u32);
            assert_eq!(round_bf16(x), half::bf16::from_f32(x).to_bits(), "{x:e} ({:#x})", x.to_bits());
        }
        for x in [0.0, -0.0, f32::INFINITY, f32::NEG_INFINITY, f32::MAX, f32::MIN_POSITIVE, 1.0 + f32::EPSILON] {
            assert_eq!(round_bf16(x), half::bf16::from_f32(x).to_bits(), "{x:e}");
        }
    }

    /// The fused op gives exactly what the composition of the reference's two kernels gives.
    #[test]
    fn gelu_mul_equals_the_composition_bit_for_bit() -> Result<()> {
        let dev = Device::Cpu;
        // Large enough for the threaded path, with a ragged last chunk.
        for shape in [(3, 7), (5, 40_001)] {
            let gate = (Tensor::randn(0f32, 3., shape, &dev)?).to_dtype(DType::BF16)?;
            let up = (Tensor::randn(0f32, 3., shape, &dev)?).to_dtype(DType::BF16)?;
            let want = (gelu_tanh(&gate)?.to_dtype(DType::F32)? * up.to_dtype(DType::F32)?)?.to_dtype(DType::BF16)?;
            let got = gelu_tanh_mul(&gate, &up)?;
            assert_eq!(got.dtype(), DType::BF16);
            let (got, want) =
                (got.flatten_all()?.to_vec1::<half::bf16>()?, want.flatten_all()?.to_vec1::<half::bf16>()?);
            assert!(got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()), "{shape:?}");
            let (gate, up) = (gate.to_dtype(DType::F32)?, up.to_dtype(DType::F32)?);
            let want = (gelu_tanh(&gate)? * &up)?.flatten_all()?.to_vec1::<f32>()?;
            let got = gelu_tanh_mul(&gate, &up)?.flatten_all()?.to_vec1::<f32>()?;
            assert_eq!(got, want, "{shape:?} f32");
        }
        assert!(gelu_tanh_mul(&Tensor::zeros(3, DType::F32, &dev)?, &Tensor::zeros(4, DType::F32, &dev)?).is_err());
        // The halves of one fused output give the same bits.
        for dtype in [DType::BF16, DType::F32] {
            let x = Tensor::randn(0f32, 3., (2, 700, 64), &dev)?.to_dtype(dtype)?;
            let want = gelu_tanh_mul(&x.narrow(2, 0, 32)?, &x.narrow(2, 32, 32)?)?.to_dtype(DType::F32)?;
            let got = gelu_tanh_mul_halves(&x)?;
            assert_eq!(got.dims(), &[2, 700, 32]);
            assert_eq!(got.to_dtype(DType::F32)?.to_vec3::<f32>()?, want.to_vec3::<f32>()?, "{dtype:?}");
        }
        assert!(gelu_tanh_mul_halves(&Tensor::zeros((2, 3), DType::F32, &dev)?).is_err());
        Ok(())
    }

    #[test]
    fn erf_matches_the_exact_function() {
        let mut worst = 0f64;
        for i in -600_000..=600_000 {
            let x = i as f64 * 1e-5;
            let exact = candle_core::cpu::erf::erf_f64(x);
            worst = worst.max((f64::from(erf(x as f32)) - exact).abs());
        }
        assert!(worst < 5e-7, "max |Δerf| {worst}");
        assert_eq!(erf(0.0), 0.0);
        assert_eq!(erf(-30.0), -erf(30.0));
        assert!((erf(9.0) - 1.0).abs() < 1e-6);
    }

    /// How far `gelu_erf(xs)` exceeds candle's value plus the stated bound (≤ 0 passes).
    fn excess(xs: &Tensor) -> Result<f32> {
        let want = xs.gelu_erf()?;
        let got = gelu_erf(xs)?;
        assert_eq!(got.dims(), want.dims());
        let bound = (xs.abs()? * 3.5e-7)?.broadcast_add(&Tensor::new(1e-7f32, xs.device())?)?;
        ((got - want)?.abs()? - bound)?.max_all()?.to_scalar::<f32>()
    }

    #[test]
    fn gelu_matches_candle_on_every_path() -> Result<()> {
        let dev = Device::Cpu;
        // Large enough for the threaded path, and a transposed (non-contiguous) view.
        let xs = (Tensor::randn(0f32, 3., (300, 512), &dev)?).t()?;
        assert!(excess(&xs)? <= 0.0);
        let small = Tensor::new(&[-40f32, -6., -1.5, 0.0, 0.3, 2.0, 40.0], &dev)?;
        assert!(excess(&small)? <= 0.0);
        Ok(())
    }

    /// Half-precision inputs give the F32 result rounded once, as PyTorch's CPU kernels do.
    #[test]
    fn half_precision_gelu_rounds_once() -> Result<()> {
        let xs = Tensor::randn(0f32, 3., (7, 300), &Device::Cpu)?;
        for dtype in [DType::BF16, DType::F16] {
            let xh = xs.to_dtype(dtype)?;
            for f in [gelu_tanh, gelu_erf] {
                let got = f(&xh)?;
                assert_eq!(got.dtype(), dtype);
                let want = f(&xh.to_dtype(DType::F32)?)?.to_dtype(dtype)?;
                let d = (got.to_dtype(DType::F32)? - want.to_dtype(DType::F32)?)?.abs()?.max_all()?;
                assert_eq!(d.to_scalar::<f32>()?, 0.0, "{dtype:?}");
            }
        }
        Ok(())
    }

    #[test]
    fn gelu_tanh_matches_the_f64_formula() -> Result<()> {
        let dev = Device::Cpu;
        let xs = (Tensor::randn(0f32, 3., (300, 512), &dev)?).t()?;
        let small = Tensor::new(&[-60f32, -9., -3., -0.5, 0.0, 1e-3, 0.7, 4.0, 60.0], &dev)?;
        for t in [xs, small] {
            let got = gelu_tanh(&t)?.flatten_all()?.to_vec1::<f32>()?;
            let x = t.flatten_all()?.to_vec1::<f32>()?;
            for (&x, &g) in x.iter().zip(&got) {
                let x64 = f64::from(x);
                // x·σ(2z): the same function without 1 + tanh's cancellation for x ≪ 0.
                let z = (2.0 / std::f64::consts::PI).sqrt() * (x64 + 0.044715 * x64.powi(3));
                let want = x64 / (1.0 + (-2.0 * z).exp());
                // For x < 0, σ(2z) ≈ e^{2z} turns the F32 rounding of 2z (a few ulps of it, from
                // the cubic) into that many ulps times |2z| of the result.
                let ulps = 4.0 + 6.0 * z.abs();
                let tol = ulps * f64::from(f32::EPSILON) * want.abs() + 1e-30; // + flushed underflow
                assert!(
                    (f64::from(g) - want).abs() <= tol,
                    "x {x}: {g} vs {want}, {} ulp",
                    (f64::from(g) - want).abs() / (f64::from(f32::EPSILON) * want.abs())
                );
            }
        }
        Ok(())
    }
}
