//! OpenVLA (Kim et al. 2024, "OpenVLA: An Open-Source Vision-Language-Action Model") and
//! OpenVLA-OFT (Kim, Finn, Liang 2025, "Fine-Tuning Vision-Language-Action Models: Optimizing
//! Speed and Success") on the Prismatic backbone, as the released Hugging Face checkpoints run
//! them (`modeling_prismatic.py` of openvla/openvla and moojink/openvla-oft).
//!
//! Both: fused DINOv2-reg + SigLIP patch features (second-to-last blocks, channel-concatenated),
//! the three-layer GELU projector, Llama-2 with the patches right after BOS, the prompt
//! `In: What action should the robot take to {task}?\nOut:` plus the lone `▁` piece (29871).
//! OpenVLA decodes one action greedily, a token per dimension, through a KV cache, and maps the
//! tokens to the centres of 256 bins. OFT runs one bidirectional pass over several images, a
//! proprio token and zeroed action placeholders, and regresses an action chunk from the hidden
//! states of the placeholders with an MLP-ResNet head. Both un-normalise with
//! `norm_stats[unnorm_key]` (q01/q99, the mask leaves the gripper as predicted).
//!
//! Stage-one (A4A affordance) checkpoints, recognised by the `a4a` block of `config.json`, swap
//! the robot interfaces for point ones (`docs/model-formats.md`): a point-state token after the
//! patches, then OpenVLA greedily decodes `N·H·3` residual tokens with the same bins, and OFT
//! regresses `[H, N·3]` residuals from `H·T` placeholders with its L1 head.
//!
//! dtype ([`LoadOptions::dtype`]): weights are loaded and every network runs in it, as the
//! references' bf16 deploy paths run (`torch_dtype=torch.bfloat16`; OFT also casts its action
//! head and proprio projector to bf16). F32 stays where they keep it: softmax, the RMSNorm and
//! LayerNorm statistics, logits for the argmax, and the un-normalisation (f64 on the host).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{D, DType, Device, Module, Tensor};
use candle_nn::{LayerNorm, LayerNormConfig, VarBuilder};

use crate::nn::linear::{Linear, linear};
use serde::Deserialize;

use crate::affordance::{self, A4aConfig, ResidualStats};
use crate::checkpoint::{self, Weights};
use crate::error::{PolicyError, Result};
use crate::nn::llama::{self, AttentionKind, KvCache, Llama, LlamaConfig, SeqLayout};
use crate::nn::timm_vit::{TimmVit, VitKind};
use crate::policies::LoadOptions;
use crate::policy::{
    ActionChunk, BatchKey, CameraSpec, Event, EventSink, Family, Instruction, MAX_PROMPT_TOKENS, Output, PointQuery,
    Policy, PolicySpec, Prepared, PromptLimit, Request, Stage,
};
use crate::preprocess;

/// The only vision backbone of the released OpenVLA / OFT checkpoints.
const FUSED_BACKBONE_ID: &str = "dinosiglip-vit-so-224px";
/// The prompt around the lower-cased instruction (`PurePromptBuilder`, "openvla" family).
const PROMPT_PREFIX: &str = "In: What action should the robot take to ";
const PROMPT_SUFFIX: &str = "?\nOut:";
/// SentencePiece's lone word-start piece; `predict_action` appends it (Llama-2 id 29871) so that
/// the first action token follows it as in training.
const SPACE_PIECE: &str = "\u{2581}";
/// OFT's STOP token, kept after the placeholders with its real embedding.
const OFT_STOP_TOKEN: u32 = 2;
/// Area of the evaluation-time centre crop (training used `random_resized_crop(scale=0.9)`).
const CENTER_CROP_AREA: f32 = 0.9;
/// OFT adds this to every statistics range when (un)normalising.
const OFT_RANGE_EPS: f64 = 1e-8;
/// LayerNorm epsilon of the OFT heads (PyTorch's default).
const OFT_HEAD_LN_EPS: f64 = 1e-5;
/// Camera of OpenVLA and the third-person camera of OFT.
pub const PRIMARY_CAMERA: &str = "image";
/// The wrist camera of the LIBERO OFT checkpoints.
pub const WRIST_CAMERA: &str = "wrist_image";
/// `ActionEncoding.EEF_POS`, the 7-D layout of every OpenVLA / LIBERO dataset.
const EEF_ACTION_NAMES: [&str; 7] = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"];
/// Per-backbone pixel normalisation when `preprocessor_config.json` is absent (timm data configs
/// of the two towers: ImageNet for DINOv2, 0.5/0.5 for SigLIP).
const DEFAULT_MEANS: [[f32; 3]; 2] = [[0.485, 0.456, 0.406], [0.5, 0.5, 0.5]];
const DEFAULT_STDS: [[f32; 3]; 2] = [[0.229, 0.224, 0.225], [0.5, 0.5, 0.5]];

fn default_n_action_bins() -> usize {
    256
}

fn default_true() -> bool {
    true
}

/// Prismatic's default `llm_max_length`, the prompt tokenizer's `model_max_length`.
fn default_llm_max_length() -> usize {
    2048
}

/// `OpenVLAConfig` (`config.json`) fields this crate reads.
#[derive(Debug, Clone, Deserialize)]
pub struct PrismaticConfig {
    /// Vision backbone; only `dinosiglip-vit-so-224px` is released.
    pub vision_backbone_id: String,
    /// Language backbone, e.g. `llama2-7b-pure`.
    #[serde(default)]
    pub llm_backbone_id: String,
    /// Projector variant; only `no-align+fused-gelu-mlp` is released.
    #[serde(default)]
    pub arch_specifier: String,
    /// Whether the DINOv2 + SigLIP pair is fused.
    #[serde(default = "default_true")]
    pub use_fused_vision_backbone: bool,
    /// Processor resize strategy; the released models use `resize-naive`.
    #[serde(default)]
    pub image_resize_strategy: String,
    /// Network input size (height, width).
    pub image_sizes: Vec<usize>,
    /// Bins of the action tokenizer.
    #[serde(default = "default_n_action_bins")]
    pub n_action_bins: usize,
    /// Rows added to the tokenizer's vocabulary; the action tokens sit below them.
    pub pad_to_multiple_of: usize,
    /// Dataset statistics by dataset name.
    #[serde(default)]
    pub norm_stats: BTreeMap<String, DatasetStats>,
    /// The Llama config, holding only what differs from `LlamaConfig`'s defaults.
    pub text_config: LlamaConfig,
    /// Longest prompt in tokens (the processor's `model_max_length`); longer prompts are refused.
    #[serde(default = "default_llm_max_length")]
    pub llm_max_length: usize,
    /// Our extension: whether to apply the 0.9-area centre crop (default: on for OFT and for
    /// checkpoints whose datasets are all LIBERO ones, i.e. trained with image augmentation).
    #[serde(default)]
    pub center_crop: Option<bool>,
}

/// Statistics of one dataset (`dataset_statistics.json` / `norm_stats` entries).
#[derive(Debug, Clone, Deserialize)]
pub struct DatasetStats {
    /// Action statistics.
    pub action: Stats,
    /// Proprioceptive-state statistics (used by OFT); absent when missing or malformed, since
    /// OpenVLA never reads them and the pretraining mixture's entries vary.
    #[serde(default, deserialize_with = "lenient_stats")]
    pub proprio: Option<Stats>,
}

fn lenient_stats<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Option<Stats>, D::Error> {
    let v = serde_json::Value::deserialize(d)?;
    Ok(serde_json::from_value::<Stats>(v).ok().filter(|s| s.check("proprio").is_ok()))
}

