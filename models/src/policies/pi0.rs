//! π0 and π0.5 (Physical Intelligence), as ported in LeRobot 0.6.1: a PaliGemma prefix
//! (SigLIP + Gemma) and a Gemma action expert that flow-matches an action chunk, attending to
//! the prefix K/V computed once per call.
//!
//! References: π0 (arXiv:2410.24164), π0.5 (arXiv:2504.16054);
//! `lerobot/policies/pi0/modeling_pi0.py`, `lerobot/policies/pi05/modeling_pi05.py`,
//! `lerobot/policies/pi_gemma.py`. The project spec is `shared/specs/spec_pi0.md` (§ numbers
//! below refer to it).
//!
//! A checkpoint directory is LeRobot's: `config.json` (`type` `pi0` / `pi05`),
//! `model.safetensors` (or shards with an index), the processor files read by
//! [`super::lerobot`], and optionally a `tokenizer.json` (PaliGemma's). Sizes are read from
//! tensor shapes; head counts follow from the fixed head sizes (SigLIP 72, Gemma 256).
//!
//! A stage-one (A4A affordance) directory is the same plus an `a4a` block in `config.json`: the
//! network keeps every shared module and swaps the robot interfaces for point ones
//! ([`Interfaces::points`], `docs/model-formats.md`), flow-matching `[H, N·3]` normalised
//! residuals that [`crate::affordance::decode_tracks`] turns into point tracks.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;

use crate::nn::linear::{Linear, linear};
use serde::{Deserialize, Deserializer};

use super::lerobot::{Normalizer, POSTPROCESSOR_FILE, PREPROCESSOR_FILE, Pipeline};
use crate::affordance::{self, A4aConfig};
use crate::checkpoint::{Weights, check_range, read_json, safetensors_files};
use crate::error::{PolicyError, Result};
use crate::nn::attention::{additive_mask, block_mask};
use crate::nn::gemma::{self, Gemma, LayerKv};
use crate::nn::siglip::{VisionConfig, VisionTransformer};
use crate::policy::{
    ActionChunk, BatchKey, CameraSpec, Event, EventSink, Family, Instruction, MAX_CHUNK_SIZE, MAX_NUM_STEPS,
    MAX_PROMPT_TOKENS, Output, PointQuery, Policy, PolicySpec, Prepared, PromptLimit, Request, Stage,
};
use crate::preprocess;
use crate::rtc::{ActionSpace, BatchGuidance, Guidance, ItemGuidance};

/// Size of one SigLIP attention head (So400m/14); head counts are width / this.
pub const SIGLIP_HEAD_DIM: usize = 72;
/// Size of one Gemma attention head (both towers); head counts are projection width / this.
pub const GEMMA_HEAD_DIM: usize = 256;
const RMS_NORM_EPS: f64 = 1e-6;
const LAYER_NORM_EPS: f64 = 1e-6;
const ROPE_THETA: f64 = 10_000.0;
const IMAGE_FEATURE_PREFIX: &str = "observation.images.";
const STATE_KEY: &str = "observation.state";
const ACTION_KEY: &str = "action";
/// Bins of the π0.5 state discretisation (§2.4).
const STATE_BINS: usize = 256;
const TOKENIZER_FILE: &str = "tokenizer.json";
const PAD_TOKEN: &str = "<pad>";

/// Which of the two networks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// π0: continuous state token, action+time MLP.
    Pi0,
    /// π0.5: state in the prompt, adaRMS time conditioning.
    Pi05,
}

/// One entry of `input_features` / `output_features`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Feature {
    /// `VISUAL`, `STATE`, `ACTION`, …
    #[serde(rename = "type")]
    pub kind: String,
    /// Shape without the batch dimension.
    #[serde(default)]
    pub shape: Vec<usize>,
}

/// LeRobot's `config.json` for `PI0Config` / `PI05Config` (the fields inference reads).
#[derive(Debug, Clone, Deserialize)]
pub struct Config {
    /// `pi0` or `pi05`.
    #[serde(rename = "type")]
    pub policy_type: String,
    /// Inputs in JSON order (camera token order).
    #[serde(deserialize_with = "ordered_features")]
    pub input_features: Vec<(String, Feature)>,
    /// Outputs (`action`).
    #[serde(deserialize_with = "ordered_features")]
    pub output_features: Vec<(String, Feature)>,
    /// Actions per chunk.
    #[serde(default = "defaults::chunk_size")]
    pub chunk_size: usize,
    /// Actions executed per chunk by LeRobot's queue.
    #[serde(default = "defaults::chunk_size")]
    pub n_action_steps: usize,
    /// State padding width.
    #[serde(default = "defaults::max_dim")]
    pub max_state_dim: usize,
    /// Action padding width.
    #[serde(default = "defaults::max_dim")]
    pub max_action_dim: usize,
    /// Euler steps (`num_steps` in older configs).
    #[serde(default = "defaults::num_steps", alias = "num_steps")]
    pub num_inference_steps: usize,
    /// Prompt length (48 for π0, 200 for π0.5).
    #[serde(default)]
    pub tokenizer_max_length: Option<usize>,
    /// SigLIP input size `[H, W]`.
    #[serde(default = "defaults::resolution")]
    pub image_resolution: [usize; 2],
    /// Extra always-missing cameras.
    #[serde(default)]
    pub empty_cameras: usize,
    /// LeRobot's runtime precision (`float32` / `bfloat16`). a4a computes in the dtype it is
    /// loaded with ([`crate::LoadOptions::dtype`], [`Precision`]), not in this one.
    #[serde(default)]
    pub dtype: Option<String>,
    /// Smallest period of the sinusoidal time embedding.
    #[serde(default = "defaults::min_period")]
    pub min_period: f64,
    /// Largest period of the sinusoidal time embedding.
    #[serde(default = "defaults::max_period")]
    pub max_period: f64,
    /// Names of the action dimensions (lerobot ≥ 0.6), if recorded.
    #[serde(default)]
    pub action_feature_names: Option<Vec<String>>,
    /// Relative actions (unsupported; rejected at load).
    #[serde(default)]
    pub use_relative_actions: bool,
}

mod defaults {
    pub fn chunk_size() -> usize {
        50
    }
    pub fn max_dim() -> usize {
        32
    }
    pub fn num_steps() -> usize {
        10
    }
    pub fn resolution() -> [usize; 2] {
        [224, 224]
    }
    pub fn min_period() -> f64 {
        4e-3
    }
    pub fn max_period() -> f64 {
        4.0
    }
}

fn ordered_features<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<Vec<(String, Feature)>, D::Error> {
    // serde_json's `preserve_order` keeps the file's order, which is the camera token order.
    let map = serde_json::Map::<String, serde_json::Value>::deserialize(d)?;
    map.into_iter().map(|(k, v)| serde_json::from_value(v).map(|f| (k, f)).map_err(serde::de::Error::custom)).collect()
}

impl Config {
    /// The network variant named by `type`.
    pub fn variant(&self) -> Option<Variant> {
        match self.policy_type.as_str() {
            "pi0" => Some(Variant::Pi0),
            "pi05" => Some(Variant::Pi05),
            _ => None,
        }
    }

    /// Camera feature keys in token order, `empty_camera_{i}` included.
    pub fn image_keys(&self) -> Vec<String> {
        let mut keys: Vec<String> =
            self.input_features.iter().filter(|(_, f)| f.kind == "VISUAL").map(|(k, _)| k.clone()).collect();
        for i in 0..self.empty_cameras {
            let key = format!("{IMAGE_FEATURE_PREFIX}empty_camera_{i}");
            if !keys.contains(&key) {
                keys.push(key);
            }
        }
        keys
    }

    fn feature(&self, kind: &str) -> Option<&Feature> {
        self.input_features.iter().chain(&self.output_features).find(|(_, f)| f.kind == kind).map(|(_, f)| f)
    }
}

/// Maps the names the model asks for (LeRobot 0.6.1 `state_dict` names, with `model.`) onto the
/// checkpoint's keys: the OpenPI/Hub vintage without `model.`, `embed_tokens` filled from the
/// tied `lm_head`, and the π0 / π0.5 time-MLP aliases (§5.3).
struct KeyMap {
    keys: HashSet<String>,
    variant: Variant,
}

