//! The Octo network (Octo Model Team, "Octo: An Open-Source Generalist Robot Policy", RSS 2024),
//! after octo-models/octo `octo/model/octo_module.py` and `octo/model/components/*`: SmallStem
//! image tokenizers with the goal image fused on channels, a T5 language encoder, learned
//! positional embeddings, token groups under block-causal attention rules, readout tokens, a
//! pre-LN transformer, and the DDPM `DiffusionActionHead`.
//!
//! Parameters are read in the Flax layout of the released checkpoints (`flax.rs`): Dense kernels
//! `(in, out)`, conv kernels HWIO, attention kernels `(D, heads, head_dim)`.
//!
//! Stage one (A4A affordance, `docs/model-formats.md`): [`OctoConfig::with_points`] adds the
//! `obs_points` observation group (one point-state token per window step, valid at the current
//! step only) and replaces the action head by `heads_points` over `[H, N·3]` residuals.

use std::collections::BTreeMap;

use candle_core::{DType, Device, IndexOp, Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::Deserialize;
use serde_json::Value;

use super::activation::gelu_tanh;
use super::cpu::{contiguous_f32, par_rows};
use super::t5::T5Encoder;

/// Epsilon of Flax's LayerNorm and GroupNorm defaults.
const NORM_EPS: f64 = 1e-6;
/// Flax GroupNorm default group count.
const GROUP_NORM_GROUPS: usize = 32;
/// Epsilon of `weight_standardize` in `vit_encoders.py`.
const WEIGHT_STD_EPS: f64 = 1e-5;
/// Offset of the cosine noise schedule (`cosine_beta_schedule`).
const COSINE_S: f64 = 0.008;
/// Largest beta of the schedule (`jnp.clip(betas, 0, 0.999)`).
const MAX_BETA: f32 = 0.999;

// ---------------------------------------------------------------------------------------------
// Configuration: the `model` block of Octo's config.json (ModuleSpec dictionaries).

/// `{"module": ..., "name": ..., "args": [...], "kwargs": {...}}`, Octo's serialised callables.
#[derive(Debug, Clone, Deserialize)]
pub struct ModuleSpec {
    /// Python module path.
    pub module: String,
    /// Class or function name.
    pub name: String,
    /// Positional arguments (unused by the released models).
    #[serde(default)]
    pub args: Vec<Value>,
    /// Keyword arguments.
    #[serde(default)]
    pub kwargs: serde_json::Map<String, Value>,
}

impl ModuleSpec {
    fn get<T: serde::de::DeserializeOwned>(&self, key: &str, default: T) -> std::result::Result<T, String> {
        match self.kwargs.get(key) {
            None | Some(Value::Null) => Ok(default),
            Some(v) => serde_json::from_value(v.clone()).map_err(|e| format!("{}.{key}: {e}", self.name)),
        }
    }
}

/// `transformer_kwargs` (`common_transformer_sizes`).
#[derive(Debug, Clone, Deserialize)]
pub struct TransformerKwargs {
    /// Encoder blocks.
    pub num_layers: usize,
    /// MLP hidden size.
    pub mlp_dim: usize,
    /// Attention heads.
    pub num_attention_heads: usize,
    /// Must be false: positions are added per token group.
    #[serde(default)]
    pub add_position_embedding: bool,
}

/// The `model` block of config.json.
#[derive(Debug, Clone, Deserialize)]
pub struct ModelConfig {
    /// Observation tokenizers by name (Flax iterates submodule dicts in sorted order).
    pub observation_tokenizers: BTreeMap<String, ModuleSpec>,
    /// Task tokenizers by name.
    pub task_tokenizers: BTreeMap<String, ModuleSpec>,
    /// Heads by name.
    pub heads: BTreeMap<String, ModuleSpec>,
    /// Readout name → tokens per timestep.
    pub readouts: BTreeMap<String, usize>,
    /// Width D of every token.
    pub token_embedding_size: usize,
    /// Transformer sizes.
    pub transformer_kwargs: TransformerKwargs,
    /// Timesteps the positional embeddings cover.
    pub max_horizon: usize,
    /// Octo 1.5: task tokens repeated inside every timestep block.
    #[serde(default)]
    pub repeat_task_tokens: bool,
    /// Octo 1.5: `True`; the December 2023 models used the off-by-one group assignment.
    #[serde(default)]
    pub use_correct_attention: bool,
}

/// SmallStem settings (`vit_encoders.py::SmallStem`).
#[derive(Debug, Clone, PartialEq)]
pub struct StemConfig {
    /// Kernel size per conv.
    pub kernel_sizes: Vec<usize>,
    /// Stride per conv.
    pub strides: Vec<usize>,
    /// Output channels per conv.
    pub features: Vec<usize>,
    /// Symmetric padding per conv.
    pub padding: Vec<usize>,
    /// Channels of the final patch embedding.
    pub num_features: usize,
    /// SmallStem16: 16, SmallStem32: 32 (the embedding conv is patch_size/16 wide).
    pub patch_size: usize,
}

/// One `ImageTokenizer`.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageTokenizerConfig {
    /// Tokenizer name (`primary`), used as the camera name; its group is `obs_<name>`.
    pub name: String,
    /// Observation key (`image_primary`).
    pub obs_key: String,
    /// Whether the goal image of the same key is stacked on channels.
    pub goal_stack: bool,
    /// The encoder.
    pub stem: StemConfig,
}

/// The `DiffusionActionHead` settings.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadConfig {
    /// Head name in `heads` (`action`).
    pub name: String,
    /// Readout group it reads (`readout_action`).
    pub readout_key: String,
    /// Actions per chunk.
    pub action_horizon: usize,
    /// Values per action.
    pub action_dim: usize,
    /// Clip of every denoising step.
    pub max_action: f32,
    /// FourierFeatures width.
    pub time_dim: usize,
    /// MLPResNet blocks.
    pub num_blocks: usize,
    /// MLPResNet width.
    pub hidden_dim: usize,
    /// LayerNorm inside the MLPResNet blocks.
    pub use_layer_norm: bool,
    /// Default denoising steps.
    pub diffusion_steps: usize,
}

/// Name of the stage-one point-state observation tokenizer (its group is `obs_points`).
pub const POINTS_TOKENIZER: &str = "points";

/// Everything the network needs, checked against what this port implements.
#[derive(Debug, Clone, PartialEq)]
pub struct OctoConfig {
    /// Image tokenizers in token order.
    pub image_tokenizers: Vec<ImageTokenizerConfig>,
    /// Name of the language task tokenizer (its group is `task_<name>`).
    pub language: String,
    /// Readout groups (name, tokens) in token order.
    pub readouts: Vec<(String, usize)>,
    /// Token width D.
    pub token_embedding_size: usize,
    /// Encoder blocks.
    pub num_layers: usize,
    /// MLP hidden size.
    pub mlp_dim: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// Positional embedding timesteps.
    pub max_horizon: usize,
    /// Task tokens repeated per timestep.
    pub repeat_task_tokens: bool,
    /// Group assignment of `BlockTransformer._get_position` (`side="right"` when true).
    pub use_correct_attention: bool,
    /// The action head (stage one: the residual head).
    pub head: HeadConfig,
    /// Stage one: values of the point state fed to `obs_points_projection`.
    pub points: Option<usize>,
}

