//! `nn.Linear`: `y = x · Wᵀ + b`, with the same constructors as candle's, whose BF16 weights on
//! the CPU run on the packed GEMM of [`super::gemm`] when the CPU has a path for it.
//!
//! The decision is made once, when the layer is built, unless the process path is
//! [`GemmPath::Portable`]:
//! - a BF16 weight on the CPU is packed (and the original dropped, so memory holds one BF16
//!   copy) and runs BF16 in, BF16 out;
//! - an F32 weight whose every value is a BF16 value (a BF16 checkpoint loaded into a layer the
//!   references keep in F32: SigLIP, the projector and the interfaces of π0 in its BF16 layout,
//!   every layer of a BF16 checkpoint run with `--dtype f32`) is packed as BF16 too, losslessly,
//!   and runs F32 in, F32 out on AVX-512F hosts: the F32 layer's products from half its memory;
//! - every other weight (F32 values that BF16 cannot hold, F16, any GPU) is candle's `Linear`
//!   unchanged.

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
    /// BF16 or, for a BF16-exact F32 weight, F32 activations (`input`) against the packed weight.
    Packed {
        packed: Arc<PackedBf16>,
        path: GemmPath,
        input: DType,
        bias: Option<Tensor>,
    },
}

impl Linear {
    /// A layer of `weight` (`(out, in)`) and `bias` (`(out,)`).
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Linear {
        let path = gemm::path();
        if path != GemmPath::Portable {
            if let Some(packed) = pack(&weight, bias.as_ref()) {
                return Linear(Repr::Packed { packed, path, input: DType::BF16, bias });
            }
            if GemmPath::Avx512.supported()
                && let Some(packed) = pack_bf16_exact(&weight, bias.as_ref())
            {
                return Linear(Repr::Packed { packed, path: GemmPath::Avx512, input: DType::F32, bias });
            }
        }
        Linear(Repr::Candle(candle_nn::Linear::new(weight, bias)))
    }

    /// A layer whose weight is shared with another module (a tied embedding): kept as it is,
    /// since packing would hold the weight twice.
    pub fn shared(weight: Tensor) -> Linear {
        Linear(Repr::Candle(candle_nn::Linear::new(weight, None)))
    }

    /// One layer computing `parts` side by side (`y = [y₁, y₂, …]` along the last axis): the
    /// q/k/v or gate/up projections of one input as one product, so that the activations are
    /// read once and one call is dispatched instead of several. `None` where the parts cannot
    /// share a product (candle layers, different inputs or paths, a part but the last that does
    /// not fill whole panels of the packed layout); callers keep the parts then.
    pub fn fused(parts: &[&Linear]) -> Option<Linear> {
        let mut packed = Vec::with_capacity(parts.len());
        let mut biases = Vec::with_capacity(parts.len());
        let (mut path0, mut input0) = (None, None);
        for part in parts {
            let Repr::Packed { packed: p, path, input, bias } = &part.0 else { return None };
            if path0.get_or_insert(*path) != path || input0.get_or_insert(*input) != input {
                return None;
            }
            packed.push(p.as_ref());
            biases.extend(bias.clone());
        }
        let stacked = Arc::new(PackedBf16::concat(&packed)?);
        let bias = match biases.len() {
            0 => None,
            n if n == parts.len() => Some(Tensor::cat(&biases, 0).ok()?),
            _ => return None,
        };
        Some(Linear(Repr::Packed { packed: stacked, path: path0?, input: input0?, bias }))
    }

    /// Output features.
    pub fn out_features(&self) -> usize {
        match &self.0 {
            Repr::Candle(l) => l.weight().dim(0).unwrap_or(0),
            Repr::Packed { packed, .. } => packed.n(),
        }
    }