impl KeyMap {
    fn resolve(&self, name: &str) -> String {
        if self.keys.contains(name) {
            return name.to_string();
        }
        let bare = name.strip_prefix("model.").unwrap_or(name);
        let mut candidates = vec![bare.to_string()];
        if bare.ends_with("paligemma.model.language_model.embed_tokens.weight") {
            let lm_head =
                bare.replace("paligemma.model.language_model.embed_tokens.weight", "paligemma.lm_head.weight");
            candidates.push(format!("model.{lm_head}"));
            candidates.push(lm_head);
        }
        let alias = match self.variant {
            Variant::Pi0 => bare.strip_prefix("action_time_mlp_").map(|r| format!("time_mlp_{r}")),
            Variant::Pi05 => bare.strip_prefix("time_mlp_").map(|r| format!("action_time_mlp_{r}")),
        };
        if let Some(a) = alias {
            candidates.push(format!("model.{a}"));
            candidates.push(a);
        }
        candidates.into_iter().find(|c| self.keys.contains(c)).unwrap_or_else(|| name.to_string())
    }

    /// Keys that inference never reads and LeRobot drops or never uses (§5.3).
    fn ignorable(&self, key: &str) -> bool {
        let bare = key.strip_prefix("model.").unwrap_or(key);
        let unused = bare == "paligemma_with_expert.paligemma.lm_head.weight"
            || bare == "paligemma_with_expert.gemma_expert.lm_head.weight"
            || bare == "paligemma_with_expert.paligemma.model.language_model.norm.weight";
        let pi05_dropped = self.variant == Variant::Pi05
            && (bare.starts_with("state_proj.")
                || bare == "paligemma_with_expert.gemma_expert.model.norm.weight"
                || (bare.starts_with("paligemma_with_expert.gemma_expert.model.layers.")
                    && (bare.ends_with(".input_layernorm.weight")
                        || bare.ends_with(".post_attention_layernorm.weight"))));
        unused || pi05_dropped
    }
}

/// Reads shapes through the key map, for sizes that config.json does not record.
struct Shapes<'a> {
    weights: &'a Weights,
    map: &'a KeyMap,
}

impl Shapes<'_> {
    fn get(&self, vb: &VarBuilder, name: &str) -> Result<Vec<usize>> {
        let key = format!("{}.{name}", vb.prefix());
        self.weights
            .shape(&self.map.resolve(&key))
            .ok_or_else(|| PolicyError::checkpoint(self.weights.origin(), format!("missing tensor `{key}`")))
    }

    fn dim(&self, vb: &VarBuilder, name: &str, axis: usize) -> Result<usize> {
        let shape = self.get(vb, name)?;
        shape
            .get(axis)
            .copied()
            .ok_or_else(|| PolicyError::Internal(format!("{}.{name} has shape {shape:?}, no axis {axis}", vb.prefix())))
    }

    fn count(&self, vb: &VarBuilder, probe: &str) -> usize {
        (0..).take_while(|i| self.weights.contains(&self.map.resolve(&format!("{}.{i}.{probe}", vb.prefix())))).count()
    }
}

fn heads(width: usize, head_dim: usize, what: &str) -> Result<usize> {
    if width == 0 || !width.is_multiple_of(head_dim) {
        return Err(PolicyError::Internal(format!(
            "{what}: width {width} is not a multiple of the head size {head_dim}"
        )));
    }
    Ok(width / head_dim)
}

fn gemma_config(shapes: &Shapes, vb: &VarBuilder, adarms_cond_dim: Option<usize>) -> Result<gemma::Config> {
    let layers = vb.pp("layers");
    let l0 = layers.pp(0);
    let attn = l0.pp("self_attn");
    let num_hidden_layers = shapes.count(&layers, "self_attn.q_proj.weight");
    if num_hidden_layers == 0 {
        return Err(PolicyError::Internal(format!("no tensor `{}.0.self_attn.q_proj.weight`", layers.prefix())));
    }
    Ok(gemma::Config {
        hidden_size: shapes.dim(&attn.pp("q_proj"), "weight", 1)?,
        intermediate_size: shapes.dim(&l0.pp("mlp").pp("gate_proj"), "weight", 0)?,
        num_hidden_layers,
        num_attention_heads: heads(shapes.dim(&attn.pp("q_proj"), "weight", 0)?, GEMMA_HEAD_DIM, "q_proj")?,
        num_key_value_heads: heads(shapes.dim(&attn.pp("k_proj"), "weight", 0)?, GEMMA_HEAD_DIM, "k_proj")?,
        head_dim: GEMMA_HEAD_DIM,
        rms_norm_eps: RMS_NORM_EPS,
        rope_theta: ROPE_THETA,
        adarms_cond_dim,
    })
}

/// Where each part of the network computes, for a requested dtype: LeRobot 0.6.1's
/// `to_bfloat16_for_selected_params` (§1.7), the one place this decision is made. In a half
/// dtype the token embedding and both Gemma stacks (projections, attention, MLP, K/V cache) run
/// in it; SigLIP and its projector, every norm parameter and norm computation, the robot
/// interfaces (`state_proj`, `action_in/out_proj`, the time MLPs, a stage-one point projector),
/// the time embedding and the Euler state stay F32, as LeRobot keeps them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Precision {
    /// The token embedding and both Gemma stacks.
    pub gemma: DType,
    /// SigLIP and the multi-modal projector.
    pub vision: DType,
    /// Interfaces, time embedding, flow-matching state.
    pub heads: DType,
}

impl Precision {
    /// The layout for a requested compute dtype (F32, BF16 or F16; F16 follows BF16's layout).
    pub fn new(dtype: DType) -> Result<Self> {
        match dtype {
            DType::F32 | DType::BF16 | DType::F16 => {
                Ok(Precision { gemma: dtype, vision: DType::F32, heads: DType::F32 })
            }
            other => Err(PolicyError::Internal(format!("π0 computes in f32, bf16 or f16, not {}", other.as_str()))),
        }
    }

    /// The requested dtype, as GetModel reports it.
    pub fn name(&self) -> &'static str {
        self.gemma.as_str()
    }
}

/// The interface modules around the shared network: the robot's (stage two) or the point ones
/// of a stage-one checkpoint. Everything else (SigLIP, both Gemmas, the time MLPs) is shared.
#[derive(Debug, Clone, PartialEq)]
pub struct Interfaces {
    state_proj: &'static str,
    in_proj: &'static str,
    out_proj: &'static str,
    /// Inputs of the state projector (π0) or of the point-state projector (both variants).
    pub state_dim: usize,
    /// Values per suffix token, the flow-matching width.
    pub action_dim: usize,
    /// Flow-matching tokens per sample (actions, or predicted steps).
    pub chunk: usize,
    /// Stage one of π0.5: the point state enters the prefix as one more token.
    pub point_token: bool,
}

impl Interfaces {
    /// `state_proj`, `action_in_proj`, `action_out_proj` with the config's padded widths.
    pub fn native(cfg: &Config) -> Self {
        Interfaces {
            state_proj: "state_proj",
            in_proj: "action_in_proj",
            out_proj: "action_out_proj",
            state_dim: cfg.max_state_dim,
            action_dim: cfg.max_action_dim,
            chunk: cfg.chunk_size,
            point_token: false,
        }
    }

    /// `point_state_proj`, `residual_in_proj`, `residual_out_proj`: `N·(3C+1)` point-state
    /// inputs, `N·3` residuals per step, `H` steps.
    pub fn points(a4a: &A4aConfig, variant: Variant) -> Self {
        Interfaces {
            state_proj: "point_state_proj",
            in_proj: "residual_in_proj",
            out_proj: "residual_out_proj",
            state_dim: a4a.point_state_len(),
            action_dim: a4a.residual_dim(),
            chunk: a4a.horizon,
            point_token: variant == Variant::Pi05,
        }
    }
}

/// π0's suffix heads: the state token and the action + time MLP.
struct StateHead {
    state_proj: Linear,
    action_time_mlp_in: Linear,
    action_time_mlp_out: Linear,
}

