//! Gemma decoder stack as π0/π0.5 use it (LeRobot's `PiGemma`): "(1 + w)" RMSNorm or adaptive
//! RMSNorm (adaRMS, scale/shift/gate from a conditioning vector) with gated residuals,
//! grouped/multi-query attention over an explicit additive mask, RoPE from explicit positions,
//! and an external per-layer K/V prefix that a later pass attends to.
//!
//! The stack computes in the dtype of its VarBuilder (inputs are cast to it on entry, as
//! `PiGemmaModel.forward` does); the norms keep F32 parameters and compute in F32, returning the
//! stack's dtype (`PiGemmaRMSNorm`), and the K/V, masks and RoPE tables are in the stack's dtype.
//!
//! Reference: Gemma (arXiv:2403.08295); `transformers/models/gemma/modeling_gemma.py` and
//! `lerobot/policies/pi_gemma.py` (lerobot 0.6.1).

use candle_core::{D, DType, Device, Result, Tensor};
use candle_nn::{Module, VarBuilder};

use crate::nn::linear::{Linear, Projections, linear, linear_no_bias};

use super::activation::{gelu_tanh_mul, gelu_tanh_mul_halves};
use super::attention::attention;
use super::rope::{self, RotaryEmbedding};

/// Sizes of one Gemma stack (read from tensor shapes by the families that use it).
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Width of the residual stream.
    pub hidden_size: usize,
    /// Width of the gated MLP.
    pub intermediate_size: usize,
    /// Decoder layers.
    pub num_hidden_layers: usize,
    /// Query heads.
    pub num_attention_heads: usize,
    /// Key/value heads.
    pub num_key_value_heads: usize,
    /// Size of one head.
    pub head_dim: usize,
    /// RMSNorm epsilon.
    pub rms_norm_eps: f64,
    /// RoPE base.
    pub rope_theta: f64,
    /// Width of the adaRMS conditioning vector; `None` for plain "(1 + w)" norms.
    pub adarms_cond_dim: Option<usize>,
}

/// K/V of one layer, `[B, Hkv, L, D]`, K already rotated.
#[derive(Debug, Clone)]
pub struct LayerKv {
    /// Keys after RoPE.
    pub k: Tensor,
    /// Values.
    pub v: Tensor,
}

/// RMSNorm with Gemma's "(1 + w)" weight, or its adaptive variant. Parameters are F32 and the
/// norm computes in F32 whatever the stack's dtype (LeRobot keeps `*layernorm*` and `norm`
/// parameters F32 in its bfloat16 mode, §1.7).
#[derive(Debug, Clone)]
enum Norm {
    /// `alpha = 1 + weight`, folded at load in F32.
    Plain { alpha: Tensor, eps: f32 },
    /// `dense(cond) -> (scale, shift, gate)`.
    Adaptive { dense: Linear, ones: Tensor, eps: f32 },
}

impl Norm {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let vb = vb.to_dtype(DType::F32);
        let eps = cfg.rms_norm_eps as f32;
        match cfg.adarms_cond_dim {
            None => Ok(Norm::Plain { alpha: (vb.get(cfg.hidden_size, "weight")? + 1.0)?, eps }),
            Some(cond_dim) => {
                let dense = linear(cond_dim, 3 * cfg.hidden_size, vb.pp("dense"))?;
                let ones = Tensor::ones(cfg.hidden_size, vb.dtype(), vb.device())?;
                Ok(Norm::Adaptive { dense, ones, eps })
            }
        }
    }

    /// Normalised `xs` and, for the adaptive norm, the residual gate `[B, 1, W]`, both in `xs`'s
    /// dtype.
    fn forward(&self, xs: &Tensor, cond: Option<&Tensor>) -> Result<(Tensor, Option<Tensor>)> {
        let dtype = xs.dtype();
        let xs = xs.to_dtype(DType::F32)?.contiguous()?;
        match self {
            Norm::Plain { alpha, eps } => Ok((candle_nn::ops::rms_norm(&xs, alpha, *eps)?.to_dtype(dtype)?, None)),
            Norm::Adaptive { dense, ones, eps } => {
                let Some(cond) = cond else { candle_core::bail!("an adaptive RMSNorm needs a conditioning vector") };
                let modulation = dense.forward(&cond.to_dtype(DType::F32)?)?.unsqueeze(1)?;
                let chunks = modulation.chunk(3, D::Minus1)?;
                let normed = candle_nn::ops::rms_norm(&xs, ones, *eps)?;
                let ys = normed.broadcast_mul(&(&chunks[0] + 1.0)?)?.broadcast_add(&chunks[1])?;
                Ok((ys.to_dtype(dtype)?, Some(chunks[2].to_dtype(dtype)?)))
            }
        }
    }
}

fn gated_residual(xs: &Tensor, ys: &Tensor, gate: Option<&Tensor>) -> Result<Tensor> {
    match gate {
        Some(g) => xs + ys.broadcast_mul(g)?,
        None => xs + ys,
    }
}

