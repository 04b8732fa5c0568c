//! Octo 1.5 (octo-small-1.5, octo-base-1.5 and finetunes with the diffusion head) as a
//! [`Policy`], loaded from the directory as published: `config.json`,
//! `dataset_statistics.json`, `<step>/default/checkpoint` (Flax msgpack, read by `flax.rs`) and a
//! T5 `tokenizer.json` (Octo itself downloads t5-base's; place it in the directory or pass
//! `LoadOptions::tokenizer`). A `model.safetensors` written by `a4a-server convert` (same keys)
//! is used instead of the msgpack when present.
//!
//! - **History.** The window of W frames (2 for Octo 1.5) arrives in the request: the current
//!   frame in `Observation::images`, up to W−1 earlier frames in `Observation::history`, oldest
//!   first. Missing history is padded at the front and masked with `timestep_pad_mask`, as
//!   octo's `HistoryWrapper` does at the start of an episode; a camera missing from one frame is
//!   masked in that frame only (`pad_mask_dict`). The server keeps no per-robot state.
//! - **Goals.** Goal images are the optional cameras `goal_<camera>`; a request needs an
//!   instruction, a goal image, or both.
//! - **Noise.** `Sampling::noise` has shape `[steps + 1, action_horizon, action_dim]`: x_T, then
//!   the draw of every reverse step (the last one only feeds dimensions masked out by a shorter
//!   embodiment). `num_steps` re-derives the cosine schedule for that many steps, as octo does
//!   for `diffusion_steps`.
//! - **Instruction cache.** T5 runs once per distinct token sequence: [`InstructionCache`], a
//!   bounded LRU owned by the policy, looked up on the model thread in `forward`, where the
//!   encoder runs batched over the misses. The lock is held while misses are encoded, so even
//!   concurrent forwards never encode one instruction twice; the model itself stays stateless.
//! - **Stage one.** A config.json with an `a4a` block is a stage-one (affordance) checkpoint:
//!   the point state enters as the `obs_points` token, `heads_points` denoises `[H, N·3]`
//!   normalised residuals (noise `[steps + 1, H, N·3]`), and the output is point tracks.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, IndexOp, Tensor};
use serde::Deserialize;
use serde_json::Value;
use tokenizers::Tokenizer;

use crate::affordance::{self, A4aConfig};
use crate::checkpoint::{Weights, check_range, read_json};
use crate::error::{PolicyError, Result};
use crate::nn::octo::{ModelConfig, ModuleSpec, OctoConfig, OctoInputs, OctoModel, stem_pixels};
use crate::policies::LoadOptions;
use crate::policy::{
    ActionChunk, BatchKey, CameraSpec, Event, EventSink, Family, Image, Instruction, MAX_CHUNK_SIZE, MAX_NUM_STEPS,
    MAX_PROMPT_TOKENS, Output, Pixels, PointQuery, Policy, PolicySpec, Prepared, PromptLimit, Request, Stage,
};

/// Observation window when config.json does not say (Octo 1.5 was trained with 2).
pub const DEFAULT_WINDOW: usize = 2;
/// Instruction tokens when config.json does not say (`text_processor` max_length).
pub const DEFAULT_TEXT_TOKENS: usize = 16;
/// Distinct instructions whose T5 encodings are kept (16 × 768 floats each for t5-base).
pub const INSTRUCTION_CACHE_CAPACITY: usize = 256;
/// Camera-name prefix of goal images.
pub const GOAL_PREFIX: &str = "goal_";
/// Image sizes of the released models' cameras, when config.json has no `resize_size`.
const DEFAULT_SIZES: [(&str, (usize, usize)); 2] = [("primary", (256, 256)), ("wrist", (128, 128))];

/// config.json of an Octo checkpoint directory (the keys inference reads).
#[derive(Debug, Clone, Deserialize)]
pub struct DirConfig {
    /// The network.
    pub model: ModelConfig,
    /// Observation window.
    #[serde(default)]
    pub window_size: Option<usize>,
    /// The tokenizer settings (`HFTokenizer`).
    #[serde(default)]
    pub text_processor: Option<ModuleSpec>,
    /// Data settings: image sizes, window, normalisation type.
    #[serde(default)]
    pub dataset_kwargs: Option<Value>,
}

/// How actions were normalised in training (`NormalizationType`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Normalization {
    /// `(a - mean) / std`.
    Normal,
    /// `2 (a - p01) / (p99 - p01) - 1`.
    Bounds,
}

/// Everything [`load`] derives from config.json.
#[derive(Debug, Clone)]
pub struct Settings {
    /// The network configuration.
    pub model: OctoConfig,
    /// Observation window W.
    pub window: usize,
    /// (height, width) per image tokenizer.
    pub image_sizes: Vec<(usize, usize)>,
    /// Instruction tokens.
    pub text_tokens: usize,
    /// Action normalisation.
    pub normalization: Normalization,
}

