//! `nn.Linear`: `y = x · Wᵀ + b`, with the same constructors as candle's, whose BF16 weights on
//! the CPU run on the packed GEMM of [`super::gemm`] when the CPU has a path for it.
//!
//! The decision is made once, when the layer is built: a BF16 weight on the CPU is packed (and
//! the original dropped, so memory holds one BF16 copy) unless the process path is
//! [`GemmPath::Portable`]; every other weight (F32, F16, any GPU) is candle's `Linear` unchanged.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, DType, Device, Layout, Module, Result, Shape, Storage, Tensor};
use candle_nn::VarBuilder;
use half::slice::{HalfBitsSliceExt, HalfFloatSliceExt};

use super::gemm::{self, GemmPath, PackedBf16};

/// A linear layer (see the module documentation).
#[derive(Clone, Debug)]
pub struct Linear(Repr);

#[derive(Clone, Debug)]
enum Repr {
    Candle(candle_nn::Linear),
    Packed { packed: Arc<PackedBf16>, path: GemmPath, bias: Option<Tensor> },
}

impl Linear {
    /// A layer of `weight` (`(out, in)`) and `bias` (`(out,)`).
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Linear {
        let path = gemm::path();
        if path != GemmPath::Portable
            && let Some(packed) = pack(&weight, bias.as_ref())
        {
            return Linear(Repr::Packed { packed, path, bias });
        }
        Linear(Repr::Candle(candle_nn::Linear::new(weight, bias)))
    }

    /// A layer whose weight is shared with another module (a tied embedding): kept as it is,
    /// since packing would hold the weight twice.
    pub fn shared(weight: Tensor) -> Linear {
        Linear(Repr::Candle(candle_nn::Linear::new(weight, None)))
    }

    /// The weight, `(out, in)` (unpacked again if it is packed: for inspection, not hot paths).
    pub fn weight(&self) -> Result<Tensor> {
        match &self.0 {
            Repr::Candle(l) => Ok(l.weight().clone()),
            Repr::Packed { packed, .. } => {
                let bits = packed.unpack();
                Tensor::from_vec(bits.reinterpret_cast::<half::bf16>().to_vec(), (packed.n(), packed.k()), &Device::Cpu)
            }
        }
    }

    /// The bias, if any.
    pub fn bias(&self) -> Option<&Tensor> {
        match &self.0 {
            Repr::Candle(l) => l.bias(),
            Repr::Packed { bias, .. } => bias.as_ref(),
        }
    }

    /// The GEMM path this layer runs on.
    pub fn path(&self) -> GemmPath {
        match &self.0 {
            Repr::Candle(_) => GemmPath::Portable,
            Repr::Packed { path, .. } => *path,
        }
    }
}

impl Module for Linear {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        match &self.0 {
            Repr::Candle(l) => l.forward(xs),
            Repr::Packed { packed, path, .. } => {
                if xs.dtype() != DType::BF16 || !xs.device().is_cpu() {
                    candle_core::bail!(
                        "linear: a BF16 CPU layer of {}×{} got a {:?} input on {:?}",
                        packed.n(),
                        packed.k(),
                        xs.dtype(),
                        xs.device().location()
                    );
                }
                xs.contiguous()?.apply_op1_no_bwd(&PackedLinear { packed: packed.clone(), path: *path })
            }
        }
    }
}

/// A linear layer of `in_dim → out_dim` with a bias, from `weight` and `bias` under `vb`.
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let weight = vb.get((out_dim, in_dim), "weight")?;
    let bias = vb.get(out_dim, "bias")?;
    Ok(Linear::new(weight, Some(bias)))
}

/// A linear layer of `in_dim → out_dim` without a bias.
pub fn linear_no_bias(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let weight = vb.get((out_dim, in_dim), "weight")?;
    Ok(Linear::new(weight, None))
}