/// π0.5's time MLP, whose output conditions every adaRMS norm of the expert.
struct TimeMlp {
    time_mlp_in: Linear,
    time_mlp_out: Linear,
}

/// What the prefix pass leaves for the denoising steps: every VLM layer's K/V and the
/// step-invariant suffix mask and RoPE tables (§3.4).
pub struct PrefixCache {
    /// Per layer K (after RoPE) and V of the prefix, `[B, 1, P, 256]`.
    pub layers: Vec<LayerKv>,
    suffix_mask: Tensor,
    suffix_rope: (Tensor, Tensor),
}

/// The π0 / π0.5 network.
pub struct Pi0Model {
    variant: Variant,
    vision: VisionTransformer,
    projector: Linear,
    embed_tokens: Tensor,
    embed_scale: f64,
    vlm: Gemma,
    expert: Gemma,
    action_in_proj: Linear,
    action_out_proj: Linear,
    state_head: Option<StateHead>,
    time_mlp: Option<TimeMlp>,
    /// π0.5 stage one: the point-state projector into the prefix.
    point_proj: Option<Linear>,
    chunk_size: usize,
    max_state_dim: usize,
    max_action_dim: usize,
    min_period: f64,
    max_period: f64,
    precision: Precision,
    device: Device,
}

impl Pi0Model {
    /// Loads the network in F32 from `weights` (any key vintage), sizes from tensor shapes.
    /// Fails on a missing or mis-shaped tensor and on tensors the network does not know.
    pub fn load(cfg: &Config, weights: &Arc<Weights>, device: &Device) -> Result<Self> {
        Self::load_with(cfg, &Interfaces::native(cfg), weights, device, DType::F32)
    }

    /// [`Pi0Model::load`] with the given interface modules (stage one: [`Interfaces::points`])
    /// and compute dtype (laid out by [`Precision::new`]). Weights stored in the dtype a part
    /// computes in are kept as stored; others are converted tensor by tensor.
    pub fn load_with(
        cfg: &Config,
        interfaces: &Interfaces,
        weights: &Arc<Weights>,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        let precision = Precision::new(dtype)?;
        let variant = cfg.variant().ok_or_else(|| {
            PolicyError::Internal(format!("config type {:?} is neither pi0 nor pi05", cfg.policy_type))
        })?;
        let map = Arc::new(KeyMap { keys: weights.keys().into_iter().collect(), variant });
        let shapes = Shapes { weights, map: &map };
        let rename = map.clone();
        let vb = weights.var_builder(precision.heads, device).rename_f(move |name| rename.resolve(name));
        let model =
            Self::new(cfg, interfaces, variant, precision, &shapes, vb, device).map_err(|e| named(weights, e))?;
        let consumed = weights.consumed();
        let unexpected: Vec<String> =
            weights.keys().into_iter().filter(|k| !consumed.contains(k) && !map.ignorable(k)).collect();
        if let Some(first) = unexpected.first() {
            return Err(PolicyError::checkpoint(
                origin(weights),
                format!("{} tensor(s) the {} network does not use, e.g. `{first}`", unexpected.len(), cfg.policy_type),
            ));
        }
        Ok(model)
    }

    fn new(
        cfg: &Config,
        interfaces: &Interfaces,
        variant: Variant,
        precision: Precision,
        shapes: &Shapes,
        vb: VarBuilder,
        device: &Device,
    ) -> Result<Self> {
        let vb_m = vb.pp("model");
        let vb_pwe = vb_m.pp("paligemma_with_expert");
        let vb_pali = vb_pwe.pp("paligemma").pp("model");
        let vb_vision = vb_pali.pp("vision_tower").pp("vision_model").to_dtype(precision.vision);
        let vb_patch = vb_vision.pp("embeddings").pp("patch_embedding");
        let vision_layers = vb_vision.pp("encoder").pp("layers");
        let vision_hidden = shapes.dim(&vb_patch, "weight", 0)?;
        let patch_size = shapes.dim(&vb_patch, "weight", 2)?;
        let num_positions = shapes.dim(&vb_vision.pp("embeddings").pp("position_embedding"), "weight", 0)?;
        let grid = (num_positions as f64).sqrt().round() as usize;
        let [res_h, res_w] = cfg.image_resolution;
        if grid * grid != num_positions || res_h != res_w || grid * patch_size != res_h {
            return Err(PolicyError::Internal(format!(
                "SigLIP has {num_positions} positions of {patch_size}px patches, which does not tile the configured {res_h}x{res_w} images"
            )));
        }
        let vision_cfg = VisionConfig {
            hidden_size: vision_hidden,
            intermediate_size: shapes.dim(&vision_layers.pp(0).pp("mlp").pp("fc1"), "weight", 0)?,
            num_hidden_layers: shapes.count(&vision_layers, "layer_norm1.weight"),
            num_attention_heads: heads(vision_hidden, SIGLIP_HEAD_DIM, "SigLIP")?,
            num_channels: shapes.dim(&vb_patch, "weight", 1)?,
            patch_size,
            image_size: res_h,
            layer_norm_eps: LAYER_NORM_EPS,
        };
        let vision = VisionTransformer::new(&vision_cfg, vb_vision)?;

        let vb_lang = vb_pali.pp("language_model").to_dtype(precision.gemma);
        let vb_expert = vb_pwe.pp("gemma_expert").pp("model").to_dtype(precision.gemma);
        let vlm_cfg = gemma_config(shapes, &vb_lang, None)?;
        let action_in = vb_m.pp(interfaces.in_proj);
        let expert_width = shapes.dim(&action_in, "weight", 0)?;
        let expert_cfg = gemma_config(shapes, &vb_expert, (variant == Variant::Pi05).then_some(expert_width))?;
        if vlm_cfg.num_hidden_layers != expert_cfg.num_hidden_layers
            || vlm_cfg.num_attention_heads != expert_cfg.num_attention_heads
            || vlm_cfg.num_key_value_heads != expert_cfg.num_key_value_heads
        {
            return Err(PolicyError::Internal(format!(
                "the PaliGemma LM ({} layers, {}/{} heads) and the action expert ({} layers, {}/{} heads) must match",
                vlm_cfg.num_hidden_layers,
                vlm_cfg.num_attention_heads,
                vlm_cfg.num_key_value_heads,
                expert_cfg.num_hidden_layers,
                expert_cfg.num_attention_heads,
                expert_cfg.num_key_value_heads
            )));
        }
        let vlm_width = vlm_cfg.hidden_size;
        let vb_embed = vb_lang.pp("embed_tokens");
        let vocab = shapes.dim(&vb_embed, "weight", 0)?;
        let embed_tokens = vb_embed.get((vocab, vlm_width), "weight")?;
        let projector = linear(
            vision_hidden,
            vlm_width,
            vb_pali.pp("multi_modal_projector").pp("linear").to_dtype(precision.vision),
        )?;
        let vlm = Gemma::new(&vlm_cfg, false, vb_lang)?;
        let expert = Gemma::new(&expert_cfg, true, vb_expert)?;

        let (ms, ma) = (interfaces.state_dim, interfaces.action_dim);
        let action_in_proj = linear(ma, expert_width, action_in)?;
        let action_out_proj = linear(expert_width, ma, vb_m.pp(interfaces.out_proj))?;
        let point_proj = match interfaces.point_token {
            true => Some(linear(ms, vlm_width, vb_m.pp(interfaces.state_proj))?),
            false => None,
        };
        let (state_head, time_mlp) = match variant {
            Variant::Pi0 => (
                Some(StateHead {
                    state_proj: linear(ms, expert_width, vb_m.pp(interfaces.state_proj))?,
                    action_time_mlp_in: linear(2 * expert_width, expert_width, vb_m.pp("action_time_mlp_in"))?,
                    action_time_mlp_out: linear(expert_width, expert_width, vb_m.pp("action_time_mlp_out"))?,
                }),
                None,
            ),
            Variant::Pi05 => (
                None,
                Some(TimeMlp {
                    time_mlp_in: linear(expert_width, expert_width, vb_m.pp("time_mlp_in"))?,
                    time_mlp_out: linear(expert_width, expert_width, vb_m.pp("time_mlp_out"))?,
                }),
            ),
        };
        Ok(Pi0Model {
            variant,
            vision,
            projector,
            embed_tokens,
            // `GemmaTextScaledWordEmbedding`: ×sqrt(width) on language tokens only, the factor
            // held in the embedding's dtype (45.25 in BF16, §1.4).
            embed_scale: round_to((vlm_width as f64).sqrt(), precision.gemma),
            vlm,
            expert,
            action_in_proj,
            action_out_proj,
            state_head,
            time_mlp,
            point_proj,
            chunk_size: interfaces.chunk,
            max_state_dim: ms,
            max_action_dim: ma,
            min_period: cfg.min_period,
            max_period: cfg.max_period,
            precision,
            device: device.clone(),
        })
    }