/// Per-dimension statistics; `mask` false leaves a dimension as the model predicts it.
#[derive(Debug, Clone, Deserialize)]
pub struct Stats {
    /// 1st percentile.
    pub q01: Vec<f64>,
    /// 99th percentile.
    pub q99: Vec<f64>,
    /// Minimum (the bounds of ALOHA-style normalisation).
    #[serde(default)]
    pub min: Option<Vec<f64>>,
    /// Maximum.
    #[serde(default)]
    pub max: Option<Vec<f64>>,
    /// Which dimensions are normalised; default all.
    #[serde(default)]
    pub mask: Option<Vec<bool>>,
}

/// Which statistics bound the normalised range.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Bounds {
    /// q01 / q99 (LIBERO, Bridge).
    Q99,
    /// min / max (ALOHA).
    MinMax,
}

impl Stats {
    fn bounds(&self, bounds: Bounds) -> Option<(&[f64], &[f64])> {
        match bounds {
            Bounds::Q99 => Some((&self.q01, &self.q99)),
            Bounds::MinMax => Some((self.min.as_deref()?, self.max.as_deref()?)),
        }
    }

    fn dim(&self) -> usize {
        self.q01.len()
    }

    fn check(&self, what: &str) -> std::result::Result<(), String> {
        let n = self.q01.len();
        let lens = [
            Some(self.q99.len()),
            self.min.as_ref().map(Vec::len),
            self.max.as_ref().map(Vec::len),
            self.mask.as_ref().map(Vec::len),
        ];
        if n == 0 || lens.iter().flatten().any(|&l| l != n) {
            return Err(format!("{what}: q01/q99/min/max/mask lengths differ or are empty"));
        }
        // Bounds that are not finite, or a lower above its upper one, un-normalise to NaN or to
        // a mirrored range.
        let pairs =
            [("q01", "q99", Some(&self.q01), Some(&self.q99)), ("min", "max", self.min.as_ref(), self.max.as_ref())];
        for (lo_name, hi_name, lo, hi) in pairs {
            for (name, values) in [(lo_name, lo), (hi_name, hi)] {
                if let Some((i, v)) = values.into_iter().flatten().enumerate().find(|(_, v)| !v.is_finite()) {
                    return Err(format!("{what}.{name}[{i}] is {v}, not finite"));
                }
            }
            if let (Some(lo), Some(hi)) = (lo, hi)
                && let Some(i) = lo.iter().zip(hi).position(|(l, h)| l > h)
            {
                return Err(format!("{what}.{lo_name}[{i}] = {} is above {what}.{hi_name}[{i}] = {}", lo[i], hi[i]));
            }
        }
        Ok(())
    }

    /// `where(mask, 0.5 (a + 1) (hi - lo + eps) + lo, a)` in f64, as numpy does it.
    fn unnormalize(&self, a: &[f32], bounds: Bounds, eps: f64) -> Vec<f32> {
        let Some((lo, hi)) = self.bounds(bounds) else { return a.to_vec() };
        a.iter()
            .enumerate()
            .map(|(i, &v)| {
                let v = f64::from(v);
                if self.mask.as_ref().is_none_or(|m| m[i]) {
                    (0.5 * (v + 1.0) * (hi[i] - lo[i] + eps) + lo[i]) as f32
                } else {
                    v as f32
                }
            })
            .collect()
    }

    /// OFT's `normalize_proprio`: `clip(where(mask, 2 (s - lo) / (hi - lo + 1e-8) - 1, s), -1, 1)`.
    fn normalize(&self, s: &[f32], bounds: Bounds) -> Vec<f32> {
        let Some((lo, hi)) = self.bounds(bounds) else { return s.to_vec() };
        s.iter()
            .enumerate()
            .map(|(i, &v)| {
                let v = f64::from(v);
                let n = if self.mask.as_ref().is_none_or(|m| m[i]) {
                    2.0 * (v - lo[i]) / (hi[i] - lo[i] + OFT_RANGE_EPS) - 1.0
                } else {
                    v
                };
                n.clamp(-1.0, 1.0) as f32
            })
            .collect()
    }
}

/// The 256-bin action tokenizer: token `vocab - d` for bin index `d` (`np.digitize`), decoded to
/// bin centres.
#[derive(Debug, Clone)]
pub struct ActionTokenizer {
    centers: Vec<f64>,
    vocab_unpadded: i64,
}

impl ActionTokenizer {
    /// `n_bins` uniform bins over [-1, 1]; `vocab_unpadded` = model vocabulary - padding rows.
    pub fn new(n_bins: usize, vocab_unpadded: usize) -> Self {
        // np.linspace(-1, 1, n): start + k * step, with the last edge set to stop exactly.
        let step = 2.0 / (n_bins - 1) as f64;
        let mut edges: Vec<f64> = (0..n_bins).map(|k| k as f64 * step - 1.0).collect();
        if let Some(last) = edges.last_mut() {
            *last = 1.0;
        }
        let centers = edges.windows(2).map(|w| (w[0] + w[1]) / 2.0).collect();
        ActionTokenizer { centers, vocab_unpadded: vocab_unpadded as i64 }
    }

    /// The normalised value of a token; ids outside the action range saturate to the end bins.
    pub fn decode(&self, token: u32) -> f32 {
        let idx = (self.vocab_unpadded - i64::from(token) - 1).clamp(0, self.centers.len() as i64 - 1);
        self.centers[idx as usize] as f32
    }
}

struct Projector {
    fc1: Linear,
    fc2: Linear,
    fc3: Linear,
}

impl Projector {
    fn new(vision_dim: usize, llm_dim: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let hidden = 4 * vision_dim;
        Ok(Projector {
            fc1: linear(vision_dim, hidden, vb.pp("fc1"))?,
            fc2: linear(hidden, llm_dim, vb.pp("fc2"))?,
            fc3: linear(llm_dim, llm_dim, vb.pp("fc3"))?,
        })
    }
}

impl Module for Projector {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let xs = self.fc1.forward(xs)?.gelu_erf()?;
        self.fc3.forward(&self.fc2.forward(&xs)?.gelu_erf()?)
    }
}

/// The network of `model.safetensors`: fused vision backbone, projector and Llama decoder.
pub struct Prismatic {
    featurizer: TimmVit,
    fused_featurizer: TimmVit,
    projector: Projector,
    llm: Llama,
    dtype: DType,
}

impl Prismatic {
    /// Loads the network; `with_lm_head` false skips `lm_head` (OFT).
    pub fn new(cfg: &PrismaticConfig, with_lm_head: bool, vb: VarBuilder) -> candle_core::Result<Self> {
        if cfg.vision_backbone_id != FUSED_BACKBONE_ID || !cfg.use_fused_vision_backbone {
            candle_core::bail!(
                "vision_backbone_id {:?} is not supported (the released models use {FUSED_BACKBONE_ID:?})",
                cfg.vision_backbone_id
            );
        }
        if !cfg.arch_specifier.is_empty() && !cfg.arch_specifier.ends_with("fused-gelu-mlp") {
            candle_core::bail!("arch_specifier {:?} is not supported (fused-gelu-mlp only)", cfg.arch_specifier);
        }
        let vb_v = vb.pp("vision_backbone");
        let featurizer = TimmVit::new(VitKind::Dinov2Reg, vb_v.pp("featurizer"))?;
        let fused_featurizer = TimmVit::new(VitKind::Siglip, vb_v.pp("fused_featurizer"))?;
        if featurizer.dims().num_patches != fused_featurizer.dims().num_patches {
            candle_core::bail!("the two vision towers have different patch grids");
        }
        let llm = Llama::new(&cfg.text_config, with_lm_head, vb.pp("language_model"))?;
        let vision_dim = featurizer.dims().embed_dim + fused_featurizer.dims().embed_dim;
        let projector = Projector::new(vision_dim, llm.dims().hidden_size, vb.pp("projector"))?;
        Ok(Prismatic { featurizer, fused_featurizer, projector, llm, dtype: vb.dtype() })
    }

