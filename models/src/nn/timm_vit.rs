//! Vision transformers under timm's key names (Dosovitskiy et al. 2021, "An Image is Worth 16x16
//! Words"), in the two variants of OpenVLA's fused backbone: DINOv2 with registers (Oquab et al.
//! 2024, Darcet et al. 2024: class + register tokens, LayerScale, position embeddings added to the
//! patches only) and SigLIP (Zhai et al. 2023: patches only, no LayerScale).
//!
//! timm 0.9 `VisionTransformer`: pre-norm blocks `x + ls1(attn(norm1(x)))`, `x + ls2(mlp(norm2(x)))`,
//! fused `qkv`, exact GELU, LayerNorm eps 1e-6. Prismatic reads the output of the second-to-last
//! block (`get_intermediate_layers(n={depth - 2})`, no final norm) without the prefix tokens, so
//! the last block, `norm` and SigLIP's `attn_pool` are never loaded.
//!
//! Computes in the dtype of its weights; softmax runs in F32 and LayerNorm accumulates in F32
//! (candle's kernel, like PyTorch's, rounds once at the end).

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{LayerNorm, LayerNormConfig, VarBuilder};

use crate::nn::linear::{Linear, linear};

/// timm's LayerNorm epsilon for these models.
const VIT_LN_EPS: f64 = 1e-6;

/// Which of the two families a tower belongs to; fixes the head width and the prefix tokens.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VitKind {
    /// `vit_large_patch14_reg4_dinov2`: heads of 64, class + register tokens, LayerScale.
    Dinov2Reg,
    /// `vit_so400m_patch14_siglip_224`: heads of 72, no prefix tokens.
    Siglip,
}

impl VitKind {
    /// Per-head width of the released towers; head counts follow from it.
    pub fn head_dim(self) -> usize {
        match self {
            VitKind::Dinov2Reg => 64,
            VitKind::Siglip => 72,
        }
    }
}

/// Sizes of a loaded tower, read from the tensor shapes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VitDims {
    /// Token width.
    pub embed_dim: usize,
    /// Blocks in the checkpoint (the last one is not run).
    pub depth: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// MLP hidden width.
    pub mlp_hidden: usize,
    /// Square patch side in pixels.
    pub patch_size: usize,
    /// Patches per image (the position-embedding rows).
    pub num_patches: usize,
    /// Class + register tokens in front of the patches.
    pub num_prefix_tokens: usize,
}

struct Attention {
    qkv: Linear,
    proj: Linear,
    num_heads: usize,
    head_dim: usize,
}

impl Attention {
    fn new(dim: usize, num_heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Attention {
            qkv: linear(dim, 3 * dim, vb.pp("qkv"))?,
            proj: linear(dim, dim, vb.pp("proj"))?,
            num_heads,
            head_dim: dim / num_heads,
        })
    }
}

impl Module for Attention {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (b_sz, n, dim) = xs.dims3()?;
        // [B, N, 3, heads, hd] -> [3, B, heads, N, hd]: rows of qkv are q, k, v, head-major inside.
        let qkv =
            self.qkv.forward(xs)?.reshape((b_sz, n, 3, self.num_heads, self.head_dim))?.permute((2, 0, 3, 1, 4))?;
        let q = qkv.get(0)?.contiguous()?;
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let scores = (q.matmul(&k.t()?)? * scale)?;
        let probs = candle_nn::ops::softmax_last_dim(&scores.to_dtype(DType::F32)?)?.to_dtype(q.dtype())?;
        let out = probs.matmul(&v)?.transpose(1, 2)?.reshape((b_sz, n, dim))?;
        self.proj.forward(&out)
    }
}

struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&super::activation::gelu_erf(&self.fc1.forward(xs)?)?)
    }
}

struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Option<Tensor>,
    norm2: LayerNorm,
    mlp: Mlp,
    ls2: Option<Tensor>,
}

impl Block {
    fn new(d: &VitDims, layer_scale: bool, vb: VarBuilder) -> Result<Self> {
        let ln = LayerNormConfig { eps: VIT_LN_EPS, ..Default::default() };
        // Prismatic's HF export renames timm's LayerScale `gamma` to `scale_factor`.
        let scale = |name: &str| -> Result<Option<Tensor>> {
            if layer_scale { vb.pp(name).get(d.embed_dim, "scale_factor").map(Some) } else { Ok(None) }
        };
        Ok(Block {
            norm1: candle_nn::layer_norm(d.embed_dim, ln, vb.pp("norm1"))?,
            attn: Attention::new(d.embed_dim, d.num_heads, vb.pp("attn"))?,
            ls1: scale("ls1")?,
            norm2: candle_nn::layer_norm(d.embed_dim, ln, vb.pp("norm2"))?,
            mlp: Mlp {
                fc1: linear(d.embed_dim, d.mlp_hidden, vb.pp("mlp").pp("fc1"))?,
                fc2: linear(d.mlp_hidden, d.embed_dim, vb.pp("mlp").pp("fc2"))?,
            },
            ls2: scale("ls2")?,
        })
    }
}