    /// Where each part computes.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// The variant.
    pub fn variant(&self) -> Variant {
        self.variant
    }

    /// SigLIP tower sizes.
    pub fn vision_config(&self) -> &VisionConfig {
        self.vision.config()
    }

    /// PaliGemma LM sizes.
    pub fn vlm_config(&self) -> &gemma::Config {
        self.vlm.config()
    }

    /// Action expert sizes.
    pub fn expert_config(&self) -> &gemma::Config {
        self.expert.config()
    }

    /// Vocabulary size of the language embedding.
    pub fn vocab_size(&self) -> usize {
        self.embed_tokens.dims().first().copied().unwrap_or(0)
    }

    /// Prefix embeddings `[B, n_images * patches + L, width]` in the Gemma dtype: projected SigLIP
    /// tokens of each image `[B, 3, S, S]` (in [-1, 1]) in order, then the scaled token
    /// embeddings of `tokens` `[B, L]` (u32). Public for parity tests (lerobot's `embed_prefix`).
    pub fn embed_prefix(&self, images: &[Tensor], tokens: &Tensor) -> Result<Tensor> {
        let (b_sz, seq_len) = tokens.dims2()?;
        let mut parts = Vec::with_capacity(images.len() + 1);
        if !images.is_empty() {
            // One SigLIP call over all cameras: larger matmuls, same per-image result.
            let all = Tensor::cat(images, 0)?.to_dtype(self.precision.vision)?;
            let feats = self.projector.forward(&self.vision.forward(&all)?)?.to_dtype(self.precision.gemma)?;
            for i in 0..images.len() {
                parts.push(feats.narrow(0, i * b_sz, b_sz)?);
            }
        }
        let lang = self.embed_tokens.index_select(&tokens.flatten_all()?, 0)?.reshape((b_sz, seq_len, ()))?;
        parts.push((lang * self.embed_scale)?);
        Ok(Tensor::cat(&parts, 1)?)
    }

    /// π0.5 stage one: the point-state token `[B, 1, width]` appended to the prefix (not scaled),
    /// projected in F32 like the other interfaces and returned in the Gemma dtype.
    pub fn embed_point_token(&self, point_state: &Tensor) -> Result<Tensor> {
        let proj = self.point_proj.as_ref().ok_or_else(|| PolicyError::Internal("no point-state projector".into()))?;
        let ys = proj.forward(&point_state.to_dtype(self.precision.heads)?)?;
        Ok(ys.unsqueeze(1)?.to_dtype(self.precision.gemma)?)
    }

    /// Runs the prefix through the PaliGemma LM once and keeps each layer's K/V; `pad[b]` marks
    /// the valid prefix tokens (all attend bidirectionally among themselves, §1.6).
    pub fn prefill(&self, prefix_embs: &Tensor, pad: &[Vec<bool>]) -> Result<PrefixCache> {
        let dev = &self.device;
        let ar = vec![false; pad.first().map_or(0, Vec::len)];
        let allowed: Vec<Vec<Vec<bool>>> = pad.iter().map(|p| block_mask(p, &ar)).collect();
        let mask = additive_mask(&allowed, self.vlm.dtype(), dev)?;
        let positions: Vec<Vec<i64>> = pad.iter().map(|p| cumsum_positions(p, 0)).collect();
        let rope = self.vlm.rope_tables(&positions, dev)?;
        let layers = self.vlm.prefill(prefix_embs, &rope, &mask)?;

        let suffix_len = self.suffix_len();
        let suffix_ar: Vec<bool> = (0..suffix_len).map(|i| self.suffix_starts_block(i)).collect();
        let suffix_block = block_mask(&vec![true; suffix_len], &suffix_ar);
        let allowed: Vec<Vec<Vec<bool>>> = pad
            .iter()
            .map(|p| suffix_block.iter().map(|row| p.iter().copied().chain(row.iter().copied()).collect()).collect())
            .collect();
        let suffix_mask = additive_mask(&allowed, self.expert.dtype(), dev)?;
        let positions: Vec<Vec<i64>> = pad
            .iter()
            .map(|p| {
                let offset = p.iter().filter(|&&v| v).count() as i64;
                (0..suffix_len as i64).map(|i| offset + i).collect()
            })
            .collect();
        let suffix_rope = self.expert.rope_tables(&positions, dev)?;
        Ok(PrefixCache { layers, suffix_mask, suffix_rope })
    }

    fn suffix_len(&self) -> usize {
        self.chunk_size + usize::from(self.variant == Variant::Pi0)
    }

    /// π0: `[state, a_0, a_1…]` with att `[1, 1, 0…]`; π0.5: `[a_0, a_1…]` with `[1, 0…]`.
    fn suffix_starts_block(&self, i: usize) -> bool {
        match self.variant {
            Variant::Pi0 => i < 2,
            Variant::Pi05 => i == 0,
        }
    }

    /// One velocity evaluation `v(x_t, t)` `[B, chunk, max_action_dim]` against a prefix cache
    /// (lerobot's `denoise_step`); `state` `[B, max_state_dim]` is π0's normalised padded state.
    /// Public for parity tests.
    pub fn velocity(&self, cache: &PrefixCache, x_t: &Tensor, t: f32, state: Option<&Tensor>) -> Result<Tensor> {
        let time = self.time_embeddings(&[t])?;
        self.velocity_at(cache, x_t, &time, state)
    }

    /// Sinusoidal embeddings `[n, width]` (F32) of the flow times `ts`, built on the host and
    /// uploaded in one copy.
    fn time_embeddings(&self, ts: &[f32]) -> Result<Tensor> {
        let width = self.expert.config().hidden_size;
        let table: Vec<f32> =
            ts.iter().flat_map(|&t| sinusoidal_time_embedding(t, width, self.min_period, self.max_period)).collect();
        Ok(Tensor::from_vec(table, (ts.len(), width), &self.device)?.to_dtype(self.precision.heads)?)
    }

    /// [`Pi0Model::velocity`] with the time embedding `[1, width]` of `t` already on the device.
    fn velocity_at(&self, cache: &PrefixCache, x_t: &Tensor, time: &Tensor, state: Option<&Tensor>) -> Result<Tensor> {
        let (b_sz, _, _) = x_t.dims3()?;
        let width = self.expert.config().hidden_size;
        let time = time.broadcast_as((b_sz, width))?.contiguous()?;
        let actions = self.action_in_proj.forward(&x_t.to_dtype(self.precision.heads)?)?;
        let (suffix, cond) = match (&self.state_head, &self.time_mlp) {
            (Some(h), _) => {
                let Some(state) = state else {
                    return Err(PolicyError::Internal("π0 needs the state for its suffix".into()));
                };
                let s = h.state_proj.forward(&state.to_dtype(self.precision.heads)?)?.unsqueeze(1)?;
                let time = time.unsqueeze(1)?.broadcast_as(actions.shape())?;
                let at = Tensor::cat(&[&actions, &time], 2)?;
                let at = h.action_time_mlp_out.forward(&candle_nn::ops::silu(&h.action_time_mlp_in.forward(&at)?)?)?;
                (Tensor::cat(&[&s, &at], 1)?, None)
            }
            (None, Some(m)) => {
                let c = candle_nn::ops::silu(&m.time_mlp_in.forward(&time)?)?;
                (actions, Some(candle_nn::ops::silu(&m.time_mlp_out.forward(&c)?)?))
            }
            (None, None) => return Err(PolicyError::Internal("network without a time head".into())),
        };
        // The expert casts the suffix to its dtype; its output returns to F32 for the head (§1.7).
        let (hidden, _) = self.expert.forward_layers(
            &suffix,
            cond.as_ref(),
            &cache.suffix_rope,
            &cache.suffix_mask,
            Some(&cache.layers),
        )?;
        let hidden = self.expert.final_norm(&hidden, cond.as_ref())?.to_dtype(self.precision.heads)?;
        let seq_len = hidden.dim(1)?;
        let hidden = hidden.narrow(1, seq_len - self.chunk_size, self.chunk_size)?;
        Ok(self.action_out_proj.forward(&hidden)?)
    }