impl OctoConfig {
    /// The stage-one network: the `obs_points` group over `point_state_len` inputs, and the head
    /// `heads_points` with the native head's settings over `horizon` steps of `residual_dim`.
    pub fn with_points(&self, point_state_len: usize, horizon: usize, residual_dim: usize) -> Self {
        let head = HeadConfig {
            name: POINTS_TOKENIZER.into(),
            action_horizon: horizon,
            action_dim: residual_dim,
            ..self.head.clone()
        };
        OctoConfig { points: Some(point_state_len), head, ..self.clone() }
    }

    /// Resolves the `model` block; errors say which setting this port does not implement.
    pub fn from_model(m: &ModelConfig) -> std::result::Result<Self, String> {
        if m.transformer_kwargs.add_position_embedding {
            return Err("transformer_kwargs.add_position_embedding is not supported".into());
        }
        let mut image_tokenizers = Vec::new();
        for (name, spec) in &m.observation_tokenizers {
            if spec.name != "ImageTokenizer" {
                return Err(format!("observation_tokenizers.{name}: {} is not supported", spec.name));
            }
            if spec.get("use_token_learner", false)? || spec.get("conditioning_type", "none".to_string())? != "none" {
                return Err(format!("observation_tokenizers.{name}: token learner / FiLM are not supported"));
            }
            let obs_keys: Vec<String> = spec.get("obs_stack_keys", vec![])?;
            let task_keys: Vec<String> = spec.get("task_stack_keys", vec![])?;
            let [obs_key] = obs_keys.as_slice() else {
                return Err(format!("observation_tokenizers.{name}: exactly one obs_stack_keys entry is supported"));
            };
            if !obs_key.starts_with("image_") || obs_key.contains(['*', '.', '[', '(', '|', '+', '?']) {
                return Err(format!(
                    "observation_tokenizers.{name}: obs_stack_keys {obs_key:?} is not a plain image key"
                ));
            }
            let goal_stack = match task_keys.as_slice() {
                [] => false,
                [k] if k == obs_key => true,
                _ => return Err(format!("observation_tokenizers.{name}: task_stack_keys must be [] or [{obs_key:?}]")),
            };
            let enc: ModuleSpec =
                spec.get("encoder", None::<ModuleSpec>)?.ok_or(format!("observation_tokenizers.{name}: no encoder"))?;
            let patch_default = match enc.name.as_str() {
                "SmallStem16" => 16,
                "SmallStem32" | "SmallStem" => 32,
                other => return Err(format!("observation_tokenizers.{name}.encoder: {other} is not supported")),
            };
            if enc.get("use_film", false)? || enc.get("img_norm_type", "default".to_string())? != "default" {
                return Err(format!(
                    "observation_tokenizers.{name}.encoder: FiLM / image norm types are not supported"
                ));
            }
            let stem = StemConfig {
                kernel_sizes: enc.get("kernel_sizes", vec![3, 3, 3, 3])?,
                strides: enc.get("strides", vec![2, 2, 2, 2])?,
                features: enc.get("features", vec![32, 96, 192, 384])?,
                padding: enc.get("padding", vec![1, 1, 1, 1])?,
                num_features: enc.get("num_features", 512)?,
                patch_size: enc.get("patch_size", patch_default)?,
            };
            let n = stem.features.len();
            if stem.kernel_sizes.len() != n || stem.strides.len() != n || stem.padding.len() != n {
                return Err(format!("observation_tokenizers.{name}.encoder: per-conv lists differ in length"));
            }
            if stem.patch_size < 16 {
                return Err(format!("observation_tokenizers.{name}.encoder: patch_size {} < 16", stem.patch_size));
            }
            image_tokenizers.push(ImageTokenizerConfig {
                name: name.clone(),
                obs_key: obs_key.clone(),
                goal_stack,
                stem,
            });
        }
        if image_tokenizers.is_empty() {
            return Err("no observation tokenizer".into());
        }
        let [(language, lang_spec)] = m.task_tokenizers.iter().collect::<Vec<_>>()[..] else {
            return Err("exactly one task tokenizer (language) is supported".into());
        };
        if lang_spec.name != "LanguageTokenizer" {
            return Err(format!("task_tokenizers.{language}: {} is not supported", lang_spec.name));
        }
        let encoder: String = lang_spec.get("encoder", String::new())?;
        if !encoder.contains("t5") {
            return Err(format!("task_tokenizers.{language}: encoder {encoder:?} is not a T5 model"));
        }
        let [(head_name, head)] = m.heads.iter().collect::<Vec<_>>()[..] else {
            return Err("exactly one head is supported".into());
        };
        if head.name != "DiffusionActionHead" {
            return Err(format!("heads.{head_name}: {} is not supported (only DiffusionActionHead)", head.name));
        }
        if head.get("use_map", false)? {
            return Err(format!("heads.{head_name}: use_map is not supported"));
        }
        let head = HeadConfig {
            name: head_name.clone(),
            readout_key: head.get("readout_key", String::new())?,
            action_horizon: head.get("action_horizon", head.get("pred_horizon", 1)?)?,
            action_dim: head.get("action_dim", 7)?,
            max_action: head.get("max_action", 5.0)?,
            time_dim: head.get("time_dim", 32)?,
            num_blocks: head.get("num_blocks", 3)?,
            hidden_dim: head.get("hidden_dim", 256)?,
            use_layer_norm: head.get("use_layer_norm", true)?,
            diffusion_steps: head.get("diffusion_steps", 20)?,
        };
        let readouts: Vec<(String, usize)> = m.readouts.iter().map(|(k, &v)| (k.clone(), v)).collect();
        if !readouts.iter().any(|(r, _)| format!("readout_{r}") == head.readout_key) {
            return Err(format!("heads.{}: readout_key {:?} is not a readout", head.name, head.readout_key));
        }
        if m.transformer_kwargs.num_attention_heads == 0
            || !m.token_embedding_size.is_multiple_of(m.transformer_kwargs.num_attention_heads)
        {
            return Err("token_embedding_size is not a multiple of num_attention_heads".into());
        }
        Ok(OctoConfig {
            image_tokenizers,
            language: language.clone(),
            readouts,
            token_embedding_size: m.token_embedding_size,
            num_layers: m.transformer_kwargs.num_layers,
            mlp_dim: m.transformer_kwargs.mlp_dim,
            num_heads: m.transformer_kwargs.num_attention_heads,
            max_horizon: m.max_horizon,
            repeat_task_tokens: m.repeat_task_tokens,
            use_correct_attention: m.use_correct_attention,
            head,
            points: None,
        })
    }
}