    /// The weight, `(out, in)` (unpacked again if it is packed: for inspection, not hot paths).
    pub fn weight(&self) -> Result<Tensor> {
        match &self.0 {
            Repr::Candle(l) => Ok(l.weight().clone()),
            Repr::Packed { packed, input, .. } => {
                let bits = packed.unpack();
                Tensor::from_vec(
                    bits.reinterpret_cast::<half::bf16>().to_vec(),
                    (packed.n(), packed.k()),
                    &Device::Cpu,
                )?
                .to_dtype(*input)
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

    /// The GEMM path this layer runs on ([`GemmPath::Avx512`] for F32 activations against a
    /// packed BF16-exact weight).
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
            Repr::Packed { packed, path, input, .. } => {
                if xs.dtype() != *input || !xs.device().is_cpu() {
                    candle_core::bail!(
                        "linear: a {:?} CPU layer of {}×{} got a {:?} input on {:?}",
                        input,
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

/// Several projections of one input (q/k/v, gate/up): one stacked product where
/// [`Linear::fused`] allows it, else one product each.
#[derive(Clone, Debug)]
pub enum Projections {
    /// The stacked layer and each part's output width.
    Fused { layer: Linear, widths: Vec<usize> },
    /// The parts as they are.
    Separate(Vec<Linear>),
}

impl Projections {
    /// Stacks `parts` if it can (the parts are dropped then: one copy of the weights stays).
    pub fn new(parts: Vec<Linear>) -> Self {
        match Linear::fused(&parts.iter().collect::<Vec<_>>()) {
            Some(layer) => Projections::Fused { layer, widths: parts.iter().map(Linear::out_features).collect() },
            None => Projections::Separate(parts),
        }
    }

    /// The stacked layer, if the parts were stacked.
    pub fn stacked(&self) -> Option<&Linear> {
        match self {
            Projections::Fused { layer, .. } => Some(layer),
            Projections::Separate(_) => None,
        }
    }

    /// The outputs of parts `from..` for `xs` (views of the stacked output when fused, which
    /// computes every part).
    pub fn outputs(&self, xs: &Tensor, from: usize) -> Result<Vec<Tensor>> {
        match self {
            Projections::Fused { layer, widths } => {
                let all = layer.forward(xs)?;
                let mut at = widths[..from.min(widths.len())].iter().sum::<usize>();
                let mut out = Vec::with_capacity(widths.len().saturating_sub(from));
                for &w in widths.iter().skip(from) {
                    out.push(all.narrow(candle_core::D::Minus1, at, w)?);
                    at += w;
                }
                Ok(out)
            }
            Projections::Separate(parts) => parts.iter().skip(from).map(|l| l.forward(xs)).collect(),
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

/// The packed form of a contiguous 2-D F32 CPU weight whose every value is a BF16 value (the
/// low 16 bits zero: nothing is lost), with its F32 bias; `None` for any other.
fn pack_bf16_exact(weight: &Tensor, bias: Option<&Tensor>) -> Option<Arc<PackedBf16>> {
    let &[n, k] = weight.dims() else { return None };
    if weight.dtype() != DType::F32 || !weight.device().is_cpu() {
        return None;
    }
    let bias = match bias {
        Some(b) if b.dims() == [n] && b.dtype() == DType::F32 => Some(b.to_vec1::<f32>().ok()?),
        Some(_) => return None,
        None => None,
    };
    let (storage, layout) = weight.storage_and_layout();
    let (Storage::Cpu(CpuStorage::F32(values)), Some((a, b))) = (&*storage, layout.contiguous_offsets()) else {
        return None;
    };
    let values = &values[a..b];
    if values.iter().any(|v| v.to_bits() & 0xffff != 0) {
        return None;
    }
    let bits: Vec<u16> = values.iter().map(|v| (v.to_bits() >> 16) as u16).collect();
    Some(PackedBf16::pack(&bits, n, k, bias))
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
        let Some((a, b)) = layout.contiguous_offsets() else {
            candle_core::bail!("packed-bf16-linear: needs a contiguous input");
        };
        let k = self.packed.k();
        let mut dims = layout.dims().to_vec();
        match dims.last_mut() {
            Some(last) if *last == k => *last = self.packed.n(),
            _ => candle_core::bail!("linear: an input of shape {:?} for a layer of {k} inputs", layout.dims()),
        }
        let m = (b - a) / k.max(1);
        let threads = candle_core::utils::get_num_threads();
        let out = match storage {
            CpuStorage::BF16(values) => {
                let mut out = vec![half::bf16::ZERO; m * self.packed.n()];
                self.packed.matmul(self.path, values[a..b].reinterpret_cast(), m, out.reinterpret_cast_mut(), threads);
                CpuStorage::BF16(out)
            }
            CpuStorage::F32(values) => {
                let mut out = vec![0f32; m * self.packed.n()];
                self.packed.matmul_f32(&values[a..b], m, &mut out, threads);
                CpuStorage::F32(out)
            }
            _ => candle_core::bail!("packed-bf16-linear: needs an F32 or BF16 input"),
        };
        Ok((out, Shape::from(dims)))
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
    fn a_bf16_exact_f32_weight_runs_f32_and_any_other_stays_candle() -> Result<()> {
        let dev = Device::Cpu;
        let exact = Tensor::randn(0f32, 0.5, (70, 97), &dev)?.to_dtype(DType::BF16)?.to_dtype(DType::F32)?;
        let inexact = (&exact + 1e-4)?;
        let b = Tensor::randn(0f32, 0.5, 70, &dev)?;
        let x = Tensor::randn(0f32, 1.0, (2, 9, 97), &dev)?;
        let reference = candle_nn::Linear::new(exact.clone(), Some(b.clone())).forward(&x)?;
        let layer = Linear::new(exact.clone(), Some(b.clone()));
        let packs = gemm::path() != GemmPath::Portable && GemmPath::Avx512.supported();
        assert_eq!(layer.path() == GemmPath::Avx512, packs);
        assert_eq!(layer.weight()?.to_vec2::<f32>()?, exact.to_vec2::<f32>()?);
        let got = layer.forward(&x)?;
        assert_eq!(got.dtype(), DType::F32);
        let err = (got - &reference)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        // Nothing is rounded: the two F32 GEMMs differ only in their summation order.
        assert!(err <= 1e-5, "{err}");
        assert_eq!(Linear::new(inexact, Some(b)).path(), GemmPath::Portable);
        Ok(())
    }

    #[test]
    fn a_fused_layer_computes_its_parts_side_by_side() -> Result<()> {
        let dev = Device::Cpu;
        let w = |n: usize| Tensor::randn(0f32, 0.5, (n, 40), &dev)?.to_dtype(DType::BF16);
        let (a, b, c) = (Linear::new(w(64)?, None), Linear::new(w(32)?, None), Linear::new(w(19)?, None));
        let x = Tensor::randn(0f32, 1.0, (3, 5, 40), &dev)?.to_dtype(DType::BF16)?;
        match Linear::fused(&[&a, &b, &c]) {
            Some(f) => {
                assert_eq!(f.out_features(), 115);
                let want = Tensor::cat(&[a.forward(&x)?, b.forward(&x)?, c.forward(&x)?], 2)?;
                let got = f.forward(&x)?;
                assert_eq!(got.to_dtype(DType::F32)?.to_vec3::<f32>()?, want.to_dtype(DType::F32)?.to_vec3::<f32>()?);
            }
            None => assert_eq!(a.path(), GemmPath::Portable),
        }
        // A part before the last that leaves a panel half full cannot be stacked.
        assert!(Linear::fused(&[&c, &a]).is_none());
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