    /// The Euler loop of §3.1 from `noise` (t = 1) to actions (t = 0), `[B, chunk, max_action_dim]`
    /// in F32 (the state `x_t` stays F32 in every precision).
    pub fn sample(
        &self,
        cache: &PrefixCache,
        noise: &Tensor,
        state: Option<&Tensor>,
        num_steps: usize,
    ) -> Result<Tensor> {
        self.sample_guided(cache, noise, state, num_steps, None)
    }

    /// [`Pi0Model::sample`] with real-time chunking guidance on the velocity (`crate::rtc`).
    pub fn sample_guided(
        &self,
        cache: &PrefixCache,
        noise: &Tensor,
        state: Option<&Tensor>,
        num_steps: usize,
        guidance: Option<&BatchGuidance>,
    ) -> Result<Tensor> {
        let dt = -1.0 / num_steps as f64;
        // The reference rounds t to F32 before the embedding widens it again.
        let ts: Vec<f32> = (0..num_steps).map(|step| (1.0 + step as f64 * dt) as f32).collect();
        // All steps' embeddings in one upload: no host-to-device copy inside the loop.
        let times = self.time_embeddings(&ts)?;
        let mut x_t = noise.to_dtype(self.precision.heads)?;
        for step in 0..num_steps {
            crate::policy::check_stop()?;
            let time = 1.0 + step as f64 * dt;
            let mut v = self.velocity_at(cache, &x_t, &times.narrow(0, step, 1)?, state)?;
            if let Some(g) = guidance {
                v = g.guide(&x_t, &v, time)?;
            }
            x_t = (x_t + (v * dt)?)?;
        }
        Ok(x_t)
    }

    /// Max action width the network produces before truncation.
    pub fn max_action_dim(&self) -> usize {
        self.max_action_dim
    }

    /// Width of the state (or point-state) input.
    pub fn max_state_dim(&self) -> usize {
        self.max_state_dim
    }

    /// Flow-matching tokens per sample.
    pub fn chunk_size(&self) -> usize {
        self.chunk_size
    }
}

fn origin(weights: &Weights) -> PathBuf {
    weights.origin().to_path_buf()
}

/// Puts the checkpoint path on errors raised while building the network.
fn named(weights: &Weights, e: PolicyError) -> PolicyError {
    match e {
        PolicyError::Checkpoint { .. } => e,
        PolicyError::Candle(c) => {
            // `Weights` errors already start with the file they name.
            let msg = c.to_string();
            let prefix = format!("{}: ", weights.origin().display());
            match msg.strip_prefix(&prefix) {
                Some(rest) => PolicyError::checkpoint(origin(weights), rest),
                None => PolicyError::checkpoint(origin(weights), msg),
            }
        }
        PolicyError::Internal(m) => PolicyError::checkpoint(origin(weights), m),
        other => other,
    }
}

/// `cumsum(pad) - 1 + offset` (padding repeats the previous position; it is masked anyway).
fn cumsum_positions(pad: &[bool], offset: i64) -> Vec<i64> {
    let mut c = 0i64;
    pad.iter()
        .map(|&p| {
            c += i64::from(p);
            c - 1 + offset
        })
        .collect()
}

/// `x` rounded to `dtype` (a scalar held as a buffer of that dtype).
fn round_to(x: f64, dtype: DType) -> f64 {
    match dtype {
        DType::BF16 => half::bf16::from_f64(x).to_f64(),
        DType::F16 => half::f16::from_f64(x).to_f64(),
        _ => x,
    }
}

/// `torch.linspace(0, 1, n, dtype=float64)`, which fills the second half from the end.
fn linspace01(n: usize) -> Vec<f64> {
    if n == 1 {
        return vec![0.0];
    }
    let step = 1.0 / (n - 1) as f64;
    let half = n / 2;
    (0..n).map(|i| if i < half { i as f64 * step } else { 1.0 - step * (n - 1 - i) as f64 }).collect()
}

/// Sine-cosine embedding of one flow time `t` (`create_sinusoidal_pos_embedding`): F64 math,
/// first half sines, second half cosines, cast to F32.
pub fn sinusoidal_time_embedding(t: f32, dim: usize, min_period: f64, max_period: f64) -> Vec<f32> {
    let frac = linspace01(dim / 2);
    let ratio = max_period / min_period;
    let args: Vec<f64> =
        frac.iter().map(|&f| 1.0 / (min_period * ratio.powf(f)) * 2.0 * std::f64::consts::PI * f64::from(t)).collect();
    args.iter().map(|a| a.sin() as f32).chain(args.iter().map(|a| a.cos() as f32)).collect()
}

/// π0.5 state bins: `digitize(x, linspace(-1, 1, 257)[:-1]) - 1`, i.e. -1 below -1, else
/// `min(floor((x + 1) * 128), 255)` (§2.4).
pub fn discretize_state(x: f32) -> i64 {
    let x = f64::from(x);
    if x < -1.0 {
        return -1;
    }
    (((x + 1.0) * (STATE_BINS as f64 / 2.0)).floor() as i64).min(STATE_BINS as i64 - 1)
}

/// The π0.5 prompt: `"Task: {clean}, State: {bins};\nAction: "`.
pub fn pi05_prompt(task: &str, normalized_state: &[f32]) -> String {
    let bins: Vec<String> = normalized_state.iter().map(|&x| discretize_state(x).to_string()).collect();
    format!("Task: {}, State: {};\nAction: ", pi05_clean(task), bins.join(" "))
}

/// The prompt of a stage-one π0.5, whose point state enters as a token: π0.5's without the
/// `State: …` part, `"Task: {clean};\nAction: "` (docs/model-formats.md).
pub fn pi05_affordance_prompt(task: &str) -> String {
    format!("Task: {};\nAction: ", pi05_clean(task))
}

fn pi05_clean(task: &str) -> String {
    // Python's `str.strip()` whitespace set: Unicode White_Space plus the ASCII separators.
    task.trim_matches(|c: char| c.is_whitespace() || ('\u{1c}'..='\u{1f}').contains(&c)).replace(['_', '\n'], " ")
}

/// A request after [`Pi0Policy::prepare`].
#[derive(Debug, Clone)]
struct Job {
    /// Present cameras' images, CHW in [-1, 1], in token order.
    images: Vec<Vec<f32>>,
    tokens: Vec<u32>,
    mask: Vec<bool>,
    /// π0: normalised state padded to `max_state_dim`; stage one: the point state.
    state: Vec<f32>,
    noise: Vec<f32>,
    num_steps: usize,
    /// Stage one: the query, for decoding the residuals.
    points: Option<PointQuery>,
    /// Real-time chunking target and weights.
    guidance: Option<ItemGuidance>,
}

/// Stacked model inputs of one batch (what lerobot's `predict_action_chunk` sees after the
/// preprocessor, padded language trimmed to the batch's longest prompt). Public for parity tests.
#[derive(Debug)]
pub struct BatchInputs {
    /// One `[B, 3, S, S]` tensor per present camera, token order.
    pub images: Vec<Tensor>,
    /// `[B, L]` u32 token ids.
    pub tokens: Tensor,
    /// `[B][L]` language attention mask.
    pub lang_mask: Vec<Vec<bool>>,
    /// π0: `[B, max_state_dim]` normalised padded state (stage one: the point state).
    pub state: Option<Tensor>,
    /// π0.5 stage one: `[B, N·(3C+1)]` point state, one more prefix token.
    pub points: Option<Tensor>,
    /// `[B, chunk, max_action_dim]`.
    pub noise: Tensor,
    /// Euler steps.
    pub num_steps: usize,
    /// Real-time chunking of the guided rows, if any row is guided.
    pub guidance: Option<BatchGuidance>,
}

