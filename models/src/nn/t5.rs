//! T5 encoder (Raffel et al., "Exploring the Limits of Transfer Learning with a Unified
//! Text-to-Text Transformer", 2020) with a key padding mask, in the parameter layout of
//! transformers' `FlaxT5EncoderModule` (Dense kernels stored `(in, out)`, as Octo's checkpoints
//! carry it under `task_tokenizers_language/hf_model`).
//!
//! Differences from candle-transformers' T5 that matter for parity: the padding mask (masked
//! keys get `f32::MIN` added to the position bias, as in `modeling_flax_t5.py`), so padded
//! positions produce the same outputs as the reference; dimensions are read from the tensors,
//! including the attention width `num_heads × d_kv`, which need not equal `d_model`.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

/// Default bucket range of the relative position bias (not recorded in the weights).
pub const RELATIVE_ATTENTION_MAX_DISTANCE: usize = 128;
/// Epsilon of T5's RMS layer norm.
pub const LAYER_NORM_EPS: f64 = 1e-6;

/// Encoder dimensions; [`T5Encoder::load`] reads them from the weights.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Rows of the token embedding.
    pub vocab_size: usize,
    /// Hidden size.
    pub d_model: usize,
    /// Per-head size.
    pub d_kv: usize,
    /// Feed-forward size.
    pub d_ff: usize,
    /// Encoder blocks.
    pub num_layers: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// Buckets of the relative position bias.
    pub relative_attention_num_buckets: usize,
    /// Distance beyond which relative positions share a bucket.
    pub relative_attention_max_distance: usize,
    /// RMS norm epsilon.
    pub layer_norm_epsilon: f64,
}

impl Config {
    /// t5-base (the text encoder of Octo).
    pub fn t5_base() -> Self {
        Config {
            vocab_size: 32128,
            d_model: 768,
            d_kv: 64,
            d_ff: 3072,
            num_layers: 12,
            num_heads: 12,
            relative_attention_num_buckets: 32,
            relative_attention_max_distance: RELATIVE_ATTENTION_MAX_DISTANCE,
            layer_norm_epsilon: LAYER_NORM_EPS,
        }
    }
}

/// A bias-free Dense layer with a Flax `(in, out)` kernel.
#[derive(Debug, Clone)]
struct Dense {
    kernel: Tensor,
}

impl Dense {
    fn new(d_in: usize, d_out: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Dense { kernel: vb.get((d_in, d_out), "kernel")? })
    }
}

impl Module for Dense {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let dims = xs.dims().to_vec();
        let d_in = dims[dims.len() - 1];
        let rows = xs.elem_count() / d_in;
        let ys = xs.reshape((rows, d_in))?.matmul(&self.kernel)?;
        let mut out = dims;
        let last = out.len() - 1;
        out[last] = self.kernel.dim(1)?;
        ys.reshape(out)
    }
}

/// T5's RMS norm: no mean subtraction, no bias.
#[derive(Debug, Clone)]
struct LayerNorm {
    weight: Tensor,
    eps: f32,
}

impl LayerNorm {
    fn new(d: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(LayerNorm { weight: vb.get(d, "weight")?, eps: eps as f32 })
    }
}

impl Module for LayerNorm {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        candle_nn::ops::rms_norm(&xs.contiguous()?, &self.weight, self.eps)
    }
}

#[derive(Debug, Clone)]
struct SelfAttention {
    q: Dense,
    k: Dense,
    v: Dense,
    o: Dense,
    num_heads: usize,
    d_kv: usize,
}

impl SelfAttention {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let inner = cfg.num_heads * cfg.d_kv;
        Ok(SelfAttention {
            q: Dense::new(cfg.d_model, inner, vb.pp("q"))?,
            k: Dense::new(cfg.d_model, inner, vb.pp("k"))?,
            v: Dense::new(cfg.d_model, inner, vb.pp("v"))?,
            o: Dense::new(inner, cfg.d_model, vb.pp("o"))?,
            num_heads: cfg.num_heads,
            d_kv: cfg.d_kv,
        })
    }

    /// `bias`: position bias plus key mask, broadcastable to (B, H, L, L).
    fn forward(&self, xs: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let (b_sz, seq_len, _) = xs.dims3()?;
        let heads = |t: Tensor| t.reshape((b_sz, seq_len, self.num_heads, self.d_kv))?.transpose(1, 2)?.contiguous();
        let q = heads(self.q.forward(xs)?)?;
        let k = heads(self.k.forward(xs)?)?;
        let v = heads(self.v.forward(xs)?)?;
        // No 1/sqrt(d) scaling in T5.
        let scores = q.matmul(&k.t()?)?.broadcast_add(bias)?;
        let weights = candle_nn::ops::softmax_last_dim(&scores)?;
        let out = weights.matmul(&v)?.transpose(1, 2)?.reshape((b_sz, seq_len, self.num_heads * self.d_kv))?;
        self.o.forward(&out)
    }
}

