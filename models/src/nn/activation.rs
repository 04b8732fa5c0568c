//! GELU in its exact (erf) form with an `erf` the compiler can vectorise.
//!
//! candle's CPU `gelu_erf` evaluates a scalar f64 `erf` per element (~25 ns each: 82 ms for the
//! 2088 × 1536 activations of one OpenVLA ViT MLP at batch 8), a large share of the vision
//! towers. This kernel evaluates erf in F32 as `x·P(x²)/Q(x²)` on `[-4, 4]` (beyond it erf
//! rounds to ±1 in F32), with an odd degree-13 numerator and an even degree-8 denominator:
//! branch-free, so each loop vectorises. Max |Δerf| 4.5e-7 against the exact function; the GELU
//! it feeds differs from candle's by at most ~3.5e-7·|x| (tested). Other devices and dtypes use
//! candle's kernel.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};

/// Numerator coefficients of x, x³, …, x¹³.
const ERF_P: [f32; 7] =
    [-1.609_603_3e-2, -2.954_6e-3, -7.349_906_3e-4, -5.692_506_4e-5, -2.101_024e-6, 2.770_681_4e-8, -2.726_142_3e-10];
/// Denominator coefficients of 1, x², …, x⁸.
const ERF_Q: [f32; 5] = [-1.426_473_9e-2, -7.373_329_2e-3, -1.682_827e-3, -2.133_740_6e-4, -1.456_607_2e-5];
/// Elements per thread below which splitting the work costs more than it saves.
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

fn gelu_slice(src: &[f32], dst: &mut [f32]) {
    for (d, &x) in dst.iter_mut().zip(src) {
        *d = 0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2));
    }
}

struct GeluErf;

impl CustomOp1 for GeluErf {
    fn name(&self) -> &'static str {
        "a4a-gelu-erf"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(src) = storage else { candle_core::bail!("gelu kernel: F32 only") };
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("gelu kernel: input has to be contiguous")
        };
        let src = &src[start..end];
        let mut dst = vec![0f32; src.len()];
        // Element-wise, so the split never changes a value; the thread count is candle's
        // (RAYON_NUM_THREADS or the cores), as for its own kernels.
        let threads = candle_core::utils::get_num_threads().min(src.len() / MIN_PER_THREAD).max(1);
        if threads == 1 {
            gelu_slice(src, &mut dst);
        } else {
            let per = src.len().div_ceil(threads);
            std::thread::scope(|s| {
                for (sc, dc) in src.chunks(per).zip(dst.chunks_mut(per)) {
                    s.spawn(move || gelu_slice(sc, dc));
                }
            });
        }
        Ok((CpuStorage::F32(dst), layout.shape().clone()))
    }
}

/// `0.5·x·(1 + erf(x/√2))` (PyTorch's `nn.GELU()`), vectorised for F32 on CPU.
pub fn gelu_erf(xs: &Tensor) -> Result<Tensor> {
    if xs.device().is_cpu() && xs.dtype() == DType::F32 {
        xs.contiguous()?.apply_op1_no_bwd(&GeluErf)
    } else {
        xs.gelu_erf()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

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
}