    /// The dtype of the weights and of the compute.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The decoder.
    pub fn llm(&self) -> &Llama {
        &self.llm
    }

    /// Patches per image.
    pub fn num_patches(&self) -> usize {
        self.featurizer.dims().num_patches
    }

    /// Pixel values `[N, 6, H, W]` (DINO-normalised RGB, then SigLIP-normalised; any float
    /// dtype, cast to the model's like the reference's `.to(dtype)`) -> projected patch
    /// embeddings `[N, num_patches, hidden]`.
    pub fn patches(&self, pixel_values: &Tensor) -> candle_core::Result<Tensor> {
        let pixel_values = pixel_values.to_dtype(self.dtype)?;
        let dino = self.featurizer.forward(&pixel_values.narrow(1, 0, 3)?.contiguous()?)?;
        let siglip = self.fused_featurizer.forward(&pixel_values.narrow(1, 3, 3)?.contiguous()?)?;
        self.projector.forward(&Tensor::cat(&[dino, siglip], D::Minus1)?)
    }
}

struct MlpResNetBlock {
    norm: LayerNorm,
    fc: Linear,
}

/// OFT's `L1RegressionActionHead`: an MLP-ResNet from the concatenated hidden states of one
/// action's placeholders to its values.
pub struct L1RegressionActionHead {
    layer_norm1: LayerNorm,
    fc1: Linear,
    blocks: Vec<MlpResNetBlock>,
    layer_norm2: LayerNorm,
    fc2: Linear,
    action_dim: usize,
    tokens: usize,
}

impl L1RegressionActionHead {
    /// Loads the head from a state dict with the `module.` prefix removed; sizes from shapes
    /// (the input is `tokens` hidden states: `action_dim` of them natively, `tokens_per_step`
    /// for a stage-one residual head).
    pub fn new(llm_dim: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let vb = vb.pp("model");
        let ln = LayerNormConfig { eps: OFT_HEAD_LN_EPS, ..Default::default() };
        let fc2_w = vb.pp("fc2").get_unchecked("weight")?;
        let (action_dim, hidden) = fc2_w.dims2()?;
        let input_dim = vb.pp("layer_norm1").get_unchecked("weight")?.dim(0)?;
        if input_dim == 0 || input_dim % llm_dim != 0 {
            candle_core::bail!("layer_norm1 has {input_dim} inputs, not a multiple of the LLM width {llm_dim}");
        }
        let vb_b = vb.pp("mlp_resnet_blocks");
        let n_blocks = (0..).take_while(|i| vb_b.pp(i).pp("ffn").pp(0).contains_tensor("weight")).count();
        let blocks = (0..n_blocks)
            .map(|i| {
                let vb_f = vb_b.pp(i).pp("ffn");
                Ok(MlpResNetBlock {
                    norm: candle_nn::layer_norm(hidden, ln, vb_f.pp(0))?,
                    fc: linear(hidden, hidden, vb_f.pp(1))?,
                })
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(L1RegressionActionHead {
            layer_norm1: candle_nn::layer_norm(input_dim, ln, vb.pp("layer_norm1"))?,
            fc1: linear(input_dim, hidden, vb.pp("fc1"))?,
            blocks,
            layer_norm2: candle_nn::layer_norm(hidden, ln, vb.pp("layer_norm2"))?,
            fc2: Linear::new(fc2_w, Some(vb.pp("fc2").get(action_dim, "bias")?)),
            action_dim,
            tokens: input_dim / llm_dim,
        })
    }

    /// Values per action.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Hidden states the head reads per action.
    pub fn tokens(&self) -> usize {
        self.tokens
    }
}

impl Module for L1RegressionActionHead {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let mut xs = self.fc1.forward(&self.layer_norm1.forward(xs)?)?.relu()?;
        for b in &self.blocks {
            xs = (&xs + b.fc.forward(&b.norm.forward(&xs)?)?.relu()?)?;
        }
        self.fc2.forward(&self.layer_norm2.forward(&xs)?)
    }
}

/// OFT's `ProprioProjector`: the normalised state to one token.
pub struct ProprioProjector {
    fc1: Linear,
    fc2: Linear,
    proprio_dim: usize,
}

impl ProprioProjector {
    /// Loads the projector (`fc1`, `fc2`); the state size comes from `fc1`.
    pub fn new(llm_dim: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let w1 = vb.pp("fc1").get_unchecked("weight")?;
        let (out, proprio_dim) = w1.dims2()?;
        if out != llm_dim {
            candle_core::bail!("proprio projector fc1.weight is {:?}, expected [{llm_dim}, P]", w1.dims());
        }
        Ok(ProprioProjector {
            fc1: Linear::new(w1, Some(vb.pp("fc1").get(llm_dim, "bias")?)),
            fc2: linear(llm_dim, llm_dim, vb.pp("fc2"))?,
            proprio_dim,
        })
    }

    /// State values it takes.
    pub fn proprio_dim(&self) -> usize {
        self.proprio_dim
    }

    /// The projector with every parameter rounded to BF16 (and kept in its dtype). OFT's
    /// `get_proprio_projector` moves the module to BF16 before `load_state_dict`, so the released
    /// FP32 `.pt` tensors only ever act BF16-rounded (spec_openvla item 10).
    pub fn rounded_to_bf16(self) -> candle_core::Result<Self> {
        let round = |t: &Tensor| t.to_dtype(DType::BF16)?.to_dtype(t.dtype());
        let linear = |l: &Linear| -> candle_core::Result<Linear> {
            Ok(Linear::new(round(&l.weight()?)?, l.bias().map(round).transpose()?))
        };
        Ok(ProprioProjector { fc1: linear(&self.fc1)?, fc2: linear(&self.fc2)?, proprio_dim: self.proprio_dim })
    }
}

impl Module for ProprioProjector {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(xs)?.gelu_erf()?)
    }
}

/// The constants OFT chooses by robot platform (`prismatic/vla/constants.py`), recognised here by
/// the head's action and state sizes since the checkpoint records neither.
struct OftPlatform {
    chunk: usize,
    bounds: Bounds,
    cameras: &'static [&'static str],
}

fn oft_platform(action_dim: usize, proprio_dim: usize) -> Option<OftPlatform> {
    match (action_dim, proprio_dim) {
        (7, 8) => Some(OftPlatform { chunk: 8, bounds: Bounds::Q99, cameras: &[PRIMARY_CAMERA, WRIST_CAMERA] }),
        (14, 14) => Some(OftPlatform {
            chunk: 25,
            bounds: Bounds::MinMax,
            cameras: &[PRIMARY_CAMERA, "left_wrist_image", "right_wrist_image"],
        }),
        _ => None,
    }
}

struct Oft {
    action_head: L1RegressionActionHead,
    proprio_projector: ProprioProjector,
    chunk: usize,
    bounds: Bounds,
}

/// The point interfaces of a stage-one checkpoint.
struct StageOne {
    a4a: A4aConfig,
    /// `ProprioProjector`-shaped: the point state `[N·(3C+1)]` to one token.
    point_projector: ProprioProjector,
    /// OFT: the L1 head over `tokens_per_step` placeholders per step. OpenVLA decodes tokens.
    residual_head: Option<L1RegressionActionHead>,
}

/// A loaded OpenVLA or OpenVLA-OFT checkpoint.
pub struct OpenVla {
    spec: PolicySpec,
    net: Prismatic,
    oft: Option<Oft>,
    stage_one: Option<StageOne>,
    tokenizer: tokenizers::Tokenizer,
    space_token: u32,
    stats: BTreeMap<String, DatasetStats>,
    action_tokenizer: ActionTokenizer,
    means: [[f32; 3]; 2],
    stds: [[f32; 3]; 2],
    image_size: usize,
    center_crop: bool,
    /// `llm_max_length`: bounds the prompt, hence the T × T attention of a request.
    max_prompt_tokens: usize,
    device: Device,
}