#[derive(Debug, Clone)]
struct Block {
    attn_norm: LayerNorm,
    attn: SelfAttention,
    ff_norm: LayerNorm,
    wi: Dense,
    wo: Dense,
}

impl Block {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let l0 = vb.pp("layer").pp("0");
        let l1 = vb.pp("layer").pp("1");
        let ff = l1.pp("DenseReluDense");
        Ok(Block {
            attn_norm: LayerNorm::new(cfg.d_model, cfg.layer_norm_epsilon, l0.pp("layer_norm"))?,
            attn: SelfAttention::new(cfg, l0.pp("SelfAttention"))?,
            ff_norm: LayerNorm::new(cfg.d_model, cfg.layer_norm_epsilon, l1.pp("layer_norm"))?,
            wi: Dense::new(cfg.d_model, cfg.d_ff, ff.pp("wi"))?,
            wo: Dense::new(cfg.d_ff, cfg.d_model, ff.pp("wo"))?,
        })
    }

    fn forward(&self, xs: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let xs = (xs + self.attn.forward(&self.attn_norm.forward(xs)?, bias)?)?;
        let ys = self.wo.forward(&self.wi.forward(&self.ff_norm.forward(&xs)?)?.relu()?)?;
        xs + ys
    }
}

/// The T5 encoder stack: embedding, blocks with a shared relative position bias, final norm.
#[derive(Debug, Clone)]
pub struct T5Encoder {
    embedding: Tensor,
    relative_attention_bias: Tensor,
    blocks: Vec<Block>,
    final_norm: LayerNorm,
    cfg: Config,
}