// ---------------------------------------------------------------------------------------------
// Layers in the Flax layout.

/// `nn.Dense`: kernel `(in, out)`, bias `(out,)`.
#[derive(Debug, Clone)]
struct Dense {
    kernel: Tensor,
    bias: Tensor,
}

impl Dense {
    fn new(d_in: usize, d_out: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Dense { kernel: vb.get((d_in, d_out), "kernel")?, bias: vb.get(d_out, "bias")? })
    }
}

impl Module for Dense {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let mut dims = xs.dims().to_vec();
        let last = dims.len() - 1;
        let rows = xs.elem_count() / dims[last];
        let ys = xs.reshape((rows, dims[last]))?.matmul(&self.kernel)?.broadcast_add(&self.bias)?;
        dims[last] = self.kernel.dim(1)?;
        ys.reshape(dims)
    }
}

fn layer_norm(d: usize, vb: VarBuilder) -> Result<candle_nn::LayerNorm> {
    Ok(candle_nn::LayerNorm::new(vb.get(d, "scale")?, vb.get(d, "bias")?, NORM_EPS))
}

/// `nn.Conv` / `StdConv` with a bias, NCHW at run time.
#[derive(Debug, Clone)]
struct Conv {
    weight: Tensor,
    bias: Tensor,
    stride: usize,
    padding: usize,
}

impl Conv {
    /// `standardize`: StdConv's `weight_standardize`, folded in once at load (in f64).
    fn new(
        k: usize,
        c_in: usize,
        c_out: usize,
        stride: usize,
        padding: usize,
        standardize: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let hwio = vb.get((k, k, c_in, c_out), "kernel")?;
        let hwio = if standardize {
            let w = hwio.to_dtype(DType::F64)?.reshape((k * k * c_in, c_out))?;
            let mean = w.mean_keepdim(0)?;
            let centered = w.broadcast_sub(&mean)?;
            let std = centered.sqr()?.mean_keepdim(0)?.sqrt()?;
            centered.broadcast_div(&(std + WEIGHT_STD_EPS)?)?.reshape((k, k, c_in, c_out))?.to_dtype(hwio.dtype())?
        } else {
            hwio
        };
        let weight = hwio.permute((3, 2, 0, 1))?.contiguous()?;
        Ok(Conv { weight, bias: vb.get(c_out, "bias")?, stride, padding })
    }
}

impl Module for Conv {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let ys = xs.conv2d(&self.weight, self.padding, self.stride, 1, 1)?;
        ys.broadcast_add(&self.bias.reshape((1, (), 1, 1))?)
    }
}

/// Conv bias + GroupNorm + ReLU in one pass per group (NCHW, CPU): the three are ~12 candle
/// passes over the largest activations of the stem.
#[derive(Debug, Clone)]
struct ConvBiasGroupNormRelu {
    conv_bias: Vec<f32>,
    scale: Vec<f32>,
    bias: Vec<f32>,
    groups: usize,
}

impl candle_core::CustomOp1 for ConvBiasGroupNormRelu {
    fn name(&self) -> &'static str {
        "octo-conv-bias-group-norm-relu"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let src = contiguous_f32(s, l, self.name())?;
        let (_, c, h, w) = l.shape().dims4()?;
        if c != self.scale.len() || c % self.groups != 0 {
            candle_core::bail!("{}: {c} channels for {} groups of {}", self.name(), self.groups, self.scale.len());
        }
        let per = c / self.groups;
        let plane = h * w;
        let mut out = src.to_vec();
        par_rows(&mut out, per * plane, |r, block| {
            let c0 = (r % self.groups) * per;
            let (mut sum, mut sq) = (0f64, 0f64);
            for (k, ch) in block.chunks_mut(plane).enumerate() {
                let b = self.conv_bias[c0 + k];
                for v in ch.iter_mut() {
                    *v += b;
                    sum += f64::from(*v);
                    sq += f64::from(*v) * f64::from(*v);
                }
            }
            let n = (per * plane) as f64;
            let mean = sum / n;
            let var = (sq / n - mean * mean).max(0.0);
            let rstd = (1.0 / (var + NORM_EPS).sqrt()) as f32;
            let mean = mean as f32;
            for (k, ch) in block.chunks_mut(plane).enumerate() {
                let (g, b) = (self.scale[c0 + k] * rstd, self.bias[c0 + k]);
                for v in ch.iter_mut() {
                    *v = ((*v - mean) * g + b).max(0.0);
                }
            }
        });
        Ok((candle_core::CpuStorage::F32(out), l.shape().clone()))
    }
}

/// `SmallStem`: [StdConv → GroupNorm → ReLU]×n, then a patch-embedding conv.
#[derive(Debug, Clone)]
struct SmallStem {
    convs: Vec<(Conv, candle_nn::GroupNorm, ConvBiasGroupNormRelu)>,
    embedding: Conv,
}

impl SmallStem {
    fn new(cfg: &StemConfig, c_in: usize, vb: VarBuilder) -> Result<Self> {
        let mut convs = Vec::new();
        let mut c = c_in;
        for (i, &f) in cfg.features.iter().enumerate() {
            let conv = Conv::new(
                cfg.kernel_sizes[i],
                c,
                f,
                cfg.strides[i],
                cfg.padding[i],
                true,
                vb.pp(format!("StdConv_{i}")),
            )?;
            let gn = vb.pp(format!("GroupNorm_{i}"));
            let (scale, bias) = (gn.get(f, "scale")?, gn.get(f, "bias")?);
            let fused = ConvBiasGroupNormRelu {
                conv_bias: conv.bias.to_dtype(DType::F32)?.to_vec1()?,
                scale: scale.to_dtype(DType::F32)?.to_vec1()?,
                bias: bias.to_dtype(DType::F32)?.to_vec1()?,
                groups: GROUP_NORM_GROUPS,
            };
            let norm = candle_nn::GroupNorm::new(scale, bias, f, GROUP_NORM_GROUPS, NORM_EPS)?;
            convs.push((conv, norm, fused));
            c = f;
        }
        let p = cfg.patch_size / 16;
        let embedding = Conv::new(p, c, cfg.num_features, p, 0, false, vb.pp("embedding"))?;
        Ok(SmallStem { convs, embedding })
    }

    /// (N, C, H, W) pixels in [-1, 1] → (N, h·w, num_features), tokens row-major over (h, w).
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let mut xs = xs.clone();
        for (conv, norm, fused) in &self.convs {
            xs = if xs.device().is_cpu() && xs.dtype() == DType::F32 {
                let ys = xs.conv2d(&conv.weight, conv.padding, conv.stride, 1, 1)?;
                ys.contiguous()?.apply_op1_no_bwd(fused)?
            } else {
                norm.forward(&conv.forward(&xs)?)?.relu()?
            };
        }
        let xs = self.embedding.forward(&xs)?;
        let (n, c, h, w) = xs.dims4()?;
        xs.permute((0, 2, 3, 1))?.reshape((n, h * w, c))
    }
}