impl DirConfig {
    /// Reads config.json.
    pub fn read(path: &Path) -> Result<Self> {
        read_json(path)
    }

    /// Resolves and checks the settings; errors name `path`.
    pub fn settings(&self, path: &Path) -> Result<Settings> {
        let err = |r: String| PolicyError::checkpoint(path, r);
        let model = OctoConfig::from_model(&self.model).map_err(|r| err(format!("model: {r}")))?;
        // Zero steps would return the noise; huge values make the warm-up never end.
        let head = format!("model.heads.{}.kwargs", model.head.name);
        check_range(path, &format!("{head}.diffusion_steps"), model.head.diffusion_steps, 1..=MAX_NUM_STEPS)?;
        check_range(path, &format!("{head}.action_horizon"), model.head.action_horizon, 1..=MAX_CHUNK_SIZE)?;
        let ds = self.dataset_kwargs.clone().unwrap_or(Value::Null);
        let window = self
            .window_size
            .or_else(|| ds.pointer("/traj_transform_kwargs/window_size").and_then(Value::as_u64).map(|w| w as usize))
            .unwrap_or(DEFAULT_WINDOW);
        if window == 0 || window > model.max_horizon {
            return Err(err(format!("window_size {window} is outside 1..={}", model.max_horizon)));
        }
        let sizes = ds.pointer("/frame_transform_kwargs/resize_size");
        let image_sizes = model
            .image_tokenizers
            .iter()
            .map(|t| {
                let v = sizes.and_then(|s| s.get(&t.name));
                match v.and_then(Value::as_array).map(|a| a.iter().filter_map(Value::as_u64).collect::<Vec<_>>()) {
                    Some(hw) if hw.len() == 2 => Ok((hw[0] as usize, hw[1] as usize)),
                    _ => DEFAULT_SIZES.iter().find(|(n, _)| *n == t.name).map(|(_, s)| *s).ok_or_else(|| {
                        err(format!("dataset_kwargs.frame_transform_kwargs.resize_size has no size for {:?}", t.name))
                    }),
                }
            })
            .collect::<Result<Vec<_>>>()?;
        let text_tokens = self
            .text_processor
            .as_ref()
            .and_then(|tp| tp.kwargs.get("tokenizer_kwargs"))
            .and_then(|k| k.get("max_length"))
            .and_then(Value::as_u64)
            .map_or(DEFAULT_TEXT_TOKENS, |n| n as usize);
        check_range(path, "text_processor.kwargs.tokenizer_kwargs.max_length", text_tokens, 1..=MAX_PROMPT_TOKENS)?;
        let normalization = match ds.get("action_proprio_normalization_type").and_then(Value::as_str) {
            None | Some("normal") => Normalization::Normal,
            Some("bounds") => Normalization::Bounds,
            Some(other) => return Err(err(format!("unsupported action_proprio_normalization_type {other:?}"))),
        };
        Ok(Settings { model, window, image_sizes, text_tokens, normalization })
    }
}

/// Action statistics of one dataset (`dataset_statistics.json` → `action`), as float32.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionStats {
    /// Mean.
    pub mean: Vec<f32>,
    /// Standard deviation.
    pub std: Vec<f32>,
    /// 1st percentile.
    pub p01: Vec<f32>,
    /// 99th percentile.
    pub p99: Vec<f32>,
    /// Dimensions that were normalised (the gripper usually is not).
    pub mask: Vec<bool>,
}

impl ActionStats {
    fn parse(v: &Value) -> std::result::Result<Self, String> {
        let floats = |k: &str, required: bool| -> std::result::Result<Vec<f32>, String> {
            match v.get(k) {
                Some(Value::Array(a)) => {
                    a.iter().map(|x| x.as_f64().map(|f| f as f32).ok_or(format!("{k}: not a number"))).collect()
                }
                None if !required => Ok(Vec::new()),
                _ => Err(format!("{k}: missing or not a list")),
            }
        };
        let mean = floats("mean", true)?;
        let std = floats("std", true)?;
        let p01 = floats("p01", false)?;
        let p99 = floats("p99", false)?;
        let mask = match v.get("mask") {
            Some(Value::Array(a)) => a
                .iter()
                .map(|x| x.as_bool().ok_or("mask: not a bool".to_string()))
                .collect::<std::result::Result<_, _>>()?,
            None => vec![true; mean.len()],
            Some(_) => return Err("mask: not a list".into()),
        };
        if std.len() != mean.len()
            || mask.len() != mean.len()
            || (!p01.is_empty() && p01.len() != mean.len())
            || (!p99.is_empty() && p99.len() != mean.len())
        {
            return Err(format!("lengths differ (mean {}, std {}, mask {})", mean.len(), std.len(), mask.len()));
        }
        // JSON cannot hold NaN, but values beyond f32 become infinities here.
        for (k, values) in [("mean", &mean), ("std", &std), ("p01", &p01), ("p99", &p99)] {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(format!("{k}[{i}]: {} is not finite in float32", values[i]));
            }
        }
        if let Some(i) = std.iter().position(|&s| s < 0.0) {
            return Err(format!("std[{i}]: {} is negative", std[i]));
        }
        if let Some(i) = p01.iter().zip(&p99).position(|(lo, hi)| lo > hi) {
            return Err(format!("p01[{i}]: {} is above p99[{i}] = {}", p01[i], p99[i]));
        }
        Ok(ActionStats { mean, std, p01, p99, mask })
    }

    /// Dimensions of the robot's action (`len(mask)`).
    pub fn dim(&self) -> usize {
        self.mask.len()
    }

    /// Un-normalises one action (`OctoModel.sample_actions`): truncates to `dim()` and maps the
    /// masked-in dims back to robot units.
    pub fn unnormalize(&self, action: &[f32], how: Normalization) -> Vec<f32> {
        (0..self.dim())
            .map(|j| {
                let a = action[j];
                if !self.mask[j] {
                    return a;
                }
                match how {
                    Normalization::Normal => a * self.std[j] + self.mean[j],
                    Normalization::Bounds => (a + 1.0) * (self.p99[j] - self.p01[j]) / 2.0 + self.p01[j],
                }
            })
            .collect()
    }
}