impl T5Encoder {
    /// Builds the encoder for `cfg`; `vb` points at the `hf_model` level (`shared`, `encoder`).
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let embedding = vb.pp("shared").get((cfg.vocab_size, cfg.d_model), "embedding")?;
        let enc = vb.pp("encoder");
        let relative_attention_bias = enc
            .pp("block")
            .pp("0")
            .pp("layer")
            .pp("0")
            .pp("SelfAttention")
            .pp("relative_attention_bias")
            .get((cfg.relative_attention_num_buckets, cfg.num_heads), "embedding")?;
        let blocks = (0..cfg.num_layers).map(|i| Block::new(cfg, enc.pp("block").pp(i))).collect::<Result<_>>()?;
        let final_norm = LayerNorm::new(cfg.d_model, cfg.layer_norm_epsilon, enc.pp("final_layer_norm"))?;
        Ok(T5Encoder { embedding, relative_attention_bias, blocks, final_norm, cfg: cfg.clone() })
    }

    /// Reads the dimensions from the weights under `vb` (any T5 v1.0 encoder size), then builds it.
    pub fn load(vb: VarBuilder) -> Result<Self> {
        let embedding = vb.pp("shared").get_unchecked("embedding")?;
        let (vocab_size, d_model) = embedding.dims2()?;
        let enc = vb.pp("encoder");
        let block0 = enc.pp("block").pp("0").pp("layer");
        let rel = block0.pp("0").pp("SelfAttention").pp("relative_attention_bias").get_unchecked("embedding")?;
        let (relative_attention_num_buckets, num_heads) = rel.dims2()?;
        let d_ff = block0.pp("1").pp("DenseReluDense").pp("wi").get_unchecked("kernel")?.dim(1)?;
        // The attention width is heads × d_kv, which need not be d_model (t5-3b: 32 × 128 = 4096
        // against d_model 1024).
        let inner = block0.pp("0").pp("SelfAttention").pp("q").get_unchecked("kernel")?.dim(1)?;
        let num_layers = (0..)
            .take_while(|i| enc.pp("block").pp(i).pp("layer").pp("0").pp("layer_norm").contains_tensor("weight"))
            .count();
        if num_heads == 0 || inner == 0 || !inner.is_multiple_of(num_heads) {
            candle_core::bail!("T5: attention width {inner} is not a positive multiple of {num_heads} heads");
        }
        let cfg = Config {
            vocab_size,
            d_model,
            d_kv: inner / num_heads,
            d_ff,
            num_layers,
            num_heads,
            relative_attention_num_buckets,
            relative_attention_max_distance: RELATIVE_ATTENTION_MAX_DISTANCE,
            layer_norm_epsilon: LAYER_NORM_EPS,
        };
        Self::new(&cfg, vb)
    }

    /// The dimensions.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// `input_ids` (B, L) u32 and `attention_mask` (B, L) u8 (1 = real token) → the last hidden
    /// state (B, L, d_model). Padded positions are computed like the reference: they attend to
    /// the real tokens, and nobody attends to them.
    pub fn forward(&self, input_ids: &Tensor, attention_mask: &Tensor) -> Result<Tensor> {
        let (b_sz, seq_len) = input_ids.dims2()?;
        let dev = input_ids.device();
        let mut xs = self.embedding.index_select(&input_ids.flatten_all()?, 0)?.reshape((b_sz, seq_len, ()))?;
        let buckets = Tensor::from_vec(
            relative_buckets(
                seq_len,
                self.cfg.relative_attention_num_buckets,
                self.cfg.relative_attention_max_distance,
            ),
            (seq_len * seq_len,),
            dev,
        )?;
        // (L*L, H) -> (1, H, L, L)
        let position_bias = self
            .relative_attention_bias
            .index_select(&buckets, 0)?
            .reshape((seq_len, seq_len, self.cfg.num_heads))?
            .permute((2, 0, 1))?
            .unsqueeze(0)?;
        let keep = attention_mask.to_dtype(DType::U8)?.reshape((b_sz, 1, 1, seq_len))?;
        let zeros = Tensor::zeros((b_sz, 1, 1, seq_len), DType::F32, dev)?;
        let neg = Tensor::full(f32::MIN, (b_sz, 1, 1, seq_len), dev)?;
        let key_bias = keep.where_cond(&zeros, &neg)?;
        let bias = position_bias.broadcast_add(&key_bias)?.contiguous()?;
        for block in &self.blocks {
            xs = block.forward(&xs, &bias)?;
        }
        self.final_norm.forward(&xs)
    }
}

/// Bucket of every (query, key) pair, row-major, as `FlaxT5Attention._relative_position_bucket`
/// computes it (bidirectional, float32 logarithm).
pub fn relative_buckets(seq_len: usize, num_buckets: usize, max_distance: usize) -> Vec<u32> {
    let half = num_buckets / 2;
    let max_exact = half / 2;
    let mut out = Vec::with_capacity(seq_len * seq_len);
    for q in 0..seq_len {
        for k in 0..seq_len {
            let rel = k as i64 - q as i64;
            let mut bucket = if rel > 0 { half } else { 0 };
            let dist = rel.unsigned_abs() as usize;
            bucket += if dist < max_exact {
                dist
            } else {
                let ratio = (dist as f32 / max_exact as f32).ln() / (max_distance as f32 / max_exact as f32).ln();
                let large = max_exact as f32 + ratio * (half - max_exact) as f32;
                (large.min((half - 1) as f32)) as usize
            };
            out.push(bucket as u32);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_match_the_reference_table() {
        // Row 0 of a 16-token sequence (query 0): exact buckets 0..7 to the right are offset by 16,
        // then the logarithmic ones; values from transformers' _relative_position_bucket.
        let b = relative_buckets(16, 32, 128);
        assert_eq!(&b[..16], &[0, 17, 18, 19, 20, 21, 22, 23, 24, 24, 24, 24, 25, 25, 25, 25]);
        // Query 15 looks left: no offset.
        assert_eq!(&b[15 * 16..15 * 16 + 4], &[9, 9, 9, 9]);
        assert_eq!(b[15 * 16 + 15], 0);
    }
}