/// One request after [`Policy::prepare`].
struct Job {
    /// `[cameras, 6, S, S]` normalised pixels.
    pixels: Vec<f32>,
    /// BOS + prompt + `▁`.
    ids: Vec<u32>,
    unnorm_key: String,
    /// Normalised state (OFT).
    proprio: Option<Vec<f32>>,
    /// Stage one: the query and its point state.
    points: Option<(PointQuery, Vec<f32>)>,
}

#[derive(Deserialize)]
struct PreprocessorConfig {
    #[serde(default)]
    means: Option<Vec<Vec<f32>>>,
    #[serde(default)]
    stds: Option<Vec<Vec<f32>>>,
    #[serde(default)]
    image_resize_strategy: Option<String>,
}

fn three(v: &[f32], path: &Path, what: &str) -> Result<[f32; 3]> {
    v.try_into().map_err(|_| PolicyError::checkpoint(path, format!("{what}: expected 3 values, found {}", v.len())))
}

fn find_files(dir: &Path, prefix: &str, suffix: &str) -> Result<Vec<PathBuf>> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| PolicyError::checkpoint(dir, e.to_string()))?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with(prefix) && n.ends_with(suffix))
        })
        .collect();
    found.sort();
    Ok(found)
}

/// The one `{prefix}*_checkpoint.pt` (as released) or `.safetensors` (converted) file of `dir`.
fn one_file(dir: &Path, prefix: &str) -> Result<PathBuf> {
    let mut found = find_files(dir, prefix, "_checkpoint.pt")?;
    found.extend(find_files(dir, prefix, "_checkpoint.safetensors")?);
    match found.as_slice() {
        [one] => Ok(one.clone()),
        [] => Err(PolicyError::checkpoint(dir, format!("no {prefix}*_checkpoint.pt (or .safetensors)"))),
        many => Err(PolicyError::checkpoint(
            dir,
            format!("several {prefix}*_checkpoint files ({}); keep the one to serve", many.len()),
        )),
    }
}

/// The point interfaces of a stage-one directory: the point projector (OpenVLA: in the model
/// safetensors; OFT: its own file) and, for OFT, the residual head.
fn load_point_interfaces(
    dir: &Path,
    a4a: &A4aConfig,
    oft: bool,
    hidden: usize,
    weights: &std::sync::Arc<Weights>,
    model_file: &Path,
    opts: &LoadOptions,
) -> Result<StageOne> {
    let (dtype, device) = (opts.dtype, &opts.device);
    let config_path = dir.join("config.json");
    let block_err = |reason: String| PolicyError::checkpoint(&config_path, format!("`a4a` block: {reason}"));
    let (point_projector, residual_head, origin) = if oft {
        for prefix in ["action_head--", "proprio_projector--"] {
            if let Some(f) = find_files(dir, prefix, "")?.first() {
                return Err(PolicyError::checkpoint(f, "a stage-one checkpoint must not contain stage-two heads"));
            }
        }
        let tokens =
            a4a.tokens_per_step.ok_or_else(|| block_err("tokens_per_step is required for OpenVLA-OFT".into()))?;
        let pp_path = one_file(dir, "point_projector--")?;
        let point_projector =
            ProprioProjector::new(hidden, read_head(&pp_path)?.var_builder(dtype, device)).map_err(at(dir))?;
        let head_path = one_file(dir, "residual_head--")?;
        let head =
            L1RegressionActionHead::new(hidden, read_head(&head_path)?.var_builder(dtype, device)).map_err(at(dir))?;
        if head.action_dim() != a4a.residual_dim() || head.tokens() != tokens {
            return Err(PolicyError::checkpoint(
                &head_path,
                format!(
                    "residual head maps {} tokens to {} values, the `a4a` block needs {tokens} to {} (N·3)",
                    head.tokens(),
                    head.action_dim(),
                    a4a.residual_dim()
                ),
            ));
        }
        (point_projector, Some(head), pp_path)
    } else {
        if let Some(f) = find_files(dir, "point_projector--", "")?.first() {
            return Err(PolicyError::checkpoint(f, "an OpenVLA-OFT stage-one component, but no residual_head--* file"));
        }
        if !matches!(a4a.residual_stats, ResidualStats::Bounds { .. }) {
            return Err(block_err(
                "OpenVLA decodes residual tokens over [-1, 1]: residual_stats must be bounds".into(),
            ));
        }
        if a4a.tokens_per_step.is_some() {
            return Err(block_err("tokens_per_step is for OpenVLA-OFT only".into()));
        }
        let vb = weights.var_builder(dtype, device).pp("point_projector");
        (ProprioProjector::new(hidden, vb).map_err(at(dir))?, None, model_file.to_path_buf())
    };
    if point_projector.proprio_dim() != a4a.point_state_len() {
        return Err(PolicyError::checkpoint(
            &origin,
            format!(
                "point projector takes {} values, the `a4a` block gives N·(3C+1) = {}",
                point_projector.proprio_dim(),
                a4a.point_state_len()
            ),
        ));
    }
    Ok(StageOne { a4a: a4a.clone(), point_projector, residual_head })
}

/// The tensors of a head file: a PyTorch `.pt` state dict (zip pickle, DDP `module.` prefix
/// removed) or a safetensors file without the prefix.
fn read_head(path: &Path) -> Result<std::sync::Arc<Weights>> {
    if path.extension().is_some_and(|e| e == "safetensors") {
        return Weights::open(&[path.to_path_buf()]);
    }
    let tensors = crate::pt::read_state_dict(path)?;
    let map: HashMap<String, Tensor> =
        tensors.into_iter().map(|(k, t)| (k.strip_prefix("module.").map(str::to_string).unwrap_or(k), t)).collect();
    Ok(Weights::from_tensors(path, map))
}

/// Turns a candle error raised while building a network into a checkpoint error naming the
/// model directory (errors from [`Weights`] name the file, the key and the shapes).
fn at(path: &Path) -> impl Fn(candle_core::Error) -> PolicyError + '_ {
    move |e| PolicyError::checkpoint(path, e.to_string())
}

/// Logs the load time and the process's resident and peak resident memory after a load.
fn log_loaded(dir: &Path, dtype: DType, started: std::time::Instant) {
    let (rss, peak) = checkpoint::memory_usage().unwrap_or_default();
    tracing::info!(
        dir = %dir.display(),
        dtype = dtype.as_str(),
        secs = started.elapsed().as_secs_f64(),
        rss_bytes = rss,
        peak_rss_bytes = peak,
        "OpenVLA weights loaded"
    );
}