/// Output size of one conv.
fn conv_out(size: usize, k: usize, stride: usize, pad: usize) -> usize {
    (size + 2 * pad).saturating_sub(k) / stride + 1
}

impl StemConfig {
    /// Tokens of an image of `height` × `width`.
    pub fn tokens(&self, height: usize, width: usize) -> usize {
        let (mut h, mut w) = (height, width);
        for i in 0..self.features.len() {
            h = conv_out(h, self.kernel_sizes[i], self.strides[i], self.padding[i]);
            w = conv_out(w, self.kernel_sizes[i], self.strides[i], self.padding[i]);
        }
        let p = self.patch_size / 16;
        (h / p) * (w / p)
    }
}

/// One observation tokenizer: stem, `obs_<name>_projection`, `obs_<name>_pos_embedding`.
#[derive(Debug, Clone)]
struct ImageTokenizer {
    stem: SmallStem,
    projection: Dense,
    pos_embedding: Tensor,
    tokens: usize,
}

/// Pre-LN `Encoder1DBlock` with a fused q/k/v projection.
#[derive(Debug, Clone)]
struct EncoderBlock {
    ln0: candle_nn::LayerNorm,
    qkv: Tensor,
    qkv_bias: Tensor,
    out_kernel: Tensor,
    out_bias: Tensor,
    ln1: candle_nn::LayerNorm,
    mlp0: Dense,
    mlp1: Dense,
    num_heads: usize,
    head_dim: usize,
}

impl EncoderBlock {
    fn new(cfg: &OctoConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.token_embedding_size;
        let (h, hd) = (cfg.num_heads, d / cfg.num_heads);
        let attn = vb.pp("MultiHeadDotProductAttention_0");
        let mut kernels = Vec::new();
        let mut biases = Vec::new();
        for name in ["query", "key", "value"] {
            kernels.push(attn.pp(name).get((d, h, hd), "kernel")?.reshape((d, h * hd))?);
            biases.push(attn.pp(name).get((h, hd), "bias")?.reshape(h * hd)?);
        }
        let mlp = vb.pp("MlpBlock_0");
        Ok(EncoderBlock {
            ln0: layer_norm(d, vb.pp("LayerNorm_0"))?,
            qkv: Tensor::cat(&kernels, 1)?,
            qkv_bias: Tensor::cat(&biases, 0)?,
            out_kernel: attn.pp("out").get((h, hd, d), "kernel")?.reshape((h * hd, d))?,
            out_bias: attn.pp("out").get(d, "bias")?,
            ln1: layer_norm(d, vb.pp("LayerNorm_1"))?,
            mlp0: Dense::new(d, cfg.mlp_dim, mlp.pp("Dense_0"))?,
            mlp1: Dense::new(cfg.mlp_dim, d, mlp.pp("Dense_1"))?,
            num_heads: h,
            head_dim: hd,
        })
    }

    /// `keep`: (B, 1, L, L) u8 attention mask. With `rows`, only those query rows are computed
    /// (keys and values still span the sequence) and (B, rows, D) comes back.
    fn forward(&self, xs: &Tensor, keep: &Tensor, rows: Option<&Tensor>) -> Result<Tensor> {
        let (b_sz, seq_len, d) = xs.dims3()?;
        let y = self.ln0.forward(xs)?;
        let qkv = y.reshape((b_sz * seq_len, d))?.matmul(&self.qkv)?.broadcast_add(&self.qkv_bias)?;
        let qkv = qkv.reshape((b_sz, seq_len, 3, self.num_heads, self.head_dim))?.permute((2, 0, 3, 1, 4))?;
        let (q, keep, residual) = match rows {
            None => (qkv.i(0)?.contiguous()?, keep.clone(), xs.clone()),
            Some(r) => (
                qkv.i(0)?.contiguous()?.index_select(r, 2)?,
                keep.index_select(r, 2)?,
                xs.contiguous()?.index_select(r, 1)?,
            ),
        };
        let n = q.dim(2)?;
        // flax MultiHeadDotProductAttention scales q by 1/sqrt(head_dim) before the dot.
        let q = (q / (self.head_dim as f64).sqrt())?;
        let k = qkv.i(1)?.contiguous()?;
        let v = qkv.i(2)?.contiguous()?;
        let w = masked_softmax(&q.matmul(&k.t()?)?, &keep)?;
        let o = w.matmul(&v)?.transpose(1, 2)?.reshape((b_sz * n, self.num_heads * self.head_dim))?;
        let o = o.matmul(&self.out_kernel)?.broadcast_add(&self.out_bias)?.reshape((b_sz, n, d))?;
        let xs = (residual + o)?;
        let y = self.mlp1.forward(&gelu_tanh(&self.mlp0.forward(&self.ln1.forward(&xs)?)?)?)?;
        xs + y
    }
}

/// One MLPResNet block: LN → Dense(4h) → swish → Dense(h), residual.
#[derive(Debug, Clone)]
struct MlpResNetBlock {
    norm: Option<candle_nn::LayerNorm>,
    dense0: Dense,
    dense1: Dense,
}

/// The `ScoreActor` of the diffusion head.
#[derive(Debug, Clone)]
struct ScoreNetwork {
    time_kernel: Tensor,
    cond0: Dense,
    cond1: Dense,
    input: Dense,
    blocks: Vec<MlpResNetBlock>,
    output: Dense,
}

