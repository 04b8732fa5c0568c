//! Llama decoder (Touvron et al. 2023, "Llama 2: Open Foundation and Fine-Tuned Chat Models"), as
//! `transformers` 4.40 `LlamaForCausalLM` computes it: RMSNorm, half-split rotary embeddings,
//! SiLU-gated MLP, no biases.
//!
//! Batch-first and stateless: sequences of different lengths share a batch by left padding, each
//! with its own positions and key mask, so that a batch equals its singles; the KV cache is an
//! explicit argument owned by the caller. Attention is causal or fully bidirectional (OpenVLA-OFT).
//!
//! Computes in the dtype of its weights, as `transformers` does after `.to(dtype)`: masks and RoPE
//! tables in that dtype, softmax and the RMSNorm statistics in F32 (the reference upcasts both).

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Embedding, VarBuilder};

use crate::nn::linear::{Linear, linear_no_bias};
use serde::Deserialize;

/// Width of one attention head in every Llama-2 checkpoint; head counts follow from it when the
/// config leaves them out.
pub const LLAMA_HEAD_DIM: usize = 128;

fn default_rms_norm_eps() -> f64 {
    // LlamaConfig's default, which OpenVLA's saved `text_config` relies on (not Llama-2's 1e-5).
    1e-6
}

fn default_rope_theta() -> f64 {
    10_000.0
}

fn default_hidden_act() -> String {
    "silu".into()
}

/// `LlamaConfig` as stored in `config.json` (or OpenVLA's `text_config`). Sizes left out are read
/// from the tensor shapes; everything else falls back to the `transformers` defaults.
#[derive(Debug, Clone, Deserialize)]
pub struct LlamaConfig {
    /// Rows of `embed_tokens` / `lm_head`.
    pub vocab_size: Option<usize>,
    /// Model width.
    pub hidden_size: Option<usize>,
    /// MLP width.
    pub intermediate_size: Option<usize>,
    /// Decoder layers.
    pub num_hidden_layers: Option<usize>,
    /// Query heads; default `hidden_size / 128`.
    pub num_attention_heads: Option<usize>,
    /// Key/value heads; default equal to the query heads.
    pub num_key_value_heads: Option<usize>,
    /// RMSNorm epsilon.
    #[serde(default = "default_rms_norm_eps")]
    pub rms_norm_eps: f64,
    /// RoPE base.
    #[serde(default = "default_rope_theta")]
    pub rope_theta: f64,
    /// MLP activation; only `silu` exists in Llama checkpoints.
    #[serde(default = "default_hidden_act")]
    pub hidden_act: String,
    /// RoPE scaling; unsupported when set.
    #[serde(default)]
    pub rope_scaling: Option<serde_json::Value>,
    /// Whether `lm_head` shares `embed_tokens`.
    #[serde(default)]
    pub tie_word_embeddings: bool,
}

/// The sizes of a loaded decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LlamaDims {
    /// Vocabulary rows.
    pub vocab_size: usize,
    /// Model width.
    pub hidden_size: usize,
    /// MLP width.
    pub intermediate_size: usize,
    /// Decoder layers.
    pub num_layers: usize,
    /// Query heads.
    pub num_heads: usize,
    /// Key/value heads.
    pub num_kv_heads: usize,
    /// Per-head width.
    pub head_dim: usize,
}

/// How the tokens of one call attend to each other.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AttentionKind {
    /// Each token sees itself and earlier tokens (OpenVLA).
    Causal,
    /// Every token sees every token (OpenVLA-OFT's parallel decoding).
    Bidirectional,
}

/// Where the new tokens of one call sit: `pad_left[b]` leading slots of sequence `b` are padding,
/// and `offset` slots are already in the cache. Slot `s` of sequence `b` has position
/// `s - pad_left[b]`.
#[derive(Debug, Clone)]
pub struct SeqLayout {
    /// Left padding per sequence, in slots.
    pub pad_left: Vec<usize>,
    /// Slots already in the KV cache.
    pub offset: usize,
    /// Causal or bidirectional.
    pub kind: AttentionKind,
}