/// Reads `dataset_statistics.json`: `{dataset: {"action": {...}}}`, or one dataset's
/// `{"action": {...}}` (finetuned checkpoints), which is listed as `default`.
pub fn read_statistics(path: &Path) -> Result<BTreeMap<String, Arc<ActionStats>>> {
    let v: Value = read_json(path)?;
    let err = |r: String| PolicyError::checkpoint(path, r);
    let obj = v.as_object().ok_or_else(|| err("not a JSON object".into()))?;
    if let Some(action) = obj.get("action") {
        let s = ActionStats::parse(action).map_err(|r| err(format!("action.{r}")))?;
        return Ok(BTreeMap::from([("default".to_string(), Arc::new(s))]));
    }
    let mut out = BTreeMap::new();
    for (name, entry) in obj {
        let Some(action) = entry.get("action") else { continue };
        let s = ActionStats::parse(action).map_err(|r| err(format!("{name}.action.{r}")))?;
        out.insert(name.clone(), Arc::new(s));
    }
    Ok(out)
}

/// The key of an instruction: token ids and attention mask.
pub type TextKey = (Vec<u32>, Vec<u8>);

/// A bounded LRU of T5 encodings, keyed by token ids + mask.
pub struct InstructionCache {
    capacity: usize,
    state: Mutex<CacheState>,
    encoded: AtomicUsize,
}

#[derive(Default)]
struct CacheState {
    entries: HashMap<TextKey, (Tensor, u64)>,
    clock: u64,
}

impl InstructionCache {
    /// A cache holding at most `capacity` instructions (0 disables caching).
    pub fn new(capacity: usize) -> Self {
        InstructionCache { capacity, state: Mutex::new(CacheState::default()), encoded: AtomicUsize::new(0) }
    }

    /// How many instructions the text encoder has encoded so far.
    pub fn encoded(&self) -> usize {
        self.encoded.load(Ordering::Relaxed)
    }

    /// Instructions currently cached.
    pub fn len(&self) -> usize {
        self.state.lock().map(|s| s.entries.len()).unwrap_or(0)
    }

    /// Whether nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The encodings of `keys` in order; `encode` runs once on the distinct misses (a (n, L, d)
    /// tensor back).
    pub fn get_or_encode(
        &self,
        keys: &[&TextKey],
        encode: impl FnOnce(&[&TextKey]) -> Result<Tensor>,
    ) -> Result<Vec<Tensor>> {
        let mut st = self.state.lock().map_err(|_| PolicyError::Internal("instruction cache lock poisoned".into()))?;
        let mut misses: Vec<&TextKey> = Vec::new();
        for k in keys {
            if !st.entries.contains_key(*k) && !misses.contains(k) {
                misses.push(k);
            }
        }
        let mut fresh: HashMap<&TextKey, Tensor> = HashMap::new();
        if !misses.is_empty() {
            let enc = encode(&misses)?;
            self.encoded.fetch_add(misses.len(), Ordering::Relaxed);
            for (i, k) in misses.iter().enumerate() {
                fresh.insert(k, enc.i(i)?);
            }
        }
        st.clock += 1;
        let now = st.clock;
        let mut out = Vec::with_capacity(keys.len());
        for k in keys {
            let t = match st.entries.get_mut(*k) {
                Some((t, used)) => {
                    *used = now;
                    t.clone()
                }
                None => fresh.get(k).cloned().ok_or_else(|| PolicyError::Internal("instruction lost".into()))?,
            };
            out.push(t);
        }
        if self.capacity > 0 {
            for (k, t) in fresh {
                st.entries.insert(k.clone(), (t, now));
            }
            while st.entries.len() > self.capacity {
                let oldest = st.entries.iter().min_by_key(|(_, (_, used))| *used).map(|(k, _)| k.clone());
                match oldest {
                    Some(k) => st.entries.remove(&k),
                    None => break,
                };
            }
        }
        Ok(out)
    }
}