/// The packed form of a contiguous 2-D BF16 CPU weight, or `None` for any other.
fn pack(weight: &Tensor, bias: Option<&Tensor>) -> Option<Arc<PackedBf16>> {
    let &[n, k] = weight.dims() else { return None };
    if weight.dtype() != DType::BF16 || !weight.device().is_cpu() {
        return None;
    }
    let bias = match bias {
        Some(b) if b.dims() == [n] && b.dtype() == DType::BF16 => {
            Some(b.to_dtype(DType::F32).and_then(|b| b.to_vec1::<f32>()).ok()?)
        }
        Some(_) => return None,
        None => None,
    };
    let (storage, layout) = weight.storage_and_layout();
    let (Storage::Cpu(CpuStorage::BF16(values)), Some((a, b))) = (&*storage, layout.contiguous_offsets()) else {
        return None;
    };
    Some(PackedBf16::for_path(gemm::path(), values[a..b].reinterpret_cast(), n, k, bias))
}

/// The product as a candle op, so that it sits in a tensor expression like any other.
struct PackedLinear {
    packed: Arc<PackedBf16>,
    path: GemmPath,
}

impl CustomOp1 for PackedLinear {
    fn name(&self) -> &'static str {
        "packed-bf16-linear"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::BF16(values), Some((a, b))) = (storage, layout.contiguous_offsets()) else {
            candle_core::bail!("packed-bf16-linear: needs a contiguous BF16 input");
        };
        let k = self.packed.k();
        let mut dims = layout.dims().to_vec();
        match dims.last_mut() {
            Some(last) if *last == k => *last = self.packed.n(),
            _ => candle_core::bail!("linear: an input of shape {:?} for a layer of {k} inputs", layout.dims()),
        }
        let m = (b - a) / k.max(1);
        let mut out = vec![half::bf16::ZERO; m * self.packed.n()];
        let threads = candle_core::utils::get_num_threads();
        self.packed.matmul(self.path, values[a..b].reinterpret_cast(), m, out.reinterpret_cast_mut(), threads);
        Ok((CpuStorage::BF16(out), Shape::from(dims)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn packed_and_candle_layers_agree_on_every_input_rank() -> Result<()> {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 0.5, (70, 96), &dev)?.to_dtype(DType::BF16)?;
        let b = Tensor::randn(0f32, 0.5, 70, &dev)?.to_dtype(DType::BF16)?;
        let layer = Linear::new(w.clone(), Some(b.clone()));
        assert_eq!(layer.weight()?.to_dtype(DType::F32)?.to_vec2::<f32>()?, w.to_dtype(DType::F32)?.to_vec2::<f32>()?);
        let reference = candle_nn::Linear::new(w.to_dtype(DType::F32)?, Some(b.to_dtype(DType::F32)?));
        for shape in [vec![5, 96], vec![2, 9, 96], vec![2, 3, 4, 96]] {
            let x = Tensor::randn(0f32, 1.0, shape.as_slice(), &dev)?.to_dtype(DType::BF16)?;
            let got = layer.forward(&x)?.to_dtype(DType::F32)?;
            let want = reference.forward(&x.to_dtype(DType::F32)?)?;
            assert_eq!(got.dims(), want.dims());
            let err = (got - &want)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
            let scale = want.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
            // Two BF16 roundings of each output (the product, then the bias): 2⁻⁷ of the largest.
            assert!(err <= scale / 128.0 + 1e-3, "{shape:?} ({}): {err} of {scale}", layer.path().name());
        }
        Ok(())
    }

    #[test]
    fn a_wrong_input_is_an_error_not_a_panic() -> Result<()> {
        let dev = Device::Cpu;
        let layer = Linear::new(Tensor::zeros((4, 6), DType::BF16, &dev)?, None);
        assert!(layer.forward(&Tensor::zeros((2, 5), DType::BF16, &dev)?).is_err());
        assert!(layer.forward(&Tensor::zeros((2, 6), DType::F32, &dev)?).is_err());
        Ok(())
    }
}