impl SeqLayout {
    fn positions(&self, seq_len: usize) -> Vec<Vec<u32>> {
        self.pad_left
            .iter()
            .map(|&pad| (0..seq_len).map(|t| (self.offset + t).saturating_sub(pad) as u32).collect())
            .collect()
    }

    /// Additive mask `[B, 1, T, S]` in `dtype`, or `None` when every key is visible.
    fn mask(&self, seq_len: usize, dtype: DType, dev: &Device) -> Result<Option<Tensor>> {
        let total = self.offset + seq_len;
        let padded = self.pad_left.iter().any(|&p| p > 0);
        if !padded && (self.kind == AttentionKind::Bidirectional || seq_len == 1) {
            return Ok(None);
        }
        let b_sz = self.pad_left.len();
        let mut m = vec![0f32; b_sz * seq_len * total];
        for (b, &pad) in self.pad_left.iter().enumerate() {
            for t in 0..seq_len {
                let q = self.offset + t;
                for s in 0..total {
                    let visible = s >= pad && (self.kind == AttentionKind::Bidirectional || s <= q);
                    // A padding query sees itself only, which keeps its row finite.
                    if !visible && s != q {
                        m[(b * seq_len + t) * total + s] = f32::NEG_INFINITY;
                    }
                }
            }
        }
        Tensor::from_vec(m, (b_sz, 1, seq_len, total), dev)?.to_dtype(dtype).map(Some)
    }
}

/// Keys and values of every layer for one batch, filled by successive forward calls.
pub struct KvCache {
    layers: Vec<candle_nn::kv_cache::KvCache>,
}

impl KvCache {
    /// An empty cache for `num_layers` layers, preallocating `max_len` slots.
    pub fn new(num_layers: usize, max_len: usize) -> Self {
        KvCache { layers: (0..num_layers).map(|_| candle_nn::kv_cache::KvCache::new(2, max_len)).collect() }
    }

    /// Slots filled so far.
    pub fn len(&self) -> usize {
        self.layers.first().map_or(0, |c| c.current_seq_len())
    }

    /// Whether nothing is cached yet.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

struct Rotary {
    inv_freq: Vec<f32>,
}

impl Rotary {
    fn new(head_dim: usize, theta: f64) -> Self {
        // transformers: 1 / theta^(arange(0, d, 2) / d), computed in float32.
        let inv_freq = (0..head_dim / 2).map(|i| 1.0 / (theta as f32).powf((2 * i) as f32 / head_dim as f32)).collect();
        Rotary { inv_freq }
    }

    /// cos and sin `[B, T, head_dim / 2]` for per-sequence positions, computed in F32 and then
    /// cast to `dtype` (transformers' `cos.to(dtype=x.dtype)`).
    fn cos_sin(&self, positions: &[Vec<u32>], dtype: DType, dev: &Device) -> Result<(Tensor, Tensor)> {
        let b_sz = positions.len();
        let seq_len = positions.first().map_or(0, Vec::len);
        let half = self.inv_freq.len();
        let mut cos = Vec::with_capacity(b_sz * seq_len * half);
        let mut sin = Vec::with_capacity(b_sz * seq_len * half);
        for p in positions.iter().flatten() {
            for &f in &self.inv_freq {
                let angle = *p as f32 * f;
                cos.push(angle.cos());
                sin.push(angle.sin());
            }
        }
        let table = |v: Vec<f32>| Tensor::from_vec(v, (b_sz, seq_len, half), dev)?.to_dtype(dtype);
        Ok((table(cos)?, table(sin)?))
    }
}

/// `LlamaRMSNorm`: in F32 the fused kernel; in a half dtype the reference's order, normalised in
/// F32 and rounded to the dtype before the (half-precision) multiply by the weight.
struct RmsNorm {
    weight: Tensor,
    /// Ones in the weight's dtype: the fused kernel then returns `x · rsqrt(mean(x²) + eps)`
    /// computed in F32 and rounded once, i.e. `h32.to(dtype)`.
    ones: Option<Tensor>,
    eps: f64,
}

impl RmsNorm {
    fn new(size: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get(size, "weight")?;
        let ones = if weight.dtype() == DType::F32 { None } else { Some(weight.ones_like()?) };
        Ok(RmsNorm { weight, ones, eps })
    }
}

impl Module for RmsNorm {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let xs = xs.contiguous()?;
        match &self.ones {
            None => candle_nn::ops::rms_norm(&xs, &self.weight, self.eps as f32),
            Some(ones) => candle_nn::ops::rms_norm(&xs, ones, self.eps as f32)?.broadcast_mul(&self.weight),
        }
    }
}

struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    num_heads: usize,
    num_kv_heads: usize,
    head_dim: usize,
}

impl Attention {
    fn new(d: &LlamaDims, vb: VarBuilder) -> Result<Self> {
        let kv_dim = d.num_kv_heads * d.head_dim;
        let q_dim = d.num_heads * d.head_dim;
        Ok(Attention {
            q_proj: linear_no_bias(d.hidden_size, q_dim, vb.pp("q_proj"))?,
            k_proj: linear_no_bias(d.hidden_size, kv_dim, vb.pp("k_proj"))?,
            v_proj: linear_no_bias(d.hidden_size, kv_dim, vb.pp("v_proj"))?,
            o_proj: linear_no_bias(q_dim, d.hidden_size, vb.pp("o_proj"))?,
            num_heads: d.num_heads,
            num_kv_heads: d.num_kv_heads,
            head_dim: d.head_dim,
        })
    }

    fn forward(
        &self,
        xs: &Tensor,
        cos_sin: &(Tensor, Tensor),
        mask: Option<&Tensor>,
        cache: Option<&mut candle_nn::kv_cache::KvCache>,
    ) -> Result<Tensor> {
        let (b_sz, seq_len, _) = xs.dims3()?;
        let heads = |t: Tensor, n: usize| t.reshape((b_sz, seq_len, n, self.head_dim))?.transpose(1, 2)?.contiguous();
        let q = heads(self.q_proj.forward(xs)?, self.num_heads)?;
        let k = heads(self.k_proj.forward(xs)?, self.num_kv_heads)?;
        let v = heads(self.v_proj.forward(xs)?, self.num_kv_heads)?;
        let q = candle_nn::rotary_emb::rope(&q, &cos_sin.0, &cos_sin.1)?;
        let k = candle_nn::rotary_emb::rope(&k, &cos_sin.0, &cos_sin.1)?;
        let (k, v) = match cache {
            Some(c) => c.append(&k, &v)?,
            None => (k, v),
        };
        let (k, v) = (self.repeat_kv(k)?, self.repeat_kv(v)?);
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let mut scores = (q.matmul(&k.t()?)? * scale)?;
        if let Some(m) = mask {
            scores = scores.broadcast_add(m)?;
        }
        // transformers: `softmax(scores, dtype=float32).to(q.dtype)`.
        let probs = candle_nn::ops::softmax_last_dim(&scores.to_dtype(DType::F32)?)?.to_dtype(q.dtype())?;
        let out = probs.matmul(&v)?.transpose(1, 2)?.reshape((b_sz, seq_len, self.num_heads * self.head_dim))?;
        self.o_proj.forward(&out)
    }

    fn repeat_kv(&self, xs: Tensor) -> Result<Tensor> {
        let n_rep = self.num_heads / self.num_kv_heads;
        if n_rep == 1 {
            return Ok(xs);
        }
        let (b_sz, n_kv, seq_len, head_dim) = xs.dims4()?;
        xs.unsqueeze(2)?.expand((b_sz, n_kv, n_rep, seq_len, head_dim))?.reshape((
            b_sz,
            n_kv * n_rep,
            seq_len,
            head_dim,
        ))
    }
}

struct Mlp {
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
}