/// One prepared request.
struct Job {
    /// Per image tokenizer, per window slot: the frame (HWC u8) or `None` (masked).
    frames: Vec<Vec<Option<Vec<u8>>>>,
    /// Per image tokenizer: the goal frame, if given.
    goals: Vec<Option<Vec<u8>>>,
    /// Per window slot: false for padded history.
    timestep_pad: Vec<bool>,
    text: TextKey,
    text_present: bool,
    /// (steps + 1) × horizon × dim.
    noise: Vec<f32>,
    steps: usize,
    stats: Option<Arc<ActionStats>>,
    /// Stage one: the query and its point state.
    points: Option<(PointQuery, Vec<f32>)>,
}

/// Per-batch diagnostics parity tests compare with the reference.
#[derive(Debug, Clone)]
pub struct Diagnostics {
    /// (B, L_text, d_t5) T5 outputs.
    pub text_hidden: Tensor,
    /// (B, L, L) u8 attention mask.
    pub attention_mask: Tensor,
    /// (B, D) readout embedding of the last window step.
    pub readout: Tensor,
    /// (B, horizon, action_dim) eps of the score network at t = steps − 1 on x_T.
    pub eps_first_step: Tensor,
    /// Per job: horizon × action_dim normalised actions.
    pub normalized: Vec<Vec<f32>>,
}

/// Octo behind the [`Policy`] trait.
pub struct OctoPolicy {
    model: OctoModel,
    settings: Settings,
    tokenizer: Tokenizer,
    pad_id: u32,
    stats: BTreeMap<String, Arc<ActionStats>>,
    spec: PolicySpec,
    cache: InstructionCache,
    /// Stage one: the `a4a` block.
    a4a: Option<A4aConfig>,
    device: Device,
}

/// Loads an Octo checkpoint directory.
pub fn load(dir: &Path, opts: &LoadOptions) -> Result<OctoPolicy> {
    let config_path = dir.join("config.json");
    let mut settings = DirConfig::read(&config_path)?.settings(&config_path)?;
    let a4a = A4aConfig::read(&config_path)?;
    if let Some(block) = &a4a {
        settings.model = settings.model.with_points(block.point_state_len(), block.horizon, block.residual_dim());
    }
    // `a4a-server convert` output (same keys, mmap) or the published Flax msgpack.
    let converted = dir.join("model.safetensors");
    let (ckpt, weights) = if converted.is_file() {
        (converted.clone(), Weights::open(std::slice::from_ref(&converted))?)
    } else {
        let ckpt = crate::flax::latest_checkpoint(dir)?;
        let weights = crate::flax::weights(&ckpt, &opts.device)?;
        (ckpt, weights)
    };
    let model = build_model(&settings, &weights, &ckpt, &opts.device)?;
    let tokenizer_path = opts.tokenizer.clone().unwrap_or_else(|| dir.join("tokenizer.json"));
    let stats_path = dir.join("dataset_statistics.json");
    let stats = if stats_path.is_file() { read_statistics(&stats_path)? } else { BTreeMap::new() };
    match a4a {
        Some(block) => OctoPolicy::new_stage_one(model, settings, &tokenizer_path, block, &opts.device),
        None => OctoPolicy::new(model, settings, &tokenizer_path, stats, opts.unnorm_key.clone(), &opts.device),
    }
}

/// Builds the network from `weights` and checks that every parameter was used.
pub fn build_model(settings: &Settings, weights: &Arc<Weights>, origin: &Path, device: &Device) -> Result<OctoModel> {
    let vb = weights.var_builder(DType::F32, device);
    let model = OctoModel::new(&settings.model, &settings.image_sizes, vb)
        .map_err(|e| PolicyError::checkpoint(origin, e.to_string()))?;
    let consumed = weights.consumed();
    let unused: Vec<String> = weights.keys().into_iter().filter(|k| !consumed.contains(k)).collect();
    if !unused.is_empty() {
        return Err(PolicyError::checkpoint(
            origin,
            format!(
                "{} parameters the configured model does not use, e.g. {:?}",
                unused.len(),
                &unused[..unused.len().min(3)]
            ),
        ));
    }
    Ok(model)
}

fn to_rgb8(img: &Image) -> Vec<u8> {
    match &img.pixels {
        Pixels::Rgb8(v) => v.clone(),
        Pixels::F32(v) => v.iter().map(|x| (x * 255.0).round().clamp(0.0, 255.0) as u8).collect(),
    }
}