impl ScoreNetwork {
    fn new(cfg: &HeadConfig, emb_dim: usize, vb: VarBuilder) -> Result<Self> {
        let out = cfg.action_horizon * cfg.action_dim;
        let t = cfg.time_dim;
        let time_kernel = vb.pp("time_preprocess").get((t / 2, 1), "kernel")?;
        let cond = vb.pp("cond_encoder");
        let rev = vb.pp("reverse_network");
        let h = cfg.hidden_dim;
        let blocks = (0..cfg.num_blocks)
            .map(|i| {
                let b = rev.pp(format!("MLPResNetBlock_{i}"));
                Ok(MlpResNetBlock {
                    norm: if cfg.use_layer_norm { Some(layer_norm(h, b.pp("LayerNorm_0"))?) } else { None },
                    dense0: Dense::new(h, 4 * h, b.pp("Dense_0"))?,
                    dense1: Dense::new(4 * h, h, b.pp("Dense_1"))?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(ScoreNetwork {
            time_kernel,
            cond0: Dense::new(t, 2 * t, cond.pp("Dense_0"))?,
            cond1: Dense::new(2 * t, t, cond.pp("Dense_1"))?,
            input: Dense::new(t + emb_dim + out, h, rev.pp("Dense_0"))?,
            blocks,
            output: Dense::new(h, out, rev.pp("Dense_1"))?,
        })
    }

    /// eps(emb (B, D), x (B, A), t) → (B, A).
    fn forward(&self, emb: &Tensor, xs: &Tensor, t: usize) -> Result<Tensor> {
        let b_sz = xs.dim(0)?;
        // FourierFeatures: (2π·t) @ Wᵀ, cos first.
        let tt = Tensor::full(2.0f32 * std::f32::consts::PI * t as f32, (b_sz, 1), xs.device())?;
        let f = tt.broadcast_mul(&self.time_kernel.t()?)?;
        let t_ff = Tensor::cat(&[f.cos()?, f.sin()?], 1)?;
        let c = self.cond1.forward(&self.cond0.forward(&t_ff)?.silu()?)?;
        let mut h = self.input.forward(&Tensor::cat(&[&c, emb, xs], 1)?)?;
        for b in &self.blocks {
            let y = match &b.norm {
                Some(n) => n.forward(&h)?,
                None => h.clone(),
            };
            h = (&h + b.dense1.forward(&b.dense0.forward(&y)?.silu()?)?)?;
        }
        self.output.forward(&h.silu()?)
    }
}

/// `cosine_beta_schedule(steps)` in f32, as JAX computes it.
pub fn cosine_betas(steps: usize) -> Vec<f32> {
    let ac: Vec<f32> = (0..=steps)
        .map(|i| {
            let t = i as f32 / steps as f32;
            let a = ((t + COSINE_S as f32) / (1.0 + COSINE_S) as f32 * std::f32::consts::PI * 0.5).cos();
            a * a
        })
        .collect();
    let ac0 = ac[0];
    let ac: Vec<f32> = ac.iter().map(|a| a / ac0).collect();
    (0..steps).map(|i| (1.0 - ac[i + 1] / ac[i]).clamp(0.0, MAX_BETA)).collect()
}

// ---------------------------------------------------------------------------------------------
// Fused CPU kernels: candle runs masked softmax and conv bias + GroupNorm + ReLU as several
// passes; at Octo's sizes these passes cost as much as the matmuls (GELU: nn/activation.rs).

/// `softmax(where(keep, logits, f32::MIN))` over the last dim (flax's masked attention), with
/// logits (B, H, Lq, Lk) and keep (B, 1, Lq, Lk) u8.
struct MaskedSoftmax;

impl candle_core::CustomOp2 for MaskedSoftmax {
    fn name(&self) -> &'static str {
        "octo-masked-softmax"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let logits = contiguous_f32(s1, l1, self.name())?;
        let keep = match (s2, l2.contiguous_offsets()) {
            (candle_core::CpuStorage::U8(v), Some((a, b))) => &v[a..b],
            _ => candle_core::bail!("{}: keep must be a contiguous u8 tensor", self.name()),
        };
        let (b_sz, heads, lq, lk) = l1.shape().dims4()?;
        if l2.shape().dims() != [b_sz, 1, lq, lk] {
            candle_core::bail!("{}: keep {:?} for logits {:?}", self.name(), l2.shape(), l1.shape());
        }
        let mut out = logits.to_vec();
        par_rows(&mut out, lk, |r, row| {
            let (b, q) = (r / (heads * lq), r % lq);
            let k = &keep[(b * lq + q) * lk..(b * lq + q + 1) * lk];
            let max = row.iter().zip(k).filter(|(_, k)| **k != 0).map(|(x, _)| *x).fold(f32::NEG_INFINITY, f32::max);
            if max == f32::NEG_INFINITY {
                // Every key masked: flax's softmax over equal f32::MIN logits is uniform.
                row.fill(1.0 / lk as f32);
                return;
            }
            let mut sum = 0.0f32;
            for (x, k) in row.iter_mut().zip(k) {
                *x = if *k != 0 { (*x - max).exp() } else { 0.0 };
                sum += *x;
            }
            for x in row.iter_mut() {
                *x /= sum;
            }
        });
        Ok((candle_core::CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Attention weights from logits and the keep mask.
fn masked_softmax(logits: &Tensor, keep: &Tensor) -> Result<Tensor> {
    if logits.device().is_cpu() && logits.dtype() == DType::F32 {
        logits.contiguous()?.apply_op2_no_bwd(&keep.contiguous()?, &MaskedSoftmax)
    } else {
        let neg = Tensor::full(f32::MIN, logits.shape(), logits.device())?.to_dtype(logits.dtype())?;
        let masked = keep.broadcast_as(logits.shape())?.where_cond(logits, &neg)?;
        candle_nn::ops::softmax_last_dim(&masked)
    }
}

// ---------------------------------------------------------------------------------------------
// Token groups and the block-causal mask (block_transformer.py).

/// When one group may attend another (`AttentionRule`, the two the released models use).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rule {
    /// `other.timestep <= self.timestep`.
    Causal,
    /// Never.
    Never,
}

/// A token group as the mask sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct Group {
    /// Group name (`task_language`, `obs_primary`, `readout_action`, ...).
    pub name: String,
    /// Tokens per timestep (or in the prefix).
    pub tokens: usize,
    /// Prefix groups come once, before the timesteps (timestep −1).
    pub prefix: bool,
    /// (fnmatch pattern, rule), first match wins; no match = never.
    pub rules: Vec<(String, Rule)>,
}

/// fnmatch with `*` wildcards only (the patterns Octo uses).
fn fnmatch(pattern: &str, name: &str) -> bool {
    match pattern.split_once('*') {
        None => pattern == name,
        Some((head, tail)) => {
            name.len() >= head.len()
                && name.starts_with(head)
                && (0..=name.len() - head.len()).any(|i| fnmatch(tail, &name[head.len() + i..]))
        }
    }
}

impl Group {
    fn rule_for(&self, other: &str) -> Rule {
        self.rules.iter().find(|(p, _)| fnmatch(p, other)).map(|(_, r)| *r).unwrap_or(Rule::Never)
    }
}

/// The token groups of one layout, as `OctoTransformer.__call__` builds them: `image_tokens[i]`
/// is the token count of image tokenizer i, or `None` when its camera is absent (group skipped).
pub fn groups(cfg: &OctoConfig, image_tokens: &[Option<usize>], text_tokens: usize) -> Vec<Group> {
    let task_rules = vec![("task_*".to_string(), Rule::Causal)];
    let obs_rules = vec![("task_*".to_string(), Rule::Causal), ("obs_*".to_string(), Rule::Causal)];
    let lang_group = format!("task_{}", cfg.language);
    let mut out = vec![Group { name: lang_group.clone(), tokens: text_tokens, prefix: true, rules: task_rules }];
    for (name, n) in observation_groups(cfg, image_tokens) {
        out.push(Group { name: format!("obs_{name}"), tokens: n, prefix: false, rules: obs_rules.clone() });
    }
    if cfg.repeat_task_tokens {
        out.push(Group {
            name: format!("obs_{lang_group}"),
            tokens: text_tokens,
            prefix: false,
            rules: obs_rules.clone(),
        });
    }
    for (name, n) in &cfg.readouts {
        let g = format!("readout_{name}");
        let mut rules = obs_rules.clone();
        rules.push((g.clone(), Rule::Causal));
        out.push(Group { name: g, tokens: *n, prefix: false, rules });
    }
    out
}

/// Observation tokenizers in Flax's (sorted-name) order with their tokens per timestep: the
/// present image tokenizers and, at stage one, the one-token `points` group.
fn observation_groups(cfg: &OctoConfig, image_tokens: &[Option<usize>]) -> Vec<(String, usize)> {
    let mut out: Vec<(String, usize)> =
        cfg.image_tokenizers.iter().zip(image_tokens).filter_map(|(t, n)| n.map(|n| (t.name.clone(), n))).collect();
    if cfg.points.is_some() {
        out.push((POINTS_TOKENIZER.to_string(), 1));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// The static (L, L) attention rules: entry `i * L + j` says whether token i may attend token j
/// (`BlockTransformer.generate_attention_mask` before the padding mask).
pub fn attention_rules(groups: &[Group], window: usize, correct: bool) -> Vec<bool> {
    let prefix: Vec<&Group> = groups.iter().filter(|g| g.prefix).collect();
    let steps: Vec<&Group> = groups.iter().filter(|g| !g.prefix).collect();
    let n_prefix: usize = prefix.iter().map(|g| g.tokens).sum();
    let per_step: usize = steps.iter().map(|g| g.tokens).sum();
    let total = n_prefix + window * per_step;
    // searchsorted(cumsum(tokens), i, side): "right" normally, "left" for the v1.0 off-by-one.
    let position = |i: usize, gs: &[&Group]| -> usize {
        let mut cum = 0;
        for (idx, g) in gs.iter().enumerate() {
            cum += g.tokens;
            if (correct && cum > i) || (!correct && cum >= i) {
                return idx;
            }
        }
        gs.len()
    };
    // (group index into `groups`, timestep) per token; prefix tokens sit at timestep -1.
    let index_of = |g: &Group| groups.iter().position(|h| std::ptr::eq(h, g)).unwrap_or(0);
    let meta: Vec<(usize, i64)> = (0..total)
        .map(|i| {
            if i < n_prefix {
                (index_of(prefix[position(i, &prefix).min(prefix.len() - 1)]), -1)
            } else {
                let (t, r) = ((i - n_prefix) / per_step, (i - n_prefix) % per_step);
                (index_of(steps[position(r, &steps).min(steps.len() - 1)]), t as i64)
            }
        })
        .collect();
    let causal: Vec<Vec<bool>> =
        groups.iter().map(|gi| groups.iter().map(|gj| gi.rule_for(&gj.name) == Rule::Causal).collect()).collect();
    let mut out = vec![false; total * total];
    for (i, &(gi, ti)) in meta.iter().enumerate() {
        let row = &causal[gi];
        for (j, &(gj, tj)) in meta.iter().enumerate() {
            out[i * total + j] = row[gj] && tj <= ti;
        }
    }
    out
}

// ---------------------------------------------------------------------------------------------
// The network.

/// One batch of Octo inputs, already on the device.
#[derive(Debug, Clone)]
pub struct OctoInputs {
    /// Per image tokenizer: pixels (B·W, C, H, W) in [-1, 1] with the goal on channels 3..6
    /// (when the tokenizer stacks it), or `None` when no frame has this camera (group dropped).
    pub images: Vec<Option<Tensor>>,
    /// Per image tokenizer: (B, W) u8, the `pad_mask_dict` entry of the camera.
    pub image_masks: Vec<Option<Tensor>>,
    /// (B, W) u8: false marks a padded history step.
    pub timestep_pad_mask: Tensor,
    /// (B, L_text, d_t5): the T5 last hidden state of the instruction.
    pub text_hidden: Tensor,
    /// (B,) u8: whether the instruction counts (false for goal-only tasks).
    pub text_mask: Tensor,
    /// Stage one: (B, N·(3C+1)) point state of the current step.
    pub points: Option<Tensor>,
}

/// Transformer outputs the head needs, with the diagnostics parity tests compare.
#[derive(Debug, Clone)]
pub struct TransformerOutput {
    /// (B, W, D): the head's readout embedding per timestep (mean over its tokens).
    pub readout: Tensor,
    /// (B, L, L) u8: the attention mask used (rules AND key padding).
    pub attention_mask: Tensor,
}

/// The Octo network: tokenizers, block transformer and diffusion head.
#[derive(Debug, Clone)]
pub struct OctoModel {
    cfg: OctoConfig,
    image_tokenizers: Vec<ImageTokenizer>,
    t5: T5Encoder,
    text_projection: Dense,
    text_pos_embedding: Tensor,
    readout_pos_embeddings: Vec<Tensor>,
    blocks: Vec<EncoderBlock>,
    encoder_norm: candle_nn::LayerNorm,
    score: ScoreNetwork,
    text_tokens: usize,
    /// Stage one: `obs_points_projection` and `obs_points_pos_embedding`.
    points: Option<(Dense, Tensor)>,
}

impl OctoModel {
    /// Builds the network; `image_sizes[i]` is (height, width) of image tokenizer i. `vb` points
    /// at the root of the parameter tree (`octo_transformer`, `heads_action`).
    pub fn new(cfg: &OctoConfig, image_sizes: &[(usize, usize)], vb: VarBuilder) -> Result<Self> {
        let d = cfg.token_embedding_size;
        let ot = vb.pp("octo_transformer");
        let mut image_tokenizers = Vec::new();
        for (tok, &(h, w)) in cfg.image_tokenizers.iter().zip(image_sizes) {
            let c_in = if tok.goal_stack { 6 } else { 3 };
            let stem = SmallStem::new(
                &tok.stem,
                c_in,
                ot.pp(format!("observation_tokenizers_{}", tok.name)).pp(stem_name(&tok.stem)),
            )?;
            let tokens = tok.stem.tokens(h, w);
            let group = format!("obs_{}", tok.name);
            image_tokenizers.push(ImageTokenizer {
                stem,
                projection: Dense::new(tok.stem.num_features, d, ot.pp(format!("{group}_projection")))?,
                pos_embedding: ot.get((1, cfg.max_horizon, tokens, d), &format!("{group}_pos_embedding"))?,
                tokens,
            });
        }
        let lang = format!("task_{}", cfg.language);
        let t5 = T5Encoder::load(ot.pp(format!("task_tokenizers_{}", cfg.language)).pp("hf_model"))?;
        let d_t5 = t5.config().d_model;
        let text_pos_embedding = ot.get_unchecked(&format!("{lang}_pos_embedding"))?;
        let (one, text_tokens, d_pos) = text_pos_embedding.dims3()?;
        if one != 1 || d_pos != d {
            candle_core::bail!(
                "{lang}_pos_embedding has shape {:?}, expected (1, tokens, {d})",
                text_pos_embedding.dims()
            );
        }
        let readout_pos_embeddings = cfg
            .readouts
            .iter()
            .map(|(name, n)| ot.get((1, cfg.max_horizon, *n, d), &format!("readout_{name}_pos_embedding")))
            .collect::<Result<_>>()?;
        let points = match cfg.points {
            Some(n) => {
                let group = format!("obs_{POINTS_TOKENIZER}");
                let projection = Dense::new(n, d, ot.pp(format!("{group}_projection")))?;
                Some((projection, ot.get((1, cfg.max_horizon, 1, d), &format!("{group}_pos_embedding"))?))
            }
            None => None,
        };
        let tr = ot.pp("BlockTransformer_0").pp("Transformer_0");
        let blocks = (0..cfg.num_layers)
            .map(|i| EncoderBlock::new(cfg, tr.pp(format!("encoderblock_{i}"))))
            .collect::<Result<_>>()?;
        Ok(OctoModel {
            cfg: cfg.clone(),
            image_tokenizers,
            t5,
            text_projection: Dense::new(d_t5, d, ot.pp(format!("{lang}_projection")))?,
            text_pos_embedding,
            readout_pos_embeddings,
            blocks,
            encoder_norm: layer_norm(d, tr.pp("encoder_norm"))?,
            score: ScoreNetwork::new(&cfg.head, d, vb.pp(format!("heads_{}", cfg.head.name)).pp("diffusion_model"))?,
            text_tokens,
            points,
        })
    }

    /// The resolved configuration.
    pub fn config(&self) -> &OctoConfig {
        &self.cfg
    }

    /// Instruction length the language positional embedding covers (16 for Octo 1.5).
    pub fn text_tokens(&self) -> usize {
        self.text_tokens
    }

    /// Rows of the T5 token embedding.
    pub fn t5_vocab(&self) -> usize {
        self.t5.config().vocab_size
    }

    /// Tokens per timestep of image tokenizer `i`.
    pub fn image_tokens(&self, i: usize) -> usize {
        self.image_tokenizers[i].tokens
    }

    /// The T5 encoder: (B, L) ids + mask → (B, L, d_t5).
    pub fn encode_text(&self, input_ids: &Tensor, attention_mask: &Tensor) -> Result<Tensor> {
        self.t5.forward(input_ids, attention_mask)
    }

    /// The token groups of a layout (`present[i]`: camera of image tokenizer i is there).
    pub fn groups(&self, present: &[bool]) -> Vec<Group> {
        let tokens: Vec<Option<usize>> =
            self.image_tokenizers.iter().zip(present).map(|(t, p)| p.then_some(t.tokens)).collect();
        groups(&self.cfg, &tokens, self.text_tokens)
    }

    /// Tokenizers → block transformer → readout embeddings (`OctoTransformer.__call__`).
    pub fn transformer(&self, inp: &OctoInputs) -> Result<TransformerOutput> {
        let (b_sz, window) = inp.timestep_pad_mask.dims2()?;
        let d = self.cfg.token_embedding_size;
        let dev = inp.timestep_pad_mask.device().clone();
        let tsm = inp.timestep_pad_mask.to_dtype(DType::U8)?;

        // Prefix: language tokens (B, n, D), one mask bit per instruction.
        let text = self.text_projection.forward(&inp.text_hidden)?.broadcast_add(&self.text_pos_embedding)?;
        let n_text = text.dim(1)?;
        let text_mask =
            inp.text_mask.to_dtype(DType::U8)?.reshape((b_sz, 1))?.broadcast_as((b_sz, n_text))?.contiguous()?;

        // Timestep groups: (B, W, n, D) tokens and (B, W, n) masks, observation groups in Flax's
        // sorted-name order.
        let mut obs: Vec<(String, Tensor, Tensor)> = Vec::new();
        let mut present = Vec::new();
        for (i, tok) in self.image_tokenizers.iter().enumerate() {
            let Some(pixels) = &inp.images[i] else {
                present.push(false);
                continue;
            };
            present.push(true);
            let feats = tok.stem.forward(pixels)?;
            let feats = feats.reshape((b_sz, window, tok.tokens, ()))?;
            let x = tok.projection.forward(&feats)?.broadcast_add(&tok.pos_embedding.narrow(1, 0, window)?)?;
            let cam = match &inp.image_masks[i] {
                Some(m) => m.to_dtype(DType::U8)?,
                None => Tensor::ones((b_sz, window), DType::U8, &dev)?,
            };
            let m = (tsm.clone() * cam)?.unsqueeze(2)?.broadcast_as((b_sz, window, tok.tokens))?.contiguous()?;
            obs.push((self.cfg.image_tokenizers[i].name.clone(), x, m));
        }
        if let Some((projection, pos)) = &self.points {
            let state = inp.points.as_ref().ok_or_else(|| candle_core::Error::Msg("octo: no point state".into()))?;
            let n = state.dim(1)?;
            // The query describes the current step: earlier steps get a zero state, masked out.
            let earlier = Tensor::zeros((b_sz, window - 1, n), DType::F32, &dev)?;
            let seq = Tensor::cat(&[&earlier, &state.unsqueeze(1)?], 1)?.unsqueeze(2)?;
            let x = projection.forward(&seq)?.broadcast_add(&pos.narrow(1, 0, window)?)?;
            let last: Vec<u8> = (0..window).map(|w| u8::from(w + 1 == window)).collect();
            let last = Tensor::from_vec(last, (1, window), &dev)?.broadcast_as((b_sz, window))?;
            let m = (tsm.clone() * last)?.unsqueeze(2)?.contiguous()?;
            obs.push((POINTS_TOKENIZER.to_string(), x, m));
        }
        obs.sort_by(|a, b| a.0.cmp(&b.0));
        let (mut step_tokens, mut step_masks): (Vec<Tensor>, Vec<Tensor>) =
            obs.into_iter().map(|(_, x, m)| (x, m)).unzip();
        if self.cfg.repeat_task_tokens {
            step_tokens.push(text.unsqueeze(1)?.broadcast_as((b_sz, window, n_text, d))?.contiguous()?);
            step_masks.push(text_mask.unsqueeze(1)?.broadcast_as((b_sz, window, n_text))?.contiguous()?);
        }
        let mut readout_offset = 0;
        let per_step_obs: usize = step_tokens.iter().map(|t| t.dim(2)).collect::<Result<Vec<_>>>()?.iter().sum();
        let mut head_readout = None;
        for ((name, n), pos) in self.cfg.readouts.iter().zip(&self.readout_pos_embeddings) {
            if format!("readout_{name}") == self.cfg.head.readout_key {
                head_readout = Some((per_step_obs + readout_offset, *n));
            }
            readout_offset += n;
            step_tokens.push(pos.narrow(1, 0, window)?.broadcast_as((b_sz, window, *n, d))?.contiguous()?);
            step_masks.push(Tensor::ones((b_sz, window, *n), DType::U8, &dev)?);
        }
        let per_step = per_step_obs + readout_offset;
        let steps = Tensor::cat(&step_tokens, 2)?.reshape((b_sz, window * per_step, d))?;
        let xs = Tensor::cat(&[&text, &steps], 1)?;
        let key_mask =
            Tensor::cat(&[&text_mask, &Tensor::cat(&step_masks, 2)?.reshape((b_sz, window * per_step))?], 1)?;

        let total = n_text + window * per_step;
        let rules = attention_rules(&self.groups(&present), window, self.cfg.use_correct_attention);
        if rules.len() != total * total {
            candle_core::bail!(
                "octo: attention layout has {} tokens, the sequence {total}",
                (rules.len() as f64).sqrt()
            );
        }
        let rules = Tensor::from_vec(rules.into_iter().map(u8::from).collect::<Vec<_>>(), (1, total, total), &dev)?;
        let mask = rules.broadcast_mul(&key_mask.unsqueeze(1)?)?;
        let keep = mask.unsqueeze(1)?.contiguous()?;
        let (start, n) = head_readout.ok_or_else(|| candle_core::Error::Msg("octo: head readout missing".into()))?;
        // The head reads only the readout tokens: the last block computes just their rows.
        let rows: Vec<u32> =
            (0..window).flat_map(|t| (0..n).map(move |j| (n_text + t * per_step + start + j) as u32)).collect();
        let rows = Tensor::from_vec(rows, window * n, &dev)?;
        let mut xs = xs;
        for (i, block) in self.blocks.iter().enumerate() {
            xs = block.forward(&xs, &keep, (i + 1 == self.blocks.len()).then_some(&rows))?;
        }
        if self.blocks.is_empty() {
            xs = xs.index_select(&rows, 1)?;
        }
        let readout = self.encoder_norm.forward(&xs)?.reshape((b_sz, window, n, d))?.mean(2)?;
        Ok(TransformerOutput { readout, attention_mask: mask })
    }

    /// The reverse diffusion of `predict_action` for one timestep's embedding.
    ///
    /// `emb` (B, D); `noise` (B, steps + 1, A) holds x_T and then the draw of every step
    /// (the last is used only by masked dims); `action_mask` (B, A) u8 keeps a dim, zero replaces
    /// it by the training-time noise (`embodiment_action_dim`). Returns (B, A) normalised actions.
    pub fn denoise(&self, emb: &Tensor, noise: &Tensor, action_mask: &Tensor, steps: usize) -> Result<Tensor> {
        let betas = cosine_betas(steps);
        let alphas: Vec<f32> = betas.iter().map(|b| 1.0 - b).collect();
        let mut alpha_hats = Vec::with_capacity(steps);
        let mut acc = 1.0f32;
        for a in &alphas {
            acc *= a;
            alpha_hats.push(acc);
        }
        let keep = action_mask.to_dtype(DType::U8)?;
        let max = self.cfg.head.max_action;
        let mut x = noise.i((.., 0))?.contiguous()?;
        for i in 0..steps {
            if crate::policy::stop_requested() {
                candle_core::bail!("{}", crate::policy::STOPPED);
            }
            let t = steps - 1 - i;
            let eps = self.score.forward(emb, &x, t)?;
            let alpha_1 = 1.0 / alphas[t].sqrt();
            let alpha_2 = (1.0 - alphas[t]) / (1.0 - alpha_hats[t]).sqrt();
            x = ((x - (eps * f64::from(alpha_2))?)? * f64::from(alpha_1))?;
            let z = noise.i((.., i + 1))?.contiguous()?;
            if t > 0 {
                x = (x + (&z * f64::from(betas[t].sqrt()))?)?;
            }
            x = x.clamp(-max, max)?;
            x = keep.where_cond(&x, &(&z * f64::from((1.0 - alpha_hats[t]).sqrt()))?)?;
        }
        Ok(x)
    }

    /// The score network alone (eps prediction), for diagnostics.
    pub fn score(&self, emb: &Tensor, x: &Tensor, t: usize) -> Result<Tensor> {
        self.score.forward(emb, x, t)
    }
}

/// Flax name of the stem submodule (`SmallStem16_0`).
fn stem_name(stem: &StemConfig) -> String {
    format!("SmallStem{}_0", stem.patch_size)
}

/// Converts HWC u8 frames to the stem's NCHW input in [-1, 1] (`normalize_images`: x/127.5 − 1),
/// appending the goal's channels when given. `frames`: N frames of `h*w*3`; `goals`: the goal
/// frame for each of the N (or `None` for 3-channel stems).
pub fn stem_pixels(frames: &[&[u8]], goals: Option<&[&[u8]]>, h: usize, w: usize, dev: &Device) -> Result<Tensor> {
    let c = if goals.is_some() { 6 } else { 3 };
    let plane = h * w;
    let mut out = vec![0f32; frames.len() * c * plane];
    for (n, frame) in frames.iter().enumerate() {
        let base = n * c * plane;
        let mut put = |src: &[u8], c0: usize| {
            for p in 0..plane {
                for k in 0..3 {
                    out[base + (c0 + k) * plane + p] = f32::from(src[p * 3 + k]) / 127.5 - 1.0;
                }
            }
        };
        put(frame, 0);
        if let Some(g) = goals {
            put(g[n], 3);
        }
    }
    Tensor::from_vec(out, (frames.len(), c, h, w), dev)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnmatch_handles_octo_patterns() {
        assert!(fnmatch("task_*", "task_language"));
        assert!(fnmatch("obs_*", "obs_task_language"));
        assert!(!fnmatch("obs_*", "readout_action"));
        assert!(fnmatch("readout_action", "readout_action"));
        assert!(!fnmatch("task_*", "obs_task_language"));
    }

    #[test]
    fn cosine_schedule_matches_jax() {
        // Values printed by JAX 0.4.20 for cosine_beta_schedule(20) (spec_octo.md §7.3).
        let expect = [
            0.007992685,
            0.020075023,
            0.0322538,
            0.044680893,
            0.05752021,
            0.07095736,
            0.08521038,
            0.1005466,
            0.11730355,
            0.13592213,
            0.15699726,
            0.18135917,
            0.21021122,
            0.24537188,
            0.289725,
            0.3481375,
            0.42943406,
            0.5510233,
            0.74847627,
            0.999,
        ];
        for (b, e) in cosine_betas(20).iter().zip(expect) {
            assert!((b - e).abs() < 2e-6, "{b} vs {e}");
        }
    }
}
