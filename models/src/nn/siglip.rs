//! SigLIP vision transformer (no pooling head), as PaliGemma uses it.
//!
//! Reference: SigLIP (arXiv:2303.15343); `transformers/models/siglip/modeling_siglip.py`.
//! Loaded from the VarBuilder of `…vision_model` (keys `embeddings.*`, `encoder.layers.N.*`,
//! `post_layernorm.*`).

use candle_core::{Result, Tensor};
use candle_nn::{LayerNorm, Module, VarBuilder, layer_norm};

use crate::nn::linear::{Linear, Projections, linear};

use super::activation::gelu_tanh;
use super::attention::attention;

/// Sizes of a SigLIP tower (read from tensor shapes by the families that use it).
#[derive(Debug, Clone, PartialEq)]
pub struct VisionConfig {
    /// Width of the residual stream.
    pub hidden_size: usize,
    /// Width of the MLP.
    pub intermediate_size: usize,
    /// Encoder layers.
    pub num_hidden_layers: usize,
    /// Attention heads.
    pub num_attention_heads: usize,
    /// Input channels.
    pub num_channels: usize,
    /// Side of a square patch.
    pub patch_size: usize,
    /// Side of the square input image.
    pub image_size: usize,
    /// LayerNorm epsilon.
    pub layer_norm_eps: f64,
}

impl VisionConfig {
    /// Tokens per image.
    pub fn num_patches(&self) -> usize {
        (self.image_size / self.patch_size).pow(2)
    }
}

#[derive(Debug, Clone)]
struct Embeddings {
    /// Patch projection as a matrix `[hidden, C * p * p]` (the conv kernel, flattened).
    patch_weight: Tensor,
    patch_bias: Tensor,
    position_embedding: Tensor,
    channels: usize,
    patch: usize,
    grid: usize,
}

impl Embeddings {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let (h, c, p) = (cfg.hidden_size, cfg.num_channels, cfg.patch_size);
        let vb_p = vb.pp("patch_embedding");
        let patch_weight = vb_p.get((h, c, p, p), "weight")?.reshape((h, c * p * p))?;
        let patch_bias = vb_p.get(h, "bias")?;
        let position_embedding = vb.pp("position_embedding").get((cfg.num_patches(), h), "weight")?;
        let grid = cfg.image_size / p;
        Ok(Embeddings { patch_weight, patch_bias, position_embedding, channels: c, patch: p, grid })
    }

    fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let (b_sz, _, _, _) = pixels.dims4()?;
        let (c, p, g) = (self.channels, self.patch, self.grid);
        // A stride-p "valid" convolution is a matmul over non-overlapping patches, row-major.
        let patches = pixels
            .reshape((b_sz, c, g, p, g, p))?
            .permute([0, 2, 4, 1, 3, 5])?
            .contiguous()?
            .reshape((b_sz * g * g, c * p * p))?;
        let xs = patches.matmul(&self.patch_weight.t()?)?.broadcast_add(&self.patch_bias)?;
        xs.reshape((b_sz, g * g, ()))?.broadcast_add(&self.position_embedding)
    }
}

#[derive(Debug, Clone)]
struct SelfAttention {
    /// q, k, v.
    qkv: Projections,
    out_proj: Linear,
    num_heads: usize,
    head_dim: usize,
}

impl SelfAttention {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let h = cfg.hidden_size;
        let parts =
            vec![linear(h, h, vb.pp("q_proj"))?, linear(h, h, vb.pp("k_proj"))?, linear(h, h, vb.pp("v_proj"))?];
        Ok(SelfAttention {
            qkv: Projections::new(parts),
            out_proj: linear(h, h, vb.pp("out_proj"))?,
            num_heads: cfg.num_attention_heads,
            head_dim: h / cfg.num_attention_heads,
        })
    }
}

impl Module for SelfAttention {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (b_sz, seq_len, _) = xs.dims3()?;
        let heads = |t: &Tensor| t.reshape((b_sz, seq_len, self.num_heads, self.head_dim))?.transpose(1, 2);
        let qkv = self.qkv.outputs(xs, 0)?;
        let q = heads(&qkv[0])?;
        let k = heads(&qkv[1])?.contiguous()?;
        let v = heads(&qkv[2])?;
        let ys = attention(&q, &k, &v, None, (self.head_dim as f64).powf(-0.5))?;
        self.out_proj.forward(&ys)
    }
}

#[derive(Debug, Clone)]
struct EncoderLayer {
    layer_norm1: LayerNorm,
    self_attn: SelfAttention,
    layer_norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl EncoderLayer {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let (h, i, eps) = (cfg.hidden_size, cfg.intermediate_size, cfg.layer_norm_eps);
        Ok(EncoderLayer {
            layer_norm1: layer_norm(h, eps, vb.pp("layer_norm1"))?,
            self_attn: SelfAttention::new(cfg, vb.pp("self_attn"))?,
            layer_norm2: layer_norm(h, eps, vb.pp("layer_norm2"))?,
            fc1: linear(h, i, vb.pp("mlp").pp("fc1"))?,
            fc2: linear(i, h, vb.pp("mlp").pp("fc2"))?,
        })
    }
}

impl Module for EncoderLayer {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let xs = (xs + self.self_attn.forward(&self.layer_norm1.forward(xs)?)?)?;
        let h = gelu_tanh(&self.fc1.forward(&self.layer_norm2.forward(&xs)?)?)?;
        xs + self.fc2.forward(&h)?
    }
}

/// The SigLIP tower: patch + position embeddings, encoder, post-LayerNorm.
#[derive(Debug, Clone)]
pub struct VisionTransformer {
    embeddings: Embeddings,
    layers: Vec<EncoderLayer>,
    post_layernorm: LayerNorm,
    cfg: VisionConfig,
}

impl VisionTransformer {
    /// Loads the tower from the VarBuilder of `…vision_model`.
    pub fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.num_attention_heads == 0 || !cfg.hidden_size.is_multiple_of(cfg.num_attention_heads) {
            candle_core::bail!(
                "SigLIP width {} is not a multiple of {} heads",
                cfg.hidden_size,
                cfg.num_attention_heads
            );
        }
        let vb_l = vb.pp("encoder").pp("layers");
        let layers = (0..cfg.num_hidden_layers).map(|i| EncoderLayer::new(cfg, vb_l.pp(i))).collect::<Result<_>>()?;
        Ok(VisionTransformer {
            embeddings: Embeddings::new(cfg, vb.pp("embeddings"))?,
            layers,
            post_layernorm: layer_norm(cfg.hidden_size, cfg.layer_norm_eps, vb.pp("post_layernorm"))?,
            cfg: cfg.clone(),
        })
    }

    /// The tower's sizes.
    pub fn config(&self) -> &VisionConfig {
        &self.cfg
    }
}

impl Module for VisionTransformer {
    /// `[B, C, S, S]` pixels (SigLIP range [-1, 1]) → `[B, patches, hidden]`.
    fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let mut xs = self.embeddings.forward(pixels)?;
        for layer in &self.layers {
            xs = layer.forward(&xs)?;
        }
        self.post_layernorm.forward(&xs)
    }
}