impl OctoPolicy {
    /// Assembles the policy from its parts (`load` reads them from a directory).
    pub fn new(
        model: OctoModel,
        settings: Settings,
        tokenizer_path: &Path,
        stats: BTreeMap<String, Arc<ActionStats>>,
        unnorm_key: Option<String>,
        device: &Device,
    ) -> Result<Self> {
        if settings.text_tokens != model.text_tokens() {
            return Err(PolicyError::checkpoint(
                tokenizer_path,
                format!(
                    "text_processor max_length {} but the model has {} language positions",
                    settings.text_tokens,
                    model.text_tokens()
                ),
            ));
        }
        let tokenizer = load_tokenizer(tokenizer_path, settings.text_tokens)?;
        let pad_id = tokenizer.token_to_id("<pad>").unwrap_or(0);
        let head = &settings.model.head;
        if let Some((name, s)) = stats.iter().find(|(_, s)| s.dim() > head.action_dim) {
            return Err(PolicyError::checkpoint(
                tokenizer_path.with_file_name("dataset_statistics.json"),
                format!("{name}: {} action dims, the head predicts {}", s.dim(), head.action_dim),
            ));
        }
        let default_unnorm_key = match unnorm_key {
            Some(k) if !stats.contains_key(&k) => {
                return Err(PolicyError::invalid(
                    "unnorm_key",
                    format!("unknown key {k:?}; the model has {:?}", stats.keys().collect::<Vec<_>>()),
                ));
            }
            Some(k) => Some(k),
            None if stats.len() == 1 => stats.keys().next().cloned(),
            None => None,
        };
        let mut cameras = Vec::new();
        for (i, (tok, &(h, w))) in settings.model.image_tokenizers.iter().zip(&settings.image_sizes).enumerate() {
            cameras.push(CameraSpec { name: tok.name.clone(), height: h, width: w, required: i == 0 });
        }
        for (tok, &(h, w)) in settings.model.image_tokenizers.iter().zip(&settings.image_sizes) {
            if tok.goal_stack {
                cameras.push(CameraSpec {
                    name: format!("{GOAL_PREFIX}{}", tok.name),
                    height: h,
                    width: w,
                    required: false,
                });
            }
        }
        let spec = PolicySpec {
            family: Family::Octo,
            stage: Stage::Action,
            cameras,
            state_dim: None,
            action_dim: head.action_dim,
            action_names: Vec::new(),
            chunk_size: head.action_horizon,
            history_frames: settings.window - 1,
            num_steps: Some(head.diffusion_steps),
            noise_shape: Some(vec![head.diffusion_steps + 1, head.action_horizon, head.action_dim]),
            affordance: None,
            needs_instruction: false,
            normalized: !stats.is_empty(),
            unnorm_keys: stats.keys().cloned().collect(),
            default_unnorm_key,
            dtype: "f32".into(),
        };
        Ok(OctoPolicy {
            model,
            settings,
            tokenizer,
            pad_id,
            stats,
            spec,
            cache: InstructionCache::new(INSTRUCTION_CACHE_CAPACITY),
            a4a: None,
            device: device.clone(),
        })
    }

    /// A stage-one (affordance) policy: `settings.model` is the [`OctoConfig::with_points`]
    /// network; the robot's action statistics play no part.
    pub fn new_stage_one(
        model: OctoModel,
        settings: Settings,
        tokenizer_path: &Path,
        a4a: A4aConfig,
        device: &Device,
    ) -> Result<Self> {
        let mut policy = Self::new(model, settings, tokenizer_path, BTreeMap::new(), None, device)?;
        let spec = &mut policy.spec;
        spec.stage = Stage::Affordance;
        spec.action_dim = 0;
        spec.chunk_size = 0;
        spec.affordance = Some(a4a.spec());
        spec.normalized = true;
        policy.a4a = Some(a4a);
        Ok(policy)
    }

    /// Replaces the instruction cache (capacity 0 disables it).
    pub fn with_cache_capacity(mut self, capacity: usize) -> Self {
        self.cache = InstructionCache::new(capacity);
        self
    }

    /// The instruction cache (its `encoded()` counts T5 runs per instruction).
    pub fn cache(&self) -> &InstructionCache {
        &self.cache
    }

    /// The network.
    pub fn model(&self) -> &OctoModel {
        &self.model
    }

    /// Token ids and mask of an instruction, padded to the model's length.
    pub fn tokenize(&self, text: &str) -> Result<TextKey> {
        let enc = crate::checkpoint::encode(&self.tokenizer, text, true)?;
        let n = self.settings.text_tokens;
        let mut ids: Vec<u32> = enc.get_ids().iter().copied().take(n).collect();
        let mut mask = vec![1u8; ids.len()];
        ids.resize(n, self.pad_id);
        mask.resize(n, 0);
        Ok((ids, mask))
    }

    fn steps_of(&self, req: &Request) -> usize {
        req.sampling.num_steps.unwrap_or(self.settings.model.head.diffusion_steps)
    }