/// Loads an OpenVLA (`oft` false) or OpenVLA-OFT (`oft` true) checkpoint directory.
pub fn load(dir: &Path, opts: &LoadOptions, oft: bool) -> Result<OpenVla> {
    for (prefix, what) in [
        (
            "vision_backbone--",
            "a FiLM checkpoint (use_film, OFT+): FiLM-conditioned vision backbones are not supported",
        ),
        ("noisy_action_projector--", "a diffusion-head OFT checkpoint: only the L1 regression head is supported"),
    ] {
        if let Some(f) = find_files(dir, prefix, ".pt")?.first() {
            return Err(PolicyError::checkpoint(f, format!("{what}; serve an L1-regression checkpoint without FiLM")));
        }
    }
    let config_path = dir.join("config.json");
    let mut cfg: PrismaticConfig = checkpoint::read_json(&config_path)?;
    let a4a = A4aConfig::read(&config_path)?;
    // Like `get_vla` / `_load_dataset_stats`: a local dataset_statistics.json replaces norm_stats.
    let stats_path = dir.join("dataset_statistics.json");
    if stats_path.is_file() {
        cfg.norm_stats = checkpoint::read_json(&stats_path)?;
    }
    let stats_origin = if stats_path.is_file() { stats_path.clone() } else { config_path.clone() };
    // A stage-one OpenVLA uses no dataset statistics (they describe the stage-two robot).
    if cfg.norm_stats.is_empty() && (a4a.is_none() || oft) {
        return Err(PolicyError::checkpoint(&stats_origin, "no dataset statistics (norm_stats)"));
    }
    for (name, st) in &cfg.norm_stats {
        st.action.check(&format!("{name}.action")).map_err(|r| PolicyError::checkpoint(&stats_origin, r))?;
    }
    if !cfg.image_resize_strategy.is_empty() && cfg.image_resize_strategy != "resize-naive" {
        return Err(PolicyError::checkpoint(
            &config_path,
            format!("image_resize_strategy {:?} is not supported (resize-naive only)", cfg.image_resize_strategy),
        ));
    }
    checkpoint::check_range(&config_path, "llm_max_length", cfg.llm_max_length, 1..=MAX_PROMPT_TOKENS)?;
    let image_size = match cfg.image_sizes.as_slice() {
        [h, w] if h == w => *h,
        other => return Err(PolicyError::checkpoint(&config_path, format!("image_sizes {other:?}: expected [S, S]"))),
    };

    let (mut means, mut stds) = (DEFAULT_MEANS, DEFAULT_STDS);
    let pre_path = dir.join("preprocessor_config.json");
    if pre_path.is_file() {
        let pre: PreprocessorConfig = checkpoint::read_json(&pre_path)?;
        if let Some(s) = pre.image_resize_strategy.filter(|s| s != "resize-naive") {
            return Err(PolicyError::checkpoint(&pre_path, format!("image_resize_strategy {s:?} is not supported")));
        }
        for (src, dst, what) in [(pre.means, &mut means, "means"), (pre.stds, &mut stds, "stds")] {
            if let Some(v) = src {
                if v.len() != 2 {
                    return Err(PolicyError::checkpoint(&pre_path, format!("{what}: expected one entry per backbone")));
                }
                *dst = [three(&v[0], &pre_path, what)?, three(&v[1], &pre_path, what)?];
            }
        }
    }

    let tokenizer_path = opts.tokenizer.clone().unwrap_or_else(|| dir.join("tokenizer.json"));
    let mut tokenizer = checkpoint::read_tokenizer(&tokenizer_path)?;
    // `PrismaticProcessor` tokenizes with `padding=False, truncation=None`, which switches off
    // whatever padding and truncation the file was saved with.
    tokenizer.with_padding(None);
    tokenizer
        .with_truncation(None)
        .map_err(|e| PolicyError::checkpoint(&tokenizer_path, format!("not a usable tokenizer: {e}")))?;
    let space_token = tokenizer.token_to_id(SPACE_PIECE).ok_or_else(|| {
        PolicyError::checkpoint(&tokenizer_path, format!("no {SPACE_PIECE:?} piece in the vocabulary"))
    })?;

    let device = opts.device.clone();
    let dtype = opts.dtype;
    if !matches!(dtype, DType::F32 | DType::BF16 | DType::F16) {
        return Err(PolicyError::checkpoint(
            dir,
            format!("dtype {} is not supported (f32, bf16, f16)", dtype.as_str()),
        ));
    }
    let started = std::time::Instant::now();
    let files = checkpoint::safetensors_files(dir, "model")?;
    let weights = Weights::open(&files)?;
    let net = Prismatic::new(&cfg, !oft, weights.var_builder(dtype, &device)).map_err(at(dir))?;
    let vocab = net.llm().dims().vocab_size;
    if cfg.pad_to_multiple_of >= vocab || cfg.n_action_bins < 2 || cfg.n_action_bins > vocab - cfg.pad_to_multiple_of {
        return Err(PolicyError::checkpoint(
            &config_path,
            format!(
                "pad_to_multiple_of {} / n_action_bins {} do not fit a vocabulary of {vocab}",
                cfg.pad_to_multiple_of, cfg.n_action_bins
            ),
        ));
    }
    let action_tokenizer = ActionTokenizer::new(cfg.n_action_bins, vocab - cfg.pad_to_multiple_of);

    let hidden = net.llm().dims().hidden_size;
    if let Some(a4a) = a4a {
        let stage_one = load_point_interfaces(dir, &a4a, oft, hidden, &weights, &files[0], opts)?;
        let cameras = if oft {
            // OFT records its platform nowhere but in the sizes of the robot's statistics.
            let platform = cfg
                .norm_stats
                .values()
                .map(|st| oft_platform(st.action.dim(), st.proprio.as_ref().map_or(0, Stats::dim)))
                .next()
                .flatten()
                .ok_or_else(|| {
                    PolicyError::checkpoint(
                        &stats_origin,
                        "no known OFT platform matches the action/proprio statistics (they give the cameras)",
                    )
                })?;
            platform.cameras.to_vec()
        } else {
            vec![PRIMARY_CAMERA]
        };
        let center_crop = cfg.center_crop.unwrap_or_else(|| {
            oft || (!cfg.norm_stats.is_empty() && cfg.norm_stats.keys().all(|k| k.contains("libero")))
        });
        let spec = PolicySpec {
            family: if oft { Family::OpenVlaOft } else { Family::OpenVla },
            stage: Stage::Affordance,
            cameras: cameras
                .iter()
                .map(|c| CameraSpec { name: c.to_string(), height: image_size, width: image_size, required: true })
                .collect(),
            state_dim: None,
            action_dim: 0,
            action_names: Vec::new(),
            chunk_size: 0,
            history_frames: 0,
            num_steps: None,
            noise_shape: None,
            affordance: Some(a4a.spec()),
            needs_instruction: true,
            normalized: true,
            unnorm_keys: Vec::new(),
            default_unnorm_key: None,
            dtype: dtype.as_str().into(),
        };
        log_loaded(dir, dtype, started);
        return Ok(OpenVla {
            spec,
            net,
            oft: None,
            stage_one: Some(stage_one),
            tokenizer,
            space_token,
            stats: cfg.norm_stats,
            action_tokenizer,
            means,
            stds,
            image_size,
            center_crop,
            max_prompt_tokens: cfg.llm_max_length,
            device,
        });
    }
    let oft = if oft {
        let head_path = one_file(dir, "action_head--")?;
        let head =
            L1RegressionActionHead::new(hidden, read_head(&head_path)?.var_builder(dtype, &device)).map_err(at(dir))?;
        let proprio_path = one_file(dir, "proprio_projector--")?;
        // The reference casts the projector to BF16 before loading its F32 state dict, so its
        // weights are BF16-rounded whatever the model dtype (idempotent when that is BF16).
        let proprio = ProprioProjector::new(hidden, read_head(&proprio_path)?.var_builder(dtype, &device))
            .and_then(ProprioProjector::rounded_to_bf16)
            .map_err(at(dir))?;
        if head.tokens() != head.action_dim() {
            return Err(PolicyError::checkpoint(
                &head_path,
                format!("action head reads {} tokens per action of {} values", head.tokens(), head.action_dim()),
            ));
        }
        Some((head, proprio, head_path))
    } else {
        None
    };

    let mut unnorm_keys: Vec<String> = cfg.norm_stats.keys().cloned().collect();
    unnorm_keys.sort();
    let default_unnorm_key = match &opts.unnorm_key {
        Some(k) if cfg.norm_stats.contains_key(k) => Some(k.clone()),
        Some(k) => {
            return Err(PolicyError::checkpoint(&stats_origin, format!("unnorm key {k:?} not in {unnorm_keys:?}")));
        }
        None if unnorm_keys.len() == 1 => Some(unnorm_keys[0].clone()),
        None => None,
    };
    let reference_key = default_unnorm_key.clone().unwrap_or_else(|| unnorm_keys[0].clone());
    let action_dim = cfg.norm_stats[&reference_key].action.dim();
    let action_names = if action_dim == EEF_ACTION_NAMES.len() {
        EEF_ACTION_NAMES.iter().map(|s| s.to_string()).collect()
    } else {
        Vec::new()
    };
    let camera = |name: &str| CameraSpec { name: name.into(), height: image_size, width: image_size, required: true };

    let (family, cameras, state_dim, chunk_size, oft) = match oft {
        None => (Family::OpenVla, vec![camera(PRIMARY_CAMERA)], None, 1, None),
        Some((head, proprio, head_path)) => {
            let (a, p) = (head.action_dim(), proprio.proprio_dim());
            let platform = oft_platform(a, p).ok_or_else(|| {
                PolicyError::checkpoint(&head_path, format!("no known OFT platform has {a}-D actions and {p}-D state"))
            })?;
            for (name, st) in &cfg.norm_stats {
                let ok_action = st.action.dim() == a && st.action.bounds(platform.bounds).is_some();
                let ok_proprio =
                    st.proprio.as_ref().is_some_and(|s| s.dim() == p && s.bounds(platform.bounds).is_some());
                if !ok_action || !ok_proprio {
                    return Err(PolicyError::checkpoint(
                        &stats_origin,
                        format!(
                            "{name}: statistics do not cover {a}-D actions and {p}-D proprio with the platform's bounds"
                        ),
                    ));
                }
            }
            let cameras = platform.cameras.iter().map(|c| camera(c)).collect();
            let oft =
                Oft { action_head: head, proprio_projector: proprio, chunk: platform.chunk, bounds: platform.bounds };
            (Family::OpenVlaOft, cameras, Some(p), platform.chunk, Some(oft))
        }
    };
    let center_crop = cfg.center_crop.unwrap_or_else(|| {
        // Image-augmented training (all LIBERO fine-tunes, every OFT release) needs the crop at
        // inference; the OXE-pretrained base model must not get it.
        oft.is_some() || cfg.norm_stats.keys().all(|k| k.contains("libero"))
    });
    let spec = PolicySpec {
        family,
        stage: Stage::Action,
        cameras,
        state_dim,
        action_dim,
        action_names,
        chunk_size,
        history_frames: 0,
        num_steps: None,
        noise_shape: None,
        affordance: None,
        needs_instruction: true,
        normalized: true,
        unnorm_keys,
        default_unnorm_key,
        dtype: dtype.as_str().into(),
    };
    log_loaded(dir, dtype, started);
    Ok(OpenVla {
        spec,
        net,
        oft,
        stage_one: None,
        tokenizer,
        space_token,
        stats: cfg.norm_stats,
        action_tokenizer,
        means,
        stds,
        image_size,
        center_crop,
        max_prompt_tokens: cfg.llm_max_length,
        device,
    })
}