impl BatchInputs {
    /// Valid-token rows of the prefix: image tokens, then the language mask (then the point
    /// token of a stage-one π0.5).
    pub fn prefix_pad(&self, patches_per_image: usize) -> Vec<Vec<bool>> {
        self.lang_mask
            .iter()
            .map(|m| {
                std::iter::repeat_n(true, self.images.len() * patches_per_image)
                    .chain(m.iter().copied())
                    .chain(self.points.is_some().then_some(true))
                    .collect()
            })
            .collect()
    }
}

/// A loaded π0 / π0.5 checkpoint directory behind the [`Policy`] trait.
pub struct Pi0Policy {
    spec: PolicySpec,
    config: Config,
    model: Pi0Model,
    tokenizer: Option<tokenizers::Tokenizer>,
    pad_id: u32,
    max_length: usize,
    normalizer: Normalizer,
    unnormalizer: Normalizer,
    /// Stage one: the `a4a` block.
    a4a: Option<A4aConfig>,
    device: Device,
}

/// The tokenizer as lerobot's `TokenizerProcessorStep` calls it: `padding="max_length",
/// truncation=True, max_length` on every prompt, which replaces whatever padding and truncation
/// the file was saved with (the right side, as `padding_side` / `truncation_side` default). The
/// pads are masked, so the unpadded encoding is the same prompt.
fn prompt_tokenizer(path: &Path, max_length: usize) -> Result<tokenizers::Tokenizer> {
    use tokenizers::PostProcessor as _;
    let mut tok = crate::checkpoint::read_tokenizer(path)?;
    let special = tok.get_post_processor().map_or(0, |p| p.added_tokens(false));
    if max_length <= special {
        return Err(PolicyError::checkpoint(
            path,
            format!("a prompt length of {max_length} leaves no room beside {special} special tokens"),
        ));
    }
    tok.with_padding(None);
    tok.with_truncation(Some(tokenizers::TruncationParams { max_length, ..Default::default() }))
        .map_err(|e| PolicyError::checkpoint(path, format!("max_length {max_length}: {e}")))?;
    Ok(tok)
}

impl Pi0Policy {
    /// Loads a LeRobot π0 / π0.5 directory. `tokenizer` overrides `dir/tokenizer.json`; without
    /// either, only pre-tokenised instructions are accepted.
    pub fn load(dir: &Path, tokenizer: Option<&Path>, device: &Device) -> Result<Self> {
        let opts = crate::LoadOptions {
            device: device.clone(),
            tokenizer: tokenizer.map(Path::to_path_buf),
            ..Default::default()
        };
        Self::load_with(dir, &opts)
    }

    /// [`Pi0Policy::load`] with every option: device, tokenizer override and compute dtype
    /// (see [`Precision`]).
    pub fn load_with(dir: &Path, opts: &crate::LoadOptions) -> Result<Self> {
        let (tokenizer, device) = (opts.tokenizer.as_deref(), &opts.device);
        let config_path = dir.join("config.json");
        let config: Config = read_json(&config_path)?;
        let variant = config.variant().ok_or_else(|| {
            PolicyError::checkpoint(&config_path, format!("type {:?} is neither pi0 nor pi05", config.policy_type))
        })?;
        if config.use_relative_actions {
            return Err(PolicyError::checkpoint(&config_path, "use_relative_actions is not supported"));
        }
        // Zero steps would serve the noise itself; huge values make the warm-up never end.
        check_range(&config_path, "num_inference_steps", config.num_inference_steps, 1..=MAX_NUM_STEPS)?;
        check_range(&config_path, "chunk_size", config.chunk_size, 1..=MAX_CHUNK_SIZE)?;
        let a4a = A4aConfig::read(&config_path)?;
        let interfaces = match &a4a {
            Some(block) => Interfaces::points(block, variant),
            None => Interfaces::native(&config),
        };
        let weights = Weights::open(&safetensors_files(dir, "model")?)?;
        let model = Pi0Model::load_with(&config, &interfaces, &weights, device, opts.dtype)?;

        let (normalizer, max_length_step) = match read_pipeline(dir, PREPROCESSOR_FILE, "relative_actions_processor")? {
            Some(pre) => {
                let n = Normalizer::from_pipeline(dir, PREPROCESSOR_FILE, &pre, "normalizer_processor")?;
                let len = pre
                    .step("tokenizer_processor")
                    .and_then(|s| s.config.get("max_length"))
                    .and_then(|v| v.as_u64())
                    .map(|v| v as usize);
                (n, len)
            }
            None => {
                tracing::warn!(dir = %dir.display(), "no {PREPROCESSOR_FILE}: state is used unnormalised");
                (Normalizer::default(), None)
            }
        };
        let unnormalizer = match read_pipeline(dir, POSTPROCESSOR_FILE, "absolute_actions_processor")? {
            Some(post) => Normalizer::from_pipeline(dir, POSTPROCESSOR_FILE, &post, "unnormalizer_processor")?,
            None => {
                tracing::warn!(dir = %dir.display(), "no {POSTPROCESSOR_FILE}: actions are returned normalised");
                Normalizer::default()
            }
        };
        let camera_keys = config.image_keys();
        if let Some(k) = camera_keys.iter().find(|k| normalizer.covers(k)) {
            return Err(PolicyError::checkpoint(
                dir.join(PREPROCESSOR_FILE),
                format!("{k}: image normalisation is not supported"),
            ));
        }

        let default_len = match variant {
            Variant::Pi0 => 48,
            Variant::Pi05 => 200,
        };
        let max_length = max_length_step.or(config.tokenizer_max_length).unwrap_or(default_len);
        let length_origin = if max_length_step.is_some() {
            (dir.join(PREPROCESSOR_FILE), "tokenizer_processor.max_length")
        } else {
            (config_path.clone(), "tokenizer_max_length")
        };
        check_range(&length_origin.0, length_origin.1, max_length, 1..=MAX_PROMPT_TOKENS)?;
        let tokenizer_path = tokenizer.map(Path::to_path_buf).unwrap_or_else(|| dir.join(TOKENIZER_FILE));
        let tokenizer = if tokenizer_path.is_file() {
            Some(prompt_tokenizer(&tokenizer_path, max_length)?)
        } else if tokenizer.is_some() {
            return Err(PolicyError::checkpoint(&tokenizer_path, "tokenizer file not found"));
        } else {
            tracing::warn!(dir = %dir.display(), "no {TOKENIZER_FILE}: only pre-tokenised instructions are accepted");
            None
        };
        let pad_id = tokenizer.as_ref().and_then(|t| t.token_to_id(PAD_TOKEN)).unwrap_or(0);

        let state_dim = config.feature("STATE").and_then(|f| f.shape.first().copied());
        if let Some(d) = state_dim
            && d > config.max_state_dim
        {
            return Err(PolicyError::checkpoint(
                &config_path,
                format!("state dim {d} exceeds max_state_dim {}", config.max_state_dim),
            ));
        }
        let action_dim = config
            .output_features
            .iter()
            .find(|(k, _)| k == ACTION_KEY)
            .and_then(|(_, f)| f.shape.first().copied())
            .ok_or_else(|| PolicyError::checkpoint(&config_path, "output_features has no `action` shape"))?;
        if action_dim > config.max_action_dim {
            return Err(PolicyError::checkpoint(
                &config_path,
                format!("action dim {action_dim} exceeds max_action_dim {}", config.max_action_dim),
            ));
        }
        let side = model.vision_config().image_size;
        let cameras = camera_keys
            .iter()
            .map(|k| CameraSpec {
                name: k.strip_prefix(IMAGE_FEATURE_PREFIX).unwrap_or(k).to_string(),
                height: side,
                width: side,
                required: false,
            })
            .collect();
        let family = match variant {
            Variant::Pi0 => Family::Pi0,
            Variant::Pi05 => Family::Pi05,
        };
        let spec = match &a4a {
            // Stage one: no robot state or actions; the native features describe stage two.
            Some(block) => PolicySpec {
                family,
                stage: Stage::Affordance,
                cameras,
                state_dim: None,
                action_dim: 0,
                action_names: Vec::new(),
                chunk_size: 0,
                history_frames: 0,
                num_steps: Some(config.num_inference_steps),
                noise_shape: Some(vec![interfaces.chunk, interfaces.action_dim]),
                affordance: Some(block.spec()),
                needs_instruction: true,
                normalized: true,
                unnorm_keys: Vec::new(),
                default_unnorm_key: None,
                dtype: model.precision().name().into(),
            },
            None => PolicySpec {
                family,
                stage: Stage::Action,
                cameras,
                state_dim: Some(state_dim.unwrap_or(0)).filter(|&d| d > 0),
                action_dim,
                action_names: config.action_feature_names.clone().filter(|n| n.len() == action_dim).unwrap_or_default(),
                chunk_size: config.chunk_size,
                history_frames: 0,
                num_steps: Some(config.num_inference_steps),
                noise_shape: Some(vec![config.chunk_size, config.max_action_dim]),
                affordance: None,
                needs_instruction: true,
                normalized: normalizer.covers(STATE_KEY) || unnormalizer.covers(ACTION_KEY),
                unnorm_keys: Vec::new(),
                default_unnorm_key: None,
                dtype: model.precision().name().into(),
            },
        };
        Ok(Pi0Policy {
            spec,
            config,
            model,
            tokenizer,
            pad_id,
            max_length,
            normalizer,
            unnormalizer,
            a4a,
            device: device.clone(),
        })
    }