    fn job<'a>(&self, batch: &'a [&Prepared]) -> Result<Vec<&'a Job>> {
        batch.iter().map(|p| p.get::<Job>()).collect()
    }

    /// Runs a batch and returns the outputs with the intermediate values.
    pub fn forward_detailed(&self, batch: &[&Prepared]) -> Result<(Vec<Output>, Diagnostics)> {
        let jobs = self.job(batch)?;
        let Some(first) = jobs.first() else {
            return Err(PolicyError::Internal("empty batch".into()));
        };
        let b_sz = jobs.len();
        let w = self.settings.window;
        let dev = &self.device;
        let steps = first.steps;
        if jobs.iter().any(|j| j.steps != steps) {
            return Err(PolicyError::Internal("jobs with different step counts in one batch".into()));
        }
        let cfg = &self.settings.model;
        let mut images = Vec::new();
        let mut image_masks = Vec::new();
        for (i, tok) in cfg.image_tokenizers.iter().enumerate() {
            let (h, wd) = self.settings.image_sizes[i];
            let present = jobs.iter().any(|j| j.frames[i].iter().any(Option::is_some));
            if !present {
                images.push(None);
                image_masks.push(None);
                continue;
            }
            let zeros = vec![0u8; h * wd * 3];
            let frames: Vec<&[u8]> =
                jobs.iter().flat_map(|j| j.frames[i].iter().map(|f| f.as_deref().unwrap_or(&zeros))).collect();
            let goals: Vec<&[u8]> =
                jobs.iter().flat_map(|j| std::iter::repeat_n(j.goals[i].as_deref().unwrap_or(&zeros), w)).collect();
            images.push(Some(stem_pixels(&frames, tok.goal_stack.then_some(goals.as_slice()), h, wd, dev)?));
            let m: Vec<u8> = jobs.iter().flat_map(|j| j.frames[i].iter().map(|f| u8::from(f.is_some()))).collect();
            image_masks.push(Some(Tensor::from_vec(m, (b_sz, w), dev)?));
        }
        let tsm: Vec<u8> = jobs.iter().flat_map(|j| j.timestep_pad.iter().map(|&v| u8::from(v))).collect();
        let keys: Vec<&TextKey> = jobs.iter().map(|j| &j.text).collect();
        let hidden = self.cache.get_or_encode(&keys, |misses| {
            let n = self.settings.text_tokens;
            let ids: Vec<u32> = misses.iter().flat_map(|k| k.0.iter().copied()).collect();
            let mask: Vec<u8> = misses.iter().flat_map(|k| k.1.iter().copied()).collect();
            let ids = Tensor::from_vec(ids, (misses.len(), n), dev)?;
            let mask = Tensor::from_vec(mask, (misses.len(), n), dev)?;
            Ok(self.model.encode_text(&ids, &mask)?)
        })?;
        let text_hidden = Tensor::stack(&hidden, 0)?;
        let text_mask: Vec<u8> = jobs.iter().map(|j| u8::from(j.text_present)).collect();
        let points = match &self.a4a {
            Some(block) => {
                let n = block.point_state_len();
                let rows: Vec<f32> =
                    jobs.iter()
                        .map(|j| {
                            j.points.as_ref().map(|(_, s)| s.as_slice()).ok_or_else(|| {
                                PolicyError::Internal("a prepared stage-one job has no query points".into())
                            })
                        })
                        .collect::<Result<Vec<_>>>()?
                        .concat();
                Some(Tensor::from_vec(rows, (b_sz, n), dev)?)
            }
            None => None,
        };
        let inputs = OctoInputs {
            images,
            image_masks,
            timestep_pad_mask: Tensor::from_vec(tsm, (b_sz, w), dev)?,
            text_hidden: text_hidden.clone(),
            text_mask: Tensor::from_vec(text_mask, b_sz, dev)?,
            points,
        };
        let out = self.model.transformer(&inputs)?;
        let emb = out.readout.i((.., w - 1))?.contiguous()?;

        let head = &cfg.head;
        let a = head.action_horizon * head.action_dim;
        let noise: Vec<f32> = jobs.iter().flat_map(|j| j.noise.iter().copied()).collect();
        let noise = Tensor::from_vec(noise, (b_sz, steps + 1, a), dev)?;
        let keep: Vec<u8> = jobs
            .iter()
            .flat_map(|j| {
                let ead = j.stats.as_ref().map_or(head.action_dim, |s| s.dim());
                (0..a).map(move |k| u8::from(k % head.action_dim < ead))
            })
            .collect();
        let keep = Tensor::from_vec(keep, (b_sz, a), dev)?;
        crate::policy::check_stop()?;
        let actions = self.model.denoise(&emb, &noise, &keep, steps)?;
        let eps = self.model.score(&emb, &noise.i((.., 0))?.contiguous()?, steps - 1)?;
        let normalized = actions.to_dtype(DType::F32)?.to_vec2::<f32>()?;

        let mut outputs = Vec::with_capacity(b_sz);
        for (job, norm) in jobs.iter().zip(&normalized) {
            if let (Some(block), Some((query, _))) = (&self.a4a, &job.points) {
                outputs.push(Output::Tracks(affordance::decode_tracks(query, norm, &block.residual_stats)?));
                continue;
            }
            let (dim, values) = match &job.stats {
                Some(s) => (
                    s.dim(),
                    norm.chunks(head.action_dim)
                        .flat_map(|step| s.unnormalize(step, self.settings.normalization))
                        .collect(),
                ),
                None => (head.action_dim, norm.clone()),
            };
            outputs.push(Output::Actions(ActionChunk { steps: head.action_horizon, dim, values, tokens: None }));
        }
        let diagnostics = Diagnostics {
            text_hidden,
            attention_mask: out.attention_mask,
            readout: emb,
            eps_first_step: eps.reshape((b_sz, head.action_horizon, head.action_dim))?,
            normalized,
        };
        Ok((outputs, diagnostics))
    }
}