impl Mlp {
    fn new(d: &LlamaDims, vb: VarBuilder) -> Result<Self> {
        Ok(Mlp {
            gate_proj: linear_no_bias(d.hidden_size, d.intermediate_size, vb.pp("gate_proj"))?,
            up_proj: linear_no_bias(d.hidden_size, d.intermediate_size, vb.pp("up_proj"))?,
            down_proj: linear_no_bias(d.intermediate_size, d.hidden_size, vb.pp("down_proj"))?,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        // SiLU in F32, rounded once, as PyTorch's half-precision kernels compute it.
        let gate = self.gate_proj.forward(xs)?;
        let gate = candle_nn::ops::silu(&gate.to_dtype(DType::F32)?)?.to_dtype(gate.dtype())?;
        self.down_proj.forward(&(gate * self.up_proj.forward(xs)?)?)
    }
}

struct DecoderLayer {
    input_layernorm: RmsNorm,
    self_attn: Attention,
    post_attention_layernorm: RmsNorm,
    mlp: Mlp,
}

impl DecoderLayer {
    fn new(d: &LlamaDims, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(DecoderLayer {
            input_layernorm: RmsNorm::new(d.hidden_size, eps, vb.pp("input_layernorm"))?,
            self_attn: Attention::new(d, vb.pp("self_attn"))?,
            post_attention_layernorm: RmsNorm::new(d.hidden_size, eps, vb.pp("post_attention_layernorm"))?,
            mlp: Mlp::new(d, vb.pp("mlp"))?,
        })
    }

    fn forward(
        &self,
        xs: &Tensor,
        cos_sin: &(Tensor, Tensor),
        mask: Option<&Tensor>,
        cache: Option<&mut candle_nn::kv_cache::KvCache>,
    ) -> Result<Tensor> {
        let h = self.self_attn.forward(&self.input_layernorm.forward(xs)?, cos_sin, mask, cache)?;
        let xs = (xs + h)?;
        let h = self.mlp.forward(&self.post_attention_layernorm.forward(&xs)?)?;
        xs + h
    }
}

/// `LlamaForCausalLM` weights under `vb` (`model.*`, `lm_head.*`).
pub struct Llama {
    embed_tokens: Embedding,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    lm_head: Option<Linear>,
    rotary: Rotary,
    dims: LlamaDims,
}

impl Llama {
    /// Loads the decoder; sizes missing from `cfg` come from the tensors. `with_lm_head` false
    /// skips `lm_head` (OpenVLA-OFT's regression head never reads it).
    pub fn new(cfg: &LlamaConfig, with_lm_head: bool, vb: VarBuilder) -> Result<Self> {
        if cfg.hidden_act != "silu" {
            candle_core::bail!("text_config.hidden_act {:?} is not supported (only silu)", cfg.hidden_act);
        }
        if cfg.rope_scaling.as_ref().is_some_and(|v| !v.is_null()) {
            candle_core::bail!("text_config.rope_scaling is not supported");
        }
        let vb_m = vb.pp("model");
        let embed = match (cfg.vocab_size, cfg.hidden_size) {
            (Some(v), Some(h)) => vb_m.pp("embed_tokens").get((v, h), "weight")?,
            _ => vb_m.pp("embed_tokens").get_unchecked("weight")?,
        };
        let (vocab_size, hidden_size) = embed.dims2()?;
        for (field, stated, found) in
            [("vocab_size", cfg.vocab_size, vocab_size), ("hidden_size", cfg.hidden_size, hidden_size)]
        {
            if stated.is_some_and(|s| s != found) {
                candle_core::bail!("text_config.{field} is {stated:?} but the embedding table says {found}");
            }
        }
        let vb_l = vb_m.pp("layers");
        let intermediate_size = match cfg.intermediate_size {
            Some(i) => i,
            None => vb_l.pp(0).pp("mlp").pp("gate_proj").get_unchecked("weight")?.dim(0)?,
        };
        let num_layers = match cfg.num_hidden_layers {
            Some(n) => n,
            None => (0..).take_while(|i| vb_l.pp(i).pp("input_layernorm").contains_tensor("weight")).count(),
        };
        let num_heads = match cfg.num_attention_heads {
            Some(n) => n,
            None if hidden_size % LLAMA_HEAD_DIM == 0 => hidden_size / LLAMA_HEAD_DIM,
            None => candle_core::bail!(
                "hidden size {hidden_size} is not a multiple of the Llama head dim {LLAMA_HEAD_DIM}; set num_attention_heads"
            ),
        };
        let num_kv_heads = cfg.num_key_value_heads.unwrap_or(num_heads);
        if num_heads == 0 || hidden_size % num_heads != 0 || num_kv_heads == 0 || num_heads % num_kv_heads != 0 {
            candle_core::bail!("{num_heads} heads / {num_kv_heads} kv heads do not divide hidden size {hidden_size}");
        }
        let dims = LlamaDims {
            vocab_size,
            hidden_size,
            intermediate_size,
            num_layers,
            num_heads,
            num_kv_heads,
            head_dim: hidden_size / num_heads,
        };
        let layers = (0..num_layers)
            .map(|i| DecoderLayer::new(&dims, cfg.rms_norm_eps, vb_l.pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let norm = RmsNorm::new(hidden_size, cfg.rms_norm_eps, vb_m.pp("norm"))?;
        let lm_head = match (with_lm_head, cfg.tie_word_embeddings) {
            (false, _) => None,
            (true, true) => Some(Linear::shared(embed.clone())),
            (true, false) => Some(linear_no_bias(hidden_size, vocab_size, vb.pp("lm_head"))?),
        };
        Ok(Llama {
            embed_tokens: Embedding::new(embed, hidden_size),
            layers,
            norm,
            lm_head,
            rotary: Rotary::new(dims.head_dim, cfg.rope_theta),
            dims,
        })
    }

    /// The loaded sizes.
    pub fn dims(&self) -> &LlamaDims {
        &self.dims
    }

    /// Token embeddings `[B, T, H]` of ids `[B, T]`.
    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        self.embed_tokens.forward(ids)
    }

    /// Runs the decoder over `xs` `[B, T, H]` (new slots only when `cache` holds earlier ones) and
    /// returns the hidden states after the final norm.
    pub fn forward(&self, xs: &Tensor, layout: &SeqLayout, mut cache: Option<&mut KvCache>) -> Result<Tensor> {
        let (b_sz, seq_len, _) = xs.dims3()?;
        if layout.pad_left.len() != b_sz {
            candle_core::bail!("layout has {} sequences for a batch of {b_sz}", layout.pad_left.len());
        }
        let cached = cache.as_ref().map_or(0, |c| c.len());
        if cached != layout.offset {
            candle_core::bail!("layout offset {} but the cache holds {cached} slots", layout.offset);
        }
        let (dev, dtype) = (xs.device(), xs.dtype());
        let cos_sin = self.rotary.cos_sin(&layout.positions(seq_len), dtype, dev)?;
        let mask = layout.mask(seq_len, dtype, dev)?;
        let mut xs = xs.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            if crate::policy::stop_requested() {
                candle_core::bail!("{}", crate::policy::STOPPED);
            }
            let layer_cache = cache.as_mut().and_then(|c| c.layers.get_mut(i));
            xs = layer.forward(&xs, &cos_sin, mask.as_ref(), layer_cache)?;
        }
        self.norm.forward(&xs)
    }

    /// Logits `[.., vocab]` of final hidden states.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        match &self.lm_head {
            Some(head) => head.forward(hidden),
            None => candle_core::bail!("the decoder was loaded without lm_head"),
        }
    }
}