    /// The network (for parity tests of intermediate tensors).
    pub fn model(&self) -> &Pi0Model {
        &self.model
    }

    /// The parsed `config.json`.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// Prompt length the tokenizer pads/truncates to.
    pub fn max_length(&self) -> usize {
        self.max_length
    }

    /// Stacks prepared jobs of one batch key into model inputs. Public for parity tests.
    pub fn batch_inputs(&self, batch: &[&Prepared]) -> Result<BatchInputs> {
        let jobs: Vec<&Job> = batch.iter().map(|p| p.get::<Job>()).collect::<Result<_>>()?;
        let Some(first) = jobs.first() else { return Err(PolicyError::Internal("empty batch".into())) };
        let b_sz = jobs.len();
        let dev = &self.device;
        let side = self.model.vision_config().image_size;
        let mut images = Vec::with_capacity(first.images.len());
        for cam in 0..first.images.len() {
            let mut data = Vec::with_capacity(b_sz * 3 * side * side);
            for j in &jobs {
                let img =
                    j.images.get(cam).ok_or_else(|| PolicyError::Internal("jobs with different cameras".into()))?;
                data.extend_from_slice(img);
            }
            images.push(Tensor::from_vec(data, (b_sz, 3, side, side), dev)?);
        }
        // Trailing padding is dropped: masked keys contribute exactly 0 after the softmax and do
        // not move any position, so the result equals lerobot's fixed-length prompt.
        let seq_len = jobs.iter().map(|j| j.mask.iter().rposition(|&m| m).map_or(0, |p| p + 1)).max().unwrap_or(0);
        let mut tokens = Vec::with_capacity(b_sz * seq_len);
        let mut lang_mask = Vec::with_capacity(b_sz);
        for j in &jobs {
            let n = j.tokens.len().min(seq_len);
            tokens.extend_from_slice(&j.tokens[..n]);
            tokens.extend(std::iter::repeat_n(self.pad_id, seq_len - n));
            lang_mask.push(j.mask[..n].iter().copied().chain(std::iter::repeat_n(false, seq_len - n)).collect());
        }
        let tokens = Tensor::from_vec(tokens, (b_sz, seq_len), dev)?;
        let state_rows = || -> Result<Tensor> {
            let data: Vec<f32> = jobs.iter().flat_map(|j| j.state.iter().copied()).collect();
            Ok(Tensor::from_vec(data, (b_sz, self.model.max_state_dim()), dev)?)
        };
        let (state, points) = match (self.model.variant(), &self.a4a) {
            (Variant::Pi0, _) => (Some(state_rows()?), None),
            (Variant::Pi05, Some(_)) => (None, Some(state_rows()?)),
            (Variant::Pi05, None) => (None, None),
        };
        let noise: Vec<f32> = jobs.iter().flat_map(|j| j.noise.iter().copied()).collect();
        let noise = Tensor::from_vec(noise, (b_sz, self.model.chunk_size(), self.model.max_action_dim()), dev)?;
        let items: Vec<Option<&ItemGuidance>> = jobs.iter().map(|j| j.guidance.as_ref()).collect();
        let guidance = BatchGuidance::stack(&items, self.model.chunk_size(), self.model.max_action_dim(), dev)?;
        Ok(BatchInputs { images, tokens, lang_mask, state, points, noise, num_steps: first.num_steps, guidance })
    }

    /// Normalised actions `[B, chunk, max_action_dim]` for stacked inputs (stage one: normalised
    /// residuals `[B, H, N·3]`).
    pub fn run(&self, inputs: &BatchInputs) -> Result<Tensor> {
        let mut prefix = self.model.embed_prefix(&inputs.images, &inputs.tokens)?;
        if let Some(points) = &inputs.points {
            prefix = Tensor::cat(&[&prefix, &self.model.embed_point_token(points)?], 1)?;
        }
        let pad = inputs.prefix_pad(self.model.vision_config().num_patches());
        let cache = self.model.prefill(&prefix, &pad)?;
        self.model.sample_guided(
            &cache,
            &inputs.noise,
            inputs.state.as_ref(),
            inputs.num_steps,
            inputs.guidance.as_ref(),
        )
    }

    fn tokenize(&self, text: &str) -> Result<(Vec<u32>, Vec<bool>)> {
        let Some(tok) = &self.tokenizer else {
            return Err(PolicyError::invalid(
                "observation.instruction",
                "the model directory has no tokenizer.json; send pre-tokenised ids",
            ));
        };
        let enc = crate::checkpoint::encode(tok, text, true)?;
        let mut ids = enc.get_ids().to_vec();
        ids.truncate(self.max_length);
        let mask = vec![true; ids.len()];
        Ok((ids, mask))
    }

    fn image(&self, req: &Request, name: &str) -> Result<Option<Vec<f32>>> {
        let Some(img) = req.observation.image(name) else { return Ok(None) };
        let side = self.model.vision_config().image_size;
        let chw = preprocess::hwc_to_chw(&img.to_f32(), img.height, img.width, 3);
        let chw = if (img.height, img.width) == (side, side) {
            chw
        } else {
            preprocess::resize_with_pad(&chw, 3, img.height, img.width, side, side)
        };
        // SigLIP range (§2.2 step 4).
        Ok(Some(chw.into_iter().map(|v| v * 2.0 - 1.0).collect()))
    }
}

impl Pi0Policy {
    /// Prompt ids and mask: pre-tokenised ids as they are, text through `template` and the
    /// tokenizer; ids outside the vocabulary are refused.
    fn prompt(&self, req: &Request, template: impl Fn(&str) -> String) -> Result<(Vec<u32>, Vec<bool>)> {
        let vocab = self.model.vocab_size();
        let (tokens, mask) = match &req.observation.instruction {
            Instruction::Tokens { ids, .. } if ids.len() > self.max_length => {
                return Err(PolicyError::invalid(
                    "observation.instruction.tokens",
                    format!("{} tokens exceeds the model's max_length of {}", ids.len(), self.max_length),
                ));
            }
            Instruction::Tokens { ids, mask } => {
                let tokens = ids
                    .iter()
                    .enumerate()
                    .map(|(i, &id)| {
                        u32::try_from(id).ok().filter(|&v| (v as usize) < vocab).ok_or_else(|| {
                            PolicyError::invalid(
                                format!("observation.instruction.tokens[{i}]"),
                                format!("{id} is outside the vocabulary of {vocab}"),
                            )
                        })
                    })
                    .collect::<Result<Vec<u32>>>()?;
                (tokens, mask.clone())
            }
            Instruction::Text(text) => self.tokenize(&template(text))?,
            Instruction::None => {
                return Err(PolicyError::invalid("observation.instruction", "the model needs an instruction"));
            }
        };
        if let Some(i) = tokens.iter().position(|&t| t as usize >= vocab) {
            return Err(PolicyError::Tokenizer(format!(
                "token id {} at {i} is outside the model's vocabulary of {vocab}",
                tokens[i]
            )));
        }
        Ok((tokens, mask))
    }