#[derive(Debug, Clone)]
struct Attention {
    /// q, k, v.
    qkv: Projections,
    o_proj: Linear,
    num_heads: usize,
    num_kv_heads: usize,
    head_dim: usize,
}

impl Attention {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let (h, hd) = (cfg.hidden_size, cfg.head_dim);
        let (q_width, kv_width) = (cfg.num_attention_heads * hd, cfg.num_key_value_heads * hd);
        Ok(Attention {
            qkv: Projections::new(vec![
                linear_no_bias(h, q_width, vb.pp("q_proj"))?,
                linear_no_bias(h, kv_width, vb.pp("k_proj"))?,
                linear_no_bias(h, kv_width, vb.pp("v_proj"))?,
            ]),
            o_proj: linear_no_bias(cfg.num_attention_heads * hd, h, vb.pp("o_proj"))?,
            num_heads: cfg.num_attention_heads,
            num_kv_heads: cfg.num_key_value_heads,
            head_dim: hd,
        })
    }

    fn heads(&self, xs: Tensor, n: usize) -> Result<Tensor> {
        let (b_sz, seq_len, _) = xs.dims3()?;
        xs.reshape((b_sz, seq_len, n, self.head_dim))?.transpose(1, 2)
    }

    /// This pass's K (rotated) and V from their projections.
    fn kv_of(&self, k: &Tensor, v: &Tensor, cos_sin: &(Tensor, Tensor)) -> Result<LayerKv> {
        let k = self.heads(k.clone(), self.num_kv_heads)?;
        let v = self.heads(v.clone(), self.num_kv_heads)?.contiguous()?;
        Ok(LayerKv { k: rope::apply(&k, &cos_sin.0, &cos_sin.1)?, v })
    }

    /// This pass's K (rotated) and V.
    fn kv(&self, xs: &Tensor, cos_sin: &(Tensor, Tensor)) -> Result<LayerKv> {
        let kv = self.qkv.outputs(xs, 1)?;
        self.kv_of(&kv[0], &kv[1], cos_sin)
    }

    fn forward(
        &self,
        xs: &Tensor,
        cos_sin: &(Tensor, Tensor),
        mask: &Tensor,
        prefix: Option<&LayerKv>,
    ) -> Result<(Tensor, LayerKv)> {
        let qkv = self.qkv.outputs(xs, 0)?;
        let q = self.heads(qkv[0].clone(), self.num_heads)?;
        let q = rope::apply(&q, &cos_sin.0, &cos_sin.1)?;
        let own = self.kv_of(&qkv[1], &qkv[2], cos_sin)?;
        let ys = match prefix {
            Some(p) => {
                let k = Tensor::cat(&[&p.k, &own.k], 2)?;
                let v = Tensor::cat(&[&p.v, &own.v], 2)?;
                attention(&q, &k, &v, Some(mask), (self.head_dim as f64).powf(-0.5))?
            }
            None => attention(&q, &own.k, &own.v, Some(mask), (self.head_dim as f64).powf(-0.5))?,
        };
        Ok((self.o_proj.forward(&ys)?, own))
    }
}

#[derive(Debug, Clone)]
struct Mlp {
    /// gate, up.
    gate_up: Projections,
    down_proj: Linear,
}

impl Mlp {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let (h, i) = (cfg.hidden_size, cfg.intermediate_size);
        let gate_up =
            Projections::new(vec![linear_no_bias(h, i, vb.pp("gate_proj"))?, linear_no_bias(h, i, vb.pp("up_proj"))?]);
        Ok(Mlp { gate_up, down_proj: linear_no_bias(i, h, vb.pp("down_proj"))? })
    }
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        // gelu_pytorch_tanh(gate) · up.
        let h = match self.gate_up.stacked() {
            // The stacked output read in place: gate and up are its two halves.
            Some(both) => gelu_tanh_mul_halves(&both.forward(xs)?)?,
            None => {
                let parts = self.gate_up.outputs(xs, 0)?;
                gelu_tanh_mul(&parts[0], &parts[1])?
            }
        };
        self.down_proj.forward(&h)
    }
}

#[derive(Debug, Clone)]
struct DecoderLayer {
    input_layernorm: Norm,
    self_attn: Attention,
    post_attention_layernorm: Norm,
    mlp: Mlp,
}

impl DecoderLayer {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        Ok(DecoderLayer {
            input_layernorm: Norm::new(cfg, vb.pp("input_layernorm"))?,
            self_attn: Attention::new(cfg, vb.pp("self_attn"))?,
            post_attention_layernorm: Norm::new(cfg, vb.pp("post_attention_layernorm"))?,
            mlp: Mlp::new(cfg, vb.pp("mlp"))?,
        })
    }

    fn forward(
        &self,
        xs: &Tensor,
        cond: Option<&Tensor>,
        cos_sin: &(Tensor, Tensor),
        mask: &Tensor,
        prefix: Option<&LayerKv>,
    ) -> Result<(Tensor, LayerKv)> {
        let (h, gate) = self.input_layernorm.forward(xs, cond)?;
        let (h, kv) = self.self_attn.forward(&h, cos_sin, mask, prefix)?;
        let xs = gated_residual(xs, &h, gate.as_ref())?;
        let (h, gate) = self.post_attention_layernorm.forward(&xs, cond)?;
        let h = self.mlp.forward(&h)?;
        Ok((gated_residual(&xs, &h, gate.as_ref())?, kv))
    }
}