impl OpenVla {
    /// The network.
    pub fn net(&self) -> &Prismatic {
        &self.net
    }

    /// One camera image as the network's pixel values `[1, 6, S, S]`.
    pub fn image_pixels(&self, img: &crate::policy::Image) -> Result<Tensor> {
        img.check("image")?;
        let s = self.image_size;
        let mut v = Vec::with_capacity(6 * s * s);
        self.pixel_values(img, &mut v);
        Ok(Tensor::from_vec(v, (1, 6, s, s), &self.device)?)
    }

    /// OFT's proprio projector (`None` for OpenVLA and stage one).
    pub fn proprio_projector(&self) -> Option<&ProprioProjector> {
        self.oft.as_ref().map(|o| &o.proprio_projector)
    }

    /// Whether images get the 0.9-area centre crop.
    pub fn center_crop(&self) -> bool {
        self.center_crop
    }

    /// The prompt ids of an instruction: BOS + prompt, always ending in `▁`; prompts longer
    /// than `llm_max_length` tokens are refused.
    pub fn prompt_ids(&self, instruction: &Instruction) -> Result<Vec<u32>> {
        let field = "observation.instruction";
        let max = self.max_prompt_tokens;
        let too_long = |n: usize| {
            PolicyError::invalid(
                field,
                format!("{n} prompt tokens exceeds the model's limit of {max} (llm_max_length)"),
            )
        };
        if let Instruction::Tokens { ids, .. } = instruction
            && ids.len() > max
        {
            return Err(too_long(ids.len()));
        }
        let mut ids: Vec<u32> = match instruction {
            Instruction::Text(text) => {
                let prompt = format!("{PROMPT_PREFIX}{}{PROMPT_SUFFIX}", text.to_lowercase());
                crate::checkpoint::encode(&self.tokenizer, &prompt, true)?.get_ids().to_vec()
            }
            Instruction::Tokens { ids, mask } => {
                let vocab = self.net.llm().dims().vocab_size;
                let mut out = Vec::with_capacity(ids.len());
                for (i, (&id, _)) in ids.iter().zip(mask).enumerate().filter(|(_, (_, m))| **m) {
                    match u32::try_from(id) {
                        Ok(id) if (id as usize) < vocab => out.push(id),
                        _ => {
                            return Err(PolicyError::invalid(
                                format!("{field}.tokens[{i}]"),
                                format!("{id} is outside the vocabulary of {vocab}"),
                            ));
                        }
                    }
                }
                out
            }
            Instruction::None => return Err(PolicyError::invalid(field, "the model needs an instruction")),
        };
        if ids.is_empty() {
            return Err(PolicyError::invalid(field, "the prompt has no tokens"));
        }
        if ids.last() != Some(&self.space_token) {
            ids.push(self.space_token);
        }
        if ids.len() > max {
            return Err(too_long(ids.len()));
        }
        Ok(ids)
    }

    /// One camera image -> `[6, S, S]` (DINO-normalised RGB, then SigLIP-normalised), CHW.
    fn pixel_values(&self, img: &crate::policy::Image, out: &mut Vec<f32>) {
        let s = self.image_size;
        let rgb = preprocess::rgb8(img);
        let rgb = if self.center_crop {
            preprocess::center_crop_tf(&rgb, img.height, img.width, CENTER_CROP_AREA, s)
        } else {
            preprocess::resize_bicubic_pil(&rgb, img.height, img.width, s, s)
        };
        for (mean, std) in self.means.iter().zip(&self.stds) {
            for c in 0..3 {
                out.extend(rgb.iter().skip(c).step_by(3).map(|&v| (f32::from(v) / 255.0 - mean[c]) / std[c]));
            }
        }
    }

    fn job_stats(&self, key: &str) -> Result<&DatasetStats> {
        self.stats.get(key).ok_or_else(|| PolicyError::Internal(format!("unnorm key {key:?} vanished")))
    }