    /// The request's explicit noise or seeded noise of the model's shape, and the Euler steps.
    fn noise_and_steps(&self, req: &Request) -> (Vec<f32>, usize) {
        let n_noise = self.model.chunk_size() * self.model.max_action_dim();
        let noise = match &req.sampling.noise {
            Some(n) => n.values.clone(),
            None => crate::sampling::gaussian(req.sampling.seed, n_noise),
        };
        (noise, req.sampling.num_steps.unwrap_or(self.config.num_inference_steps))
    }

    /// The sampler's guidance inputs; a prefix in robot units is normalised with the
    /// checkpoint's action statistics (the inverse of the postprocessor).
    fn item_guidance(&self, g: &Guidance) -> Result<ItemGuidance> {
        let mut prefix = g.prefix.clone();
        if g.space == ActionSpace::Robot {
            self.unnormalizer.normalize(ACTION_KEY, &mut prefix)?;
        }
        let (chunk, width) = (self.model.chunk_size(), self.model.max_action_dim());
        Ok(ItemGuidance::new(g, &prefix, self.spec.action_dim, chunk, width))
    }

    /// Stage one: the point state takes the state's place (π0) or becomes a prefix token
    /// (π0.5); the robot state, if sent, is ignored.
    fn prepare_points(
        &self,
        req: &Request,
        block: &A4aConfig,
        images: Vec<Vec<f32>>,
        present_bits: u64,
    ) -> Result<Prepared> {
        let query = req.points.clone().ok_or_else(|| PolicyError::invalid("query", "missing"))?;
        let state = affordance::encode_point_state(&query, &block.point_stats);
        let (tokens, mask) = self.prompt(req, |text| match self.model.variant() {
            Variant::Pi0 => {
                if text.ends_with('\n') {
                    text.to_string()
                } else {
                    format!("{text}\n")
                }
            }
            Variant::Pi05 => pi05_affordance_prompt(text),
        })?;
        let (noise, num_steps) = self.noise_and_steps(req);
        let key = BatchKey(vec![present_bits, num_steps as u64]);
        Ok(Prepared::new(
            key,
            Job { images, tokens, mask, state, noise, num_steps, points: Some(query), guidance: None },
        ))
    }
}

impl Policy for Pi0Policy {
    fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    fn prompt_limit(&self) -> Option<PromptLimit> {
        // The reference tokenizer truncates (and pads) to `max_length`.
        Some(PromptLimit { max_tokens: self.max_length, truncates: true })
    }

    fn prepare(&self, req: &Request) -> Result<Prepared> {
        self.spec.validate(req)?;
        let mut images = Vec::new();
        let mut present_bits = 0u64;
        for (i, cam) in self.spec.cameras.iter().enumerate() {
            if let Some(img) = self.image(req, &cam.name)? {
                images.push(img);
                present_bits |= 1 << i;
            }
        }
        if images.is_empty() {
            let names: Vec<&str> = self.spec.cameras.iter().map(|c| c.name.as_str()).collect();
            return Err(PolicyError::invalid(
                "observation.images",
                format!("no camera given; the model reads {names:?}"),
            ));
        }

        if let Some(block) = &self.a4a {
            return self.prepare_points(req, block, images, present_bits);
        }
        let mut state = req.observation.state.clone().unwrap_or_default();
        if let Some(d) = self.normalizer.dim(STATE_KEY)
            && d != state.len()
        {
            return Err(PolicyError::invalid(
                "observation.state",
                format!("{} values, the statistics have {d}", state.len()),
            ));
        }
        self.normalizer.normalize(STATE_KEY, &mut state)?;

        let (tokens, mask) = self.prompt(req, |text| match self.model.variant() {
            // `Pi0NewLineProcessor`: the prompt ends with exactly one added newline.
            Variant::Pi0 => {
                if text.ends_with('\n') {
                    text.to_string()
                } else {
                    format!("{text}\n")
                }
            }
            Variant::Pi05 => pi05_prompt(text, &state),
        })?;
        if self.model.variant() == Variant::Pi0 {
            state.resize(self.model.max_state_dim(), 0.0);
        } else {
            state.clear();
        }
        let (noise, num_steps) = self.noise_and_steps(req);
        let guidance = req.guidance.as_ref().map(|g| self.item_guidance(g)).transpose()?;
        let key = BatchKey(vec![present_bits, num_steps as u64]);
        Ok(Prepared::new(key, Job { images, tokens, mask, state, noise, num_steps, points: None, guidance }))
    }

    fn forward(&self, batch: &[&Prepared], events: &mut dyn EventSink) -> Result<Vec<Output>> {
        let Some(first) = batch.first() else { return Ok(Vec::new()) };
        if batch.iter().any(|p| p.batch_key() != first.batch_key()) {
            return Err(PolicyError::Internal("a batch mixes jobs of different batch keys".into()));
        }
        let inputs = self.batch_inputs(batch)?;
        let actions = self.run(&inputs)?;
        if let Some(block) = &self.a4a {
            let residuals = actions.flatten_from(1)?.to_dtype(DType::F32)?.to_vec2::<f32>()?;
            return batch
                .iter()
                .zip(&residuals)
                .map(|(p, r)| {
                    let query =
                        p.get::<Job>()?.points.as_ref().ok_or_else(|| {
                            PolicyError::Internal("a prepared stage-one job has no query points".into())
                        })?;
                    Ok(Output::Tracks(affordance::decode_tracks(query, r, &block.residual_stats)?))
                })
                .collect();
        }
        let dim = self.spec.action_dim;
        let chunk = self.config.chunk_size;
        let actions = actions.narrow(2, 0, dim)?.to_dtype(DType::F32)?.contiguous()?.to_vec3::<f32>()?;
        let mut outputs = Vec::with_capacity(batch.len());
        for (item, rows) in actions.into_iter().enumerate() {
            let mut values: Vec<f32> = rows.into_iter().flatten().collect();
            self.unnormalizer.unnormalize(ACTION_KEY, &mut values)?;
            let chunk_out = ActionChunk { steps: chunk, dim, values, tokens: None };
            for index in 0..chunk {
                events.emit(Event::Step { item, index, action: chunk_out.step(index).to_vec(), tokens: None });
            }
            outputs.push(Output::Actions(chunk_out));
        }
        Ok(outputs)
    }
}

/// Processor file `file` of `dir` if it exists; refused when it enables `relative_step` (the
/// relative-action steps, which a4a does not implement).
fn read_pipeline(dir: &Path, file: &str, relative_step: &str) -> Result<Option<Pipeline>> {
    if !dir.join(file).is_file() {
        return Ok(None);
    }
    let pipeline = Pipeline::read(dir, file)?;
    if pipeline.enabled(relative_step) {
        return Err(PolicyError::checkpoint(dir.join(file), "relative actions are not supported"));
    }
    Ok(Some(pipeline))
}
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_bins_follow_digitize() {
        assert_eq!(discretize_state(-1.5), -1);
        assert_eq!(discretize_state(-1.0), 0);
        assert_eq!(discretize_state(0.0), 128);
        assert_eq!(discretize_state(1.0 - 1.0 / 128.0), 255);
        assert_eq!(discretize_state(3.0), 255);
        assert_eq!(
            pi05_prompt("  pick_up\nthe cube ", &[0.0, -2.0]),
            "Task: pick up the cube, State: 128 -1;\nAction: "
        );
    }

    #[test]
    fn torch_linspace_and_time_embedding() {
        let l = linspace01(5);
        assert_eq!(l, vec![0.0, 0.25, 0.5, 0.75, 1.0]);
        let e = sinusoidal_time_embedding(1.0, 8, 4e-3, 4.0);
        assert_eq!(e.len(), 8);
        // frac 0 → period 4e-3 → sin(2π/4e-3) and cos(…); frac 1 → period 4.
        assert!((e[3] - (std::f64::consts::PI / 2.0).sin() as f32).abs() < 1e-6);
        assert!((e[7] - (std::f64::consts::PI / 2.0).cos() as f32).abs() < 1e-6);
    }
}