/// Index of the first maximum of each row of `[B, V]` logits (torch `argmax` semantics), computed
/// on the logits' device so that a decode step copies `B` ids instead of `B × V` floats. candle's
/// own `argmax` keeps the first maximum on CPU but not in the CUDA block reduction (a tie between
/// threads keeps the lower thread, whose index may be the larger), so the rule is spelled out:
/// the smallest index whose value equals the row maximum.
pub fn argmax_rows(logits: &Tensor) -> Result<Vec<u32>> {
    let (_, vocab) = logits.dims2()?;
    let max = logits.max_keepdim(1)?;
    let is_max = logits.broadcast_eq(&max)?;
    let dev = logits.device();
    let index = Tensor::arange(0u32, vocab as u32, dev)?.unsqueeze(0)?.broadcast_as(logits.shape())?;
    let past_end = Tensor::new(vocab as u32, dev)?.broadcast_as(logits.shape())?;
    is_max.where_cond(&index, &past_end)?.min(1)?.to_vec1()
}

/// The last slot's row of `[B, T, H]`, as `[B, H]`.
pub fn last_position(xs: &Tensor) -> Result<Tensor> {
    let seq_len = xs.dim(1)?;
    xs.narrow(1, seq_len - 1, 1)?.squeeze(1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;

    #[test]
    fn text_config_defaults_are_llama_config_defaults() {
        // OpenVLA's saved text_config: everything else is LlamaConfig's default (spec §3.3).
        let cfg: LlamaConfig = serde_json::from_str(
            r#"{"model_type": "llama", "pad_token_id": 32000, "torch_dtype": "bfloat16", "vocab_size": 32064}"#,
        )
        .unwrap();
        assert_eq!(cfg.rms_norm_eps, 1e-6);
        assert_eq!(cfg.rope_theta, 10_000.0);
        assert_eq!(cfg.vocab_size, Some(32064));
        assert_eq!(cfg.hidden_size, None);
        assert!(!cfg.tie_word_embeddings);
    }

    #[test]
    fn masks_hide_padding_and_the_future() {
        let layout = SeqLayout { pad_left: vec![0, 2], offset: 0, kind: AttentionKind::Causal };
        let mask =
            layout.mask(3, DType::F32, &Device::Cpu).unwrap().unwrap().squeeze(1).unwrap().to_vec3::<f32>().unwrap();
        let inf = f32::NEG_INFINITY;
        assert_eq!(mask[0], vec![vec![0., inf, inf], vec![0., 0., inf], vec![0., 0., 0.]]);
        // Sequence 1 starts at slot 2; its padding rows see only themselves.
        assert_eq!(mask[1], vec![vec![0., inf, inf], vec![inf, 0., inf], vec![inf, inf, 0.]]);
        assert_eq!(layout.positions(3), vec![vec![0, 1, 2], vec![0, 0, 0]]);
        let bidir = SeqLayout { pad_left: vec![0, 0], offset: 0, kind: AttentionKind::Bidirectional };
        assert!(bidir.mask(3, DType::F32, &Device::Cpu).unwrap().is_none());
        let decode = SeqLayout { pad_left: vec![0, 2], offset: 3, kind: AttentionKind::Causal };
        let mask =
            decode.mask(1, DType::F32, &Device::Cpu).unwrap().unwrap().squeeze(1).unwrap().to_vec3::<f32>().unwrap();
        assert_eq!(mask[1], vec![vec![inf, inf, 0., 0.]]);
        assert_eq!(decode.positions(1), vec![vec![3], vec![1]]);
    }

    #[test]
    fn argmax_takes_the_first_maximum() {
        let t = Tensor::new(&[[1f32, 3., 3.], [5., 0., 5.]], &Device::Cpu).unwrap();
        assert_eq!(argmax_rows(&t).unwrap(), vec![1, 0]);
    }

    #[test]
    fn argmax_ties_far_apart_keep_the_first_in_every_dtype() {
        // Rows as wide as OpenVLA's vocabulary, ties more than a reduction block apart, and a row
        // whose maximum is negative; BF16 logits compare exactly like F32 ones.
        let vocab = 32064;
        let mut rows = [vec![0f32; vocab], vec![-7f32; vocab], vec![1f32; vocab]];
        for &(row, i, v) in &[(0, 31000, 2.5f32), (0, 1025, 2.5), (0, 4097, 2.5), (1, 30000, -1.), (1, 29999, -2.)] {
            rows[row][i] = v;
        }
        let flat: Vec<f32> = rows.concat();
        let t = Tensor::from_vec(flat, (3, vocab), &Device::Cpu).unwrap();
        assert_eq!(argmax_rows(&t).unwrap(), vec![1025, 30000, 0]);
        assert_eq!(argmax_rows(&t.to_dtype(DType::BF16).unwrap()).unwrap(), vec![1025, 30000, 0]);
        // A non-contiguous view (the last position of a [B, T, V] block).
        let block = Tensor::stack(&[&t, &t.zeros_like().unwrap()], 1).unwrap();
        let last = block.narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
        assert_eq!(argmax_rows(&last).unwrap(), vec![1025, 30000, 0]);
    }
}