    /// The multimodal sequences of a batch, left-padded to one length: `[B, S, H]` and the padding.
    fn sequences(
        &self,
        jobs: &[&Job],
        vision: &Tensor,
        placeholders: Option<usize>,
    ) -> Result<(Tensor, Vec<usize>, Vec<usize>)> {
        let llm = self.net.llm();
        let hidden = llm.dims().hidden_size;
        let mut seqs = Vec::with_capacity(jobs.len());
        for (i, job) in jobs.iter().enumerate() {
            let ids = Tensor::new(job.ids.as_slice(), &self.device)?.unsqueeze(0)?;
            let text = llm.embed(&ids)?.squeeze(0)?;
            let mut parts = vec![text.narrow(0, 0, 1)?, vision.get(i)?];
            parts.push(text.narrow(0, 1, job.ids.len() - 1)?);
            if let Some(n_actions) = placeholders {
                // The action placeholders: their embeddings are zeroed, so their ids never matter.
                parts.push(Tensor::zeros((n_actions, hidden), vision.dtype(), &self.device)?);
                let stop = Tensor::new(&[OFT_STOP_TOKEN], &self.device)?.unsqueeze(0)?;
                parts.push(llm.embed(&stop)?.squeeze(0)?);
            }
            seqs.push(Tensor::cat(&parts, 0)?);
        }
        let lens: Vec<usize> = seqs.iter().map(|s| s.dim(0)).collect::<candle_core::Result<_>>()?;
        let max = lens.iter().copied().max().unwrap_or(0);
        let pad: Vec<usize> = lens.iter().map(|l| max - l).collect();
        let padded = seqs
            .into_iter()
            .zip(&pad)
            .map(|(s, &p)| {
                if p == 0 { Ok(s) } else { Tensor::cat(&[Tensor::zeros((p, hidden), s.dtype(), &self.device)?, s], 0) }
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok((Tensor::stack(&padded, 0)?, pad, lens))
    }

    /// Greedy decoding of `n` tokens after the left-padded sequences `xs`, through the KV cache;
    /// `step(i, ids)` sees the `i`-th token of every sequence as soon as it exists.
    fn greedy(
        &self,
        xs: &Tensor,
        pad: Vec<usize>,
        n: usize,
        mut step: impl FnMut(usize, &[u32]) -> Result<()>,
    ) -> Result<()> {
        let llm = self.net.llm();
        let (_, seq_len, _) = xs.dims3()?;
        let mut cache = KvCache::new(llm.dims().num_layers, seq_len + n);
        let mut layout = SeqLayout { pad_left: pad, offset: 0, kind: AttentionKind::Causal };
        let mut hidden = llm.forward(xs, &layout, Some(&mut cache))?;
        for i in 0..n {
            crate::policy::check_stop()?;
            let logits = llm.logits(&llama::last_position(&hidden)?)?;
            let next = llama::argmax_rows(&logits)?;
            step(i, &next)?;
            if i + 1 < n {
                layout.offset = cache.len();
                let ids = Tensor::new(next.as_slice(), &self.device)?.unsqueeze(1)?;
                hidden = llm.forward(&llm.embed(&ids)?, &layout, Some(&mut cache))?;
            }
        }
        Ok(())
    }

    fn forward_openvla(&self, jobs: &[&Job], vision: &Tensor, events: &mut dyn EventSink) -> Result<Vec<Output>> {
        let (xs, pad, _) = self.sequences(jobs, vision, None)?;
        let b_sz = jobs.len();
        let n_dims = self.job_stats(&jobs[0].unnorm_key)?.action.dim();
        let mut tokens: Vec<Vec<u32>> = vec![Vec::with_capacity(n_dims); b_sz];
        let mut normalized: Vec<Vec<f32>> = vec![Vec::with_capacity(n_dims); b_sz];
        self.greedy(&xs, pad, n_dims, |dim, next| {
            for (item, &tok) in next.iter().enumerate() {
                let a = self.action_tokenizer.decode(tok);
                tokens[item].push(tok);
                normalized[item].push(a);
                let st = &self.job_stats(&jobs[item].unnorm_key)?.action;
                let value = st.unnormalize(&normalized[item], Bounds::Q99, 0.0)[dim];
                events.emit(Event::Token { item, step: 0, dim, token: i64::from(tok), value });
            }
            Ok(())
        })?;
        let mut outputs = Vec::with_capacity(b_sz);
        for (item, job) in jobs.iter().enumerate() {
            let values = self.job_stats(&job.unnorm_key)?.action.unnormalize(&normalized[item], Bounds::Q99, 0.0);
            let toks: Vec<i64> = tokens[item].iter().map(|&t| i64::from(t)).collect();
            events.emit(Event::Step { item, index: 0, action: values.clone(), tokens: Some(toks.clone()) });
            outputs.push(Output::Actions(ActionChunk { steps: 1, dim: n_dims, values, tokens: Some(toks) }));
        }
        Ok(outputs)
    }

    fn forward_oft(
        &self,
        oft: &Oft,
        jobs: &[&Job],
        vision: &Tensor,
        events: &mut dyn EventSink,
    ) -> Result<Vec<Output>> {
        let llm = self.net.llm();
        let hidden_size = llm.dims().hidden_size;
        let b_sz = jobs.len();
        let proprio: Vec<f32> = jobs.iter().flat_map(|j| j.proprio.iter().flatten().copied()).collect();
        let p_dim = oft.proprio_projector.proprio_dim();
        if proprio.len() != b_sz * p_dim {
            return Err(PolicyError::Internal("a prepared OFT job has no state".into()));
        }
        let proprio = Tensor::from_vec(proprio, (b_sz, p_dim), &self.device)?.to_dtype(vision.dtype())?;
        let ptok = oft.proprio_projector.forward(&proprio)?;
        let vision = Tensor::cat(&[vision.clone(), ptok.unsqueeze(1)?], 1)?;
        let num_patches = vision.dim(1)?;
        let (xs, pad, _) = self.sequences(jobs, &vision, Some(oft.chunk * oft.action_head.action_dim()))?;
        let layout = SeqLayout { pad_left: pad.clone(), offset: 0, kind: AttentionKind::Bidirectional };
        let hidden = llm.forward(&xs, &layout, None)?;
        let a_dim = oft.action_head.action_dim();
        let n_actions = oft.chunk * a_dim;
        let slices = jobs
            .iter()
            .enumerate()
            .map(|(i, job)| {
                // From the `▁` slot on: the state before each placeholder predicts it (shift by one).
                let start = pad[i] + num_patches + job.ids.len() - 1;
                hidden.get(i)?.narrow(0, start, n_actions)
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let actions_hidden = Tensor::stack(&slices, 0)?.reshape((b_sz, oft.chunk, a_dim * hidden_size))?;
        let normalized: Vec<Vec<Vec<f32>>> =
            oft.action_head.forward(&actions_hidden)?.to_dtype(DType::F32)?.to_vec3()?;
        let mut outputs = Vec::with_capacity(b_sz);
        for (item, (job, chunk)) in jobs.iter().zip(normalized).enumerate() {
            let st = &self.job_stats(&job.unnorm_key)?.action;
            let mut values = Vec::with_capacity(n_actions);
            for (index, a) in chunk.iter().enumerate() {
                let action = st.unnormalize(a, oft.bounds, OFT_RANGE_EPS);
                values.extend_from_slice(&action);
                events.emit(Event::Step { item, index, action, tokens: None });
            }
            outputs.push(Output::Actions(ActionChunk { steps: oft.chunk, dim: a_dim, values, tokens: None }));
        }
        Ok(outputs)
    }
}

impl OpenVla {
    /// Stage one: the point-state token after the patches, then OpenVLA's greedy residual tokens
    /// (step-major, `h·N·3` of them for the requested horizon `h`) or OFT's single bidirectional
    /// pass over `H·T` placeholders and the residual head. Token models emit a
    /// [`Event::Token`] per residual (`step` = predicted step, `dim` = `n·3 + k`, `value` in metres).
    fn forward_affordance(
        &self,
        s1: &StageOne,
        jobs: &[&Job],
        vision: &Tensor,
        events: &mut dyn EventSink,
    ) -> Result<Vec<Output>> {
        let llm = self.net.llm();
        let b_sz = jobs.len();
        let points: Vec<&(PointQuery, Vec<f32>)> = jobs
            .iter()
            .map(|j| j.points.as_ref().ok_or_else(|| PolicyError::Internal("a prepared job has no points".into())))
            .collect::<Result<_>>()?;
        let dim = s1.point_projector.proprio_dim();
        let states: Vec<f32> = points.iter().flat_map(|(_, s)| s.iter().copied()).collect();
        let states = Tensor::from_vec(states, (b_sz, dim), &self.device)?.to_dtype(vision.dtype())?;
        let ptok = s1.point_projector.forward(&states)?;
        let vision = Tensor::cat(&[vision.clone(), ptok.unsqueeze(1)?], 1)?;
        let stride = s1.a4a.residual_dim();
        let stats = &s1.a4a.residual_stats;
        let residuals: Vec<Vec<f32>> = match &s1.residual_head {
            Some(head) => {
                let (horizon, tokens, hidden_size) = (s1.a4a.horizon, head.tokens(), llm.dims().hidden_size);
                let n_ph = horizon * tokens;
                let num_patches = vision.dim(1)?;
                let (xs, pad, _) = self.sequences(jobs, &vision, Some(n_ph))?;
                let layout = SeqLayout { pad_left: pad.clone(), offset: 0, kind: AttentionKind::Bidirectional };
                let hidden = llm.forward(&xs, &layout, None)?;
                let slices = jobs
                    .iter()
                    .enumerate()
                    .map(|(i, job)| hidden.get(i)?.narrow(0, pad[i] + num_patches + job.ids.len() - 1, n_ph))
                    .collect::<candle_core::Result<Vec<_>>>()?;
                let x = Tensor::stack(&slices, 0)?.reshape((b_sz, horizon, tokens * hidden_size))?;
                head.forward(&x)?.flatten_from(1)?.to_dtype(DType::F32)?.to_vec2()?
            }
            None => {
                let n = points[0].0.horizon * stride;
                let (xs, pad, _) = self.sequences(jobs, &vision, None)?;
                let mut out: Vec<Vec<f32>> = vec![Vec::with_capacity(n); b_sz];
                self.greedy(&xs, pad, n, |i, next| {
                    let (step, d) = (i / stride, i % stride);
                    for (item, &tok) in next.iter().enumerate() {
                        let x = self.action_tokenizer.decode(tok);
                        out[item].push(x);
                        let value = stats.denormalize(step, d % 3, x);
                        events.emit(Event::Token { item, step, dim: d, token: i64::from(tok), value });
                    }
                    Ok(())
                })?;
                out
            }
        };
        points
            .iter()
            .zip(&residuals)
            .map(|((query, _), r)| Ok(Output::Tracks(affordance::decode_tracks(query, r, stats)?)))
            .collect()
    }
}

impl Policy for OpenVla {
    fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    fn prepare(&self, request: &Request) -> Result<Prepared> {
        self.spec.validate(request)?;
        if let Some(s1) = &self.stage_one {
            let obs = &request.observation;
            let mut pixels = Vec::with_capacity(self.spec.cameras.len() * 6 * self.image_size * self.image_size);
            for cam in &self.spec.cameras {
                let img = obs.image(&cam.name).ok_or_else(|| {
                    PolicyError::invalid(format!("observation.images[\"{}\"]", cam.name), "required camera is missing")
                })?;
                self.pixel_values(img, &mut pixels);
            }
            let ids = self.prompt_ids(&obs.instruction)?;
            let query = request.points.clone().ok_or_else(|| PolicyError::invalid("query", "missing"))?;
            let state = affordance::encode_point_state(&query, &s1.a4a.point_stats);
            // Token decoding stops at the requested horizon; the regression head always runs all H.
            let key = if s1.residual_head.is_none() { query.horizon as u64 } else { 0 };
            let job = Job { pixels, ids, unnorm_key: String::new(), proprio: None, points: Some((query, state)) };
            return Ok(Prepared::new(BatchKey(vec![key]), job));
        }
        let unnorm_key = match request.unnorm_key.clone().or_else(|| self.spec.default_unnorm_key.clone()) {
            Some(k) => k,
            None => {
                return Err(PolicyError::invalid(
                    "unnorm_key",
                    format!("the model has several datasets, name one of {:?}", self.spec.unnorm_keys),
                ));
            }
        };
        let stats = self.job_stats(&unnorm_key)?;
        let obs = &request.observation;
        let mut pixels = Vec::with_capacity(self.spec.cameras.len() * 6 * self.image_size * self.image_size);
        for cam in &self.spec.cameras {
            let img = obs.image(&cam.name).ok_or_else(|| {
                PolicyError::invalid(format!("observation.images[\"{}\"]", cam.name), "required camera is missing")
            })?;
            self.pixel_values(img, &mut pixels);
        }
        let ids = self.prompt_ids(&obs.instruction)?;
        let proprio = match &self.oft {
            Some(oft) => {
                let state = obs.state.as_deref().ok_or_else(|| PolicyError::invalid("observation.state", "missing"))?;
                let st = stats.proprio.as_ref().ok_or_else(|| {
                    PolicyError::invalid("unnorm_key", format!("dataset {unnorm_key:?} has no proprio statistics"))
                })?;
                Some(st.normalize(state, oft.bounds))
            }
            None => None,
        };
        // Prompts of any length share a batch (left padding); only the decoded length must agree.
        let key = BatchKey(vec![stats.action.dim() as u64]);
        Ok(Prepared::new(key, Job { pixels, ids, unnorm_key, proprio, points: None }))
    }

    fn prompt_limit(&self) -> Option<PromptLimit> {
        Some(PromptLimit { max_tokens: self.max_prompt_tokens, truncates: false })
    }

    fn forward(&self, batch: &[&Prepared], events: &mut dyn EventSink) -> Result<Vec<Output>> {
        if batch.is_empty() {
            return Ok(Vec::new());
        }
        let jobs: Vec<&Job> = batch.iter().map(|p| p.get::<Job>()).collect::<Result<_>>()?;
        let n_cams = self.spec.cameras.len();
        let s = self.image_size;
        let pixels: Vec<f32> = jobs.iter().flat_map(|j| j.pixels.iter().copied()).collect();
        let pixels = Tensor::from_vec(pixels, (jobs.len() * n_cams, 6, s, s), &self.device)?;
        let patches = self.net.patches(&pixels)?;
        let (_, n, h) = patches.dims3()?;
        // Several images: patch-dim concatenation in camera order.
        let vision = patches.reshape((jobs.len(), n_cams * n, h))?;
        match (&self.stage_one, &self.oft) {
            (Some(s1), _) => self.forward_affordance(s1, &jobs, &vision, events),
            (None, None) => self.forward_openvla(&jobs, &vision, events),
            (None, Some(oft)) => self.forward_oft(oft, &jobs, &vision, events),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_tokens_decode_to_bin_centres() {
        let t = ActionTokenizer::new(256, 32000);
        assert!((t.decode(31999) - (-0.996_078_4)).abs() < 1e-6);
        assert!(t.decode(31872).abs() < 1e-6);
        assert!((t.decode(31745) - 0.996_078_4).abs() < 1e-6);
        assert_eq!(t.decode(31744), t.decode(31745));
        // Ids outside the action range saturate to the end bins.
        assert_eq!(t.decode(100), t.decode(31745));
        assert_eq!(t.decode(32050), t.decode(31999));
    }

    #[test]
    fn malformed_proprio_statistics_are_ignored() {
        let st: DatasetStats = serde_json::from_str(
            r#"{"action": {"q01": [0.0], "q99": [1.0]}, "proprio": {"mean": [0.0], "q01": [], "q99": []}}"#,
        )
        .unwrap();
        assert!(st.proprio.is_none());
        let st: DatasetStats = serde_json::from_str(
            r#"{"action": {"q01": [0.0], "q99": [1.0]}, "proprio": {"q01": [0.0], "q99": [2.0]}}"#,
        )
        .unwrap();
        assert_eq!(st.proprio.map(|p| p.dim()), Some(1));
    }

    #[test]
    fn unnormalisation_respects_the_mask() {
        let st =
            Stats { q01: vec![-2.0, 0.0], q99: vec![2.0, 1.0], min: None, max: None, mask: Some(vec![true, false]) };
        assert_eq!(st.unnormalize(&[0.5, 0.5], Bounds::Q99, 0.0), vec![1.0, 0.5]);
        assert_eq!(st.normalize(&[4.0, 0.25], Bounds::Q99), vec![1.0, 0.25]);
        assert!(st.unnormalize(&[0.0, 0.0], Bounds::MinMax, 0.0) == vec![0.0, 0.0]);
    }
}