impl Module for Block {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let scaled = |h: Tensor, ls: &Option<Tensor>| match ls {
            Some(g) => h.broadcast_mul(g),
            None => Ok(h),
        };
        let xs = (xs + scaled(self.attn.forward(&self.norm1.forward(xs)?)?, &self.ls1)?)?;
        let h = scaled(self.mlp.forward(&self.norm2.forward(&xs)?)?, &self.ls2)?;
        xs + h
    }
}

/// A timm ViT that returns the patch tokens after its second-to-last block.
pub struct TimmVit {
    patch_weight: Tensor,
    patch_bias: Tensor,
    cls_token: Option<Tensor>,
    reg_token: Option<Tensor>,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    dims: VitDims,
}

impl TimmVit {
    /// Loads a tower; sizes come from the tensor shapes, head counts from the kind's head width.
    pub fn new(kind: VitKind, vb: VarBuilder) -> Result<Self> {
        let pos_embed = vb.get_unchecked("pos_embed")?;
        let (_, num_patches, embed_dim) = pos_embed.dims3()?;
        let vb_p = vb.pp("patch_embed").pp("proj");
        let conv = vb_p.get_unchecked("weight")?;
        let (_, in_chans, patch_size, _) = conv.dims4()?;
        if conv.dims() != [embed_dim, 3, patch_size, patch_size] {
            candle_core::bail!(
                "patch_embed.proj.weight has shape {:?}, expected [{embed_dim}, 3, p, p] (in_chans {in_chans})",
                conv.dims()
            );
        }
        let patch_bias = vb_p.get(embed_dim, "bias")?;
        let (cls_token, reg_token) = match kind {
            VitKind::Dinov2Reg => {
                let reg = vb.get_unchecked("reg_token")?;
                let num_reg = reg.dim(1)?;
                (Some(vb.get((1, 1, embed_dim), "cls_token")?), Some(vb.get((1, num_reg, embed_dim), "reg_token")?))
            }
            VitKind::Siglip => (None, None),
        };
        let num_prefix_tokens = cls_token.as_ref().map_or(0, |_| 1)
            + match &reg_token {
                Some(r) => r.dim(1)?,
                None => 0,
            };
        let vb_b = vb.pp("blocks");
        let depth = (0..).take_while(|i| vb_b.pp(i).pp("norm1").contains_tensor("weight")).count();
        if depth < 2 {
            candle_core::bail!("{depth} blocks; the features come from the second-to-last block");
        }
        let mlp_hidden = vb_b.pp(0).pp("mlp").pp("fc1").get_unchecked("bias")?.dim(0)?;
        if embed_dim % kind.head_dim() != 0 {
            candle_core::bail!("embed dim {embed_dim} is not a multiple of the head dim {}", kind.head_dim());
        }
        let dims = VitDims {
            embed_dim,
            depth,
            num_heads: embed_dim / kind.head_dim(),
            mlp_hidden,
            patch_size,
            num_patches,
            num_prefix_tokens,
        };
        let layer_scale = kind == VitKind::Dinov2Reg;
        let blocks = (0..depth - 1).map(|i| Block::new(&dims, layer_scale, vb_b.pp(i))).collect::<Result<Vec<_>>>()?;
        // Conv2d with stride = kernel is a matmul over flattened (c, y, x) patches.
        let patch_weight = conv.reshape((embed_dim, 3 * patch_size * patch_size))?;
        Ok(TimmVit { patch_weight, patch_bias, cls_token, reg_token, pos_embed, blocks, dims })
    }

    /// The loaded sizes.
    pub fn dims(&self) -> &VitDims {
        &self.dims
    }

    /// Normalised pixels `[B, 3, H, W]` -> patch tokens `[B, num_patches, embed_dim]`.
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let (b_sz, c, h, w) = pixels.dims4()?;
        let p = self.dims.patch_size;
        let (gh, gw) = (h / p, w / p);
        if c != 3 || gh * p != h || gw * p != w || gh * gw != self.dims.num_patches {
            candle_core::bail!(
                "pixels {:?} do not give the {} patches of {p}x{p} the position embedding has",
                pixels.dims(),
                self.dims.num_patches
            );
        }
        // [B, 3, gh, p, gw, p] -> [B, gh, gw, 3, p, p]: patch index = row * gw + col, as timm flattens.
        let patches = pixels
            .reshape((b_sz, 3, gh, p, gw, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((b_sz * gh * gw, 3 * p * p))?;
        let xs = patches.matmul(&self.patch_weight.t()?)?.broadcast_add(&self.patch_bias)?;
        let xs = xs.reshape((b_sz, gh * gw, self.dims.embed_dim))?.broadcast_add(&self.pos_embed)?;
        // no_embed_class: the position embedding covers the patches, then the prefix is prepended.
        let mut parts = Vec::with_capacity(3);
        for t in [&self.cls_token, &self.reg_token].into_iter().flatten() {
            parts.push(t.broadcast_as((b_sz, t.dim(1)?, self.dims.embed_dim))?.contiguous()?);
        }
        parts.push(xs);
        let mut xs = Tensor::cat(&parts, 1)?;
        for block in &self.blocks {
            xs = block.forward(&xs)?;
        }
        xs.narrow(1, self.dims.num_prefix_tokens, self.dims.num_patches)?.contiguous()
    }
}