fn load_tokenizer(path: &Path, max_length: usize) -> Result<Tokenizer> {
    if !path.is_file() {
        return Err(PolicyError::checkpoint(
            path,
            "missing: Octo needs the T5 tokenizer.json of its text encoder (t5-base for the released models) \
             in the model directory, or a path given as the tokenizer option",
        ));
    }
    let mut tok = crate::checkpoint::read_tokenizer(path)?;
    tok.with_padding(None);
    tok.with_truncation(Some(tokenizers::TruncationParams { max_length, ..Default::default() }))
        .map_err(|e| PolicyError::checkpoint(path, e.to_string()))?;
    Ok(tok)
}

impl Policy for OctoPolicy {
    fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    fn prompt_limit(&self) -> Option<PromptLimit> {
        // The T5 tokenizer truncates to the text processor's max_length, as Octo's does.
        Some(PromptLimit { max_tokens: self.settings.text_tokens, truncates: true })
    }

    fn prepare(&self, req: &Request) -> Result<Prepared> {
        let head = &self.settings.model.head;
        let steps = self.steps_of(req);
        // The noise holds one draw per step, so its shape follows the requested step count.
        let spec = PolicySpec {
            noise_shape: Some(vec![steps + 1, head.action_horizon, head.action_dim]),
            ..self.spec.clone()
        };
        spec.validate(req)?;
        let obs = &req.observation;
        let w = self.settings.window;
        let cfg = &self.settings.model;
        let first_slot = w - 1 - obs.history.len();
        let mut frames = Vec::new();
        let mut goals = Vec::new();
        for tok in &cfg.image_tokenizers {
            let mut slots: Vec<Option<Vec<u8>>> = vec![None; w];
            for (k, frame) in obs.history.iter().enumerate() {
                if let Some((name, _)) = frame.images.iter().find(|(n, _)| n.starts_with(GOAL_PREFIX)) {
                    return Err(PolicyError::invalid(
                        format!("observation.history[{k}].images[\"{name}\"]"),
                        "goal images belong to the current observation",
                    ));
                }
                slots[first_slot + k] = frame.images.iter().find(|(n, _)| *n == tok.name).map(|(_, img)| to_rgb8(img));
            }
            slots[w - 1] = obs.image(&tok.name).map(to_rgb8);
            frames.push(slots);
            goals.push(obs.image(&format!("{GOAL_PREFIX}{}", tok.name)).map(to_rgb8));
        }
        for cam in &self.spec.cameras {
            for (field, img) in std::iter::once(("observation.images".to_string(), obs.image(&cam.name))).chain(
                obs.history.iter().enumerate().map(|(k, f)| {
                    (
                        format!("observation.history[{k}].images"),
                        f.images.iter().find(|(n, _)| *n == cam.name).map(|(_, i)| i),
                    )
                }),
            ) {
                if let Some(img) = img
                    && (img.height != cam.height || img.width != cam.width)
                {
                    return Err(PolicyError::invalid(
                        format!("{field}[\"{}\"]", cam.name),
                        format!(
                            "{}x{} image, the model takes {}x{} (resize before sending)",
                            img.width, img.height, cam.width, cam.height
                        ),
                    ));
                }
            }
        }
        let has_goal = goals.iter().any(Option::is_some);
        let (text, text_present) = match &obs.instruction {
            Instruction::Text(t) if !t.trim().is_empty() => (self.tokenize(t)?, true),
            Instruction::Tokens { ids, mask } => {
                let n = self.settings.text_tokens;
                if ids.len() > n {
                    return Err(PolicyError::invalid(
                        "observation.instruction",
                        format!("{} tokens, the model takes at most {n}", ids.len()),
                    ));
                }
                let vocab = self.model.t5_vocab();
                if let Some(bad) = ids.iter().find(|&&i| i < 0 || i as usize >= vocab) {
                    return Err(PolicyError::invalid(
                        "observation.instruction",
                        format!("token id {bad} is outside the vocabulary of {vocab}"),
                    ));
                }
                let mut t: Vec<u32> = ids.iter().map(|&i| i as u32).collect();
                let mut m: Vec<u8> = mask.iter().map(|&b| u8::from(b)).collect();
                t.resize(n, self.pad_id);
                m.resize(n, 0);
                ((t, m), true)
            }
            _ if has_goal => (self.tokenize("")?, false),
            _ => {
                return Err(PolicyError::invalid(
                    "observation.instruction",
                    format!(
                        "Octo needs an instruction or a goal image (images[\"{GOAL_PREFIX}{}\"])",
                        cfg.image_tokenizers[0].name
                    ),
                ));
            }
        };
        let key = req.unnorm_key.clone().or_else(|| self.spec.default_unnorm_key.clone());
        let points = match (&self.a4a, &req.points) {
            (Some(block), Some(query)) => {
                Some((query.clone(), affordance::encode_point_state(query, &block.point_stats)))
            }
            _ => None,
        };
        let stats = match key {
            _ if self.a4a.is_some() => None,
            Some(k) => Some(
                self.stats
                    .get(&k)
                    .cloned()
                    .ok_or_else(|| PolicyError::invalid("unnorm_key", format!("unknown key {k:?}")))?,
            ),
            None if self.stats.is_empty() => None,
            None => {
                return Err(PolicyError::invalid(
                    "unnorm_key",
                    format!(
                        "the model has statistics for {} datasets; name one of {:?}",
                        self.stats.len(),
                        self.spec.unnorm_keys
                    ),
                ));
            }
        };
        let n = (steps + 1) * head.action_horizon * head.action_dim;
        let noise = match &req.sampling.noise {
            Some(noise) => noise.values.clone(),
            None => crate::sampling::gaussian(req.sampling.seed, n),
        };
        let present = frames
            .iter()
            .enumerate()
            .filter(|(_, f)| f.iter().any(Option::is_some))
            .fold(0u64, |acc, (i, _)| acc | (1 << i));
        let job = Job {
            frames,
            goals,
            timestep_pad: (0..w).map(|s| s >= first_slot).collect(),
            text,
            text_present,
            noise,
            steps,
            stats,
            points,
        };
        Ok(Prepared::new(BatchKey(vec![present, steps as u64]), job))
    }