/// A Gemma decoder stack without token embeddings (callers embed), loaded from the VarBuilder of
/// `…model` (keys `layers.N.*` and, when `final_norm`, `norm.*`).
#[derive(Debug, Clone)]
pub struct Gemma {
    layers: Vec<DecoderLayer>,
    norm: Option<Norm>,
    rotary: RotaryEmbedding,
    cfg: Config,
    dtype: DType,
}

impl Gemma {
    /// Loads the layers and, if `final_norm`, the final norm (a pass whose output is discarded
    /// does not need it). The stack computes in `vb`'s dtype.
    pub fn new(cfg: &Config, final_norm: bool, vb: VarBuilder) -> Result<Self> {
        let dtype = vb.dtype();
        let vb_l = vb.pp("layers");
        let layers = (0..cfg.num_hidden_layers).map(|i| DecoderLayer::new(cfg, vb_l.pp(i))).collect::<Result<_>>()?;
        let norm = if final_norm { Some(Norm::new(cfg, vb.pp("norm"))?) } else { None };
        // LeRobot casts the whole module, `inv_freq` buffer included (spec §1.4).
        let rotary = RotaryEmbedding::new(cfg.head_dim, cfg.rope_theta).rounded_to(dtype)?;
        Ok(Gemma { layers, norm, rotary, cfg: cfg.clone(), dtype })
    }

    /// The dtype the stack computes in.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The stack's sizes.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// Cos/sin tables for `positions` in the stack's dtype (shared by every layer of one pass).
    pub fn rope_tables(&self, positions: &[Vec<i64>], dev: &Device) -> Result<(Tensor, Tensor)> {
        self.rotary.tables(positions, self.dtype, dev)
    }

    /// Runs every layer over `xs` `[B, L, W]` (cast to the stack's dtype), attending to
    /// `prefix[i]` (if given) followed by the pass's own K/V under `mask` `[B, 1, L, P + L]`, in
    /// the stack's dtype. Returns the hidden states before the final norm and each layer's own
    /// K/V.
    pub fn forward_layers(
        &self,
        xs: &Tensor,
        cond: Option<&Tensor>,
        cos_sin: &(Tensor, Tensor),
        mask: &Tensor,
        prefix: Option<&[LayerKv]>,
    ) -> Result<(Tensor, Vec<LayerKv>)> {
        if let Some(p) = prefix
            && p.len() != self.layers.len()
        {
            candle_core::bail!("a K/V prefix of {} layers for a stack of {}", p.len(), self.layers.len());
        }
        let mut xs = xs.to_dtype(self.dtype)?;
        let mut kvs = Vec::with_capacity(self.layers.len());
        for (i, layer) in self.layers.iter().enumerate() {
            if crate::policy::stop_requested() {
                candle_core::bail!("{}", crate::policy::STOPPED);
            }
            let (ys, kv) = layer.forward(&xs, cond, cos_sin, mask, prefix.map(|p| &p[i]))?;
            xs = ys;
            kvs.push(kv);
        }
        Ok((xs, kvs))
    }

    /// The K/V of every layer for `xs` `[B, L, W]` under `mask` `[B, 1, L, L]`, and nothing else:
    /// the last layer stops after its K/V projections, since its output is never read.
    pub fn prefill(&self, xs: &Tensor, cos_sin: &(Tensor, Tensor), mask: &Tensor) -> Result<Vec<LayerKv>> {
        let mut xs = xs.to_dtype(self.dtype)?;
        let mut kvs = Vec::with_capacity(self.layers.len());
        for (i, layer) in self.layers.iter().enumerate() {
            if crate::policy::stop_requested() {
                candle_core::bail!("{}", crate::policy::STOPPED);
            }
            if i + 1 == self.layers.len() {
                let (h, _) = layer.input_layernorm.forward(&xs, None)?;
                kvs.push(layer.self_attn.kv(&h, cos_sin)?);
            } else {
                let (ys, kv) = layer.forward(&xs, None, cos_sin, mask, None)?;
                xs = ys;
                kvs.push(kv);
            }
        }
        Ok(kvs)
    }

    /// The final norm (adaptive stacks discard its gate).
    pub fn final_norm(&self, xs: &Tensor, cond: Option<&Tensor>) -> Result<Tensor> {
        match &self.norm {
            Some(n) => Ok(n.forward(xs, cond)?.0),
            None => candle_core::bail!("this Gemma stack was loaded without its final norm"),
        }
    }
}