    fn forward(&self, batch: &[&Prepared], events: &mut dyn EventSink) -> Result<Vec<Output>> {
        let (outputs, _) = self.forward_detailed(batch)?;
        for (item, out) in outputs.iter().enumerate() {
            if let Output::Actions(chunk) = out {
                for index in 0..chunk.steps {
                    events.emit(Event::Step { item, index, action: chunk.step(index).to_vec(), tokens: None });
                }
            }
        }
        Ok(outputs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats() -> ActionStats {
        ActionStats {
            mean: vec![1.0, -2.0, 0.5],
            std: vec![2.0, 0.5, 4.0],
            p01: vec![-1.0, 0.0, 10.0],
            p99: vec![3.0, 1.0, 20.0],
            mask: vec![true, true, false],
        }
    }

    #[test]
    fn unnormalize_leaves_masked_dims_raw() {
        let s = stats();
        assert_eq!(s.unnormalize(&[1.0, 2.0, 0.25, 9.0], Normalization::Normal), vec![3.0, -1.0, 0.25]);
        assert_eq!(s.unnormalize(&[0.0, -1.0, 0.25], Normalization::Bounds), vec![1.0, 0.0, 0.25]);
    }

    #[test]
    fn statistics_parse_both_layouts() {
        let multi = serde_json::json!({"a": {"action": {"mean": [0.0], "std": [1.0]}}, "b": {"proprio": {}}});
        let one = serde_json::json!({"action": {"mean": [0.0, 1.0], "std": [1.0, 1.0], "mask": [true, false]}});
        let dir = std::env::temp_dir().join(format!("a4a-octo-stats-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (pm, po) = (dir.join("m.json"), dir.join("o.json"));
        std::fs::write(&pm, multi.to_string()).unwrap();
        std::fs::write(&po, one.to_string()).unwrap();
        assert_eq!(read_statistics(&pm).unwrap().keys().collect::<Vec<_>>(), ["a"]);
        let o = read_statistics(&po).unwrap();
        assert_eq!(o["default"].mask, vec![true, false]);
        let bad = serde_json::json!({"a": {"action": {"mean": [0.0, 1.0], "std": [1.0]}}});
        std::fs::write(&pm, bad.to_string()).unwrap();
        let err = read_statistics(&pm).unwrap_err().to_string();
        assert!(err.contains("m.json") && err.contains("a.action"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
