//! The policy abstraction every family implements, and the domain types it speaks.
//!
//! The server turns protobuf messages into [`Request`]s, calls [`Policy::prepare`] per request
//! (off the model thread), groups prepared jobs by [`Prepared::batch_key`] and calls
//! [`Policy::forward`] on the model thread. The offline runner (`a4a-server predict`) does the
//! same without the network, which is what makes it the basis of every golden test.

use std::any::Any;
use std::cell::RefCell;
use std::fmt;
use std::sync::Arc;

use crate::error::{PolicyError, Result};
use crate::rtc::Guidance;

/// A model family: fixes the network and its native action paradigm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Family {
    /// π0: PaliGemma + Gemma action expert, flow matching.
    Pi0,
    /// π0.5: adaRMS expert, discretised state in the prompt.
    Pi05,
    /// OpenVLA: Prismatic backbone + Llama-2, autoregressive action tokens.
    OpenVla,
    /// OpenVLA-OFT: parallel decoding with an L1 regression head.
    OpenVlaOft,
    /// Octo: block-causal transformer with a DDPM head.
    Octo,
}

impl Family {
    /// Stable lower-case name, used in logs and metric labels.
    pub fn as_str(self) -> &'static str {
        match self {
            Family::Pi0 => "pi0",
            Family::Pi05 => "pi05",
            Family::OpenVla => "openvla",
            Family::OpenVlaOft => "openvla_oft",
            Family::Octo => "octo",
        }
    }
}

impl fmt::Display for Family {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Which A4A training stage a checkpoint belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stage {
    /// Stage two: predicts action chunks.
    Action,
    /// Stage one: predicts point trajectories (4D affordances).
    Affordance,
}

impl Stage {
    /// Stable lower-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            Stage::Action => "action",
            Stage::Affordance => "affordance",
        }
    }
}

impl fmt::Display for Stage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A camera the model reads, in token order.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraSpec {
    /// Name used as the key of [`Observation::images`].
    pub name: String,
    /// Height the network works at (inputs of other sizes are resized the model's way).
    pub height: usize,
    /// Width the network works at.
    pub width: usize,
    /// Whether a request must carry this camera; optional cameras are masked when absent.
    pub required: bool,
}

/// Point-track dimensions of a stage-one model.
#[derive(Debug, Clone, PartialEq)]
pub struct AffordanceSpec {
    /// Query points per request (N).
    pub num_points: usize,
    /// Context frames per point (C); the last is the current time t.
    pub context_frames: usize,
    /// Future steps predicted (H).
    pub horizon: usize,
    /// Reference frame of the coordinates, e.g. `"camera"`.
    pub frame: String,
}

/// Everything the server needs to know about a loaded model.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicySpec {
    /// Model family.
    pub family: Family,
    /// Training stage.
    pub stage: Stage,
    /// Cameras in token order.
    pub cameras: Vec<CameraSpec>,
    /// Length of the proprioceptive state; `None` when the model takes no state.
    pub state_dim: Option<usize>,
    /// Values per action (after truncating padding dims).
    pub action_dim: usize,
    /// Names of the action dimensions, when the checkpoint records them.
    pub action_names: Vec<String>,
    /// Actions per chunk.
    pub chunk_size: usize,
    /// Earlier frames the model can use (Octo's window minus one); 0 for most models.
    pub history_frames: usize,
    /// Default denoising / integration steps for stochastic models.
    pub num_steps: Option<usize>,
    /// Shape of one request's explicit noise (`Sampling::noise`), for stochastic models.
    pub noise_shape: Option<Vec<usize>>,
    /// Present for stage-one models.
    pub affordance: Option<AffordanceSpec>,
    /// Whether an instruction is required.
    pub needs_instruction: bool,
    /// Whether the checkpoint ships (un)normalisation statistics.
    pub normalized: bool,
    /// Dataset statistics keys a request may pick for un-normalisation.
    pub unnorm_keys: Vec<String>,
    /// The key used when a request names none.
    pub default_unnorm_key: Option<String>,
    /// Compute dtype, e.g. `"f32"`.
    pub dtype: String,
}

/// Pixel storage of an [`Image`], always height × width × 3 (HWC, RGB).
#[derive(Debug, Clone, PartialEq)]
pub enum Pixels {
    /// 8-bit RGB, as cameras and encoded files deliver it.
    Rgb8(Vec<u8>),
    /// Float RGB in [0, 1], as LeRobot batches carry it.
    F32(Vec<f32>),
}

/// One camera image, HWC RGB.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// Height in pixels.
    pub height: usize,
    /// Width in pixels.
    pub width: usize,
    /// `height * width * 3` values.
    pub pixels: Pixels,
}

impl Image {
    /// An RGB8 image; fails when the buffer length is not `height * width * 3`.
    pub fn rgb8(height: usize, width: usize, data: Vec<u8>) -> Result<Self> {
        let img = Image { height, width, pixels: Pixels::Rgb8(data) };
        img.check("image")?;
        Ok(img)
    }

    /// A float image with values in [0, 1]; fails on a wrong buffer length.
    pub fn f32(height: usize, width: usize, data: Vec<f32>) -> Result<Self> {
        let img = Image { height, width, pixels: Pixels::F32(data) };
        img.check("image")?;
        Ok(img)
    }

    /// The pixels as floats in [0, 1] (RGB8 is divided by 255), HWC.
    pub fn to_f32(&self) -> Vec<f32> {
        match &self.pixels {
            Pixels::Rgb8(v) => v.iter().map(|&p| f32::from(p) / 255.0).collect(),
            Pixels::F32(v) => v.clone(),
        }
    }

    /// Checks the buffer length and, for float pixels, finiteness; `field` names the image in
    /// the error.
    pub fn check(&self, field: &str) -> Result<()> {
        let expected = self.height * self.width * 3;
        if self.height == 0 || self.width == 0 {
            return Err(PolicyError::invalid(field, format!("empty image ({}x{})", self.width, self.height)));
        }
        let len = match &self.pixels {
            Pixels::Rgb8(v) => v.len(),
            Pixels::F32(v) => {
                if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                    return Err(PolicyError::invalid(
                        field,
                        format!("pixel value {} at index {i} is not finite", v[i]),
                    ));
                }
                v.len()
            }
        };
        if len != expected {
            return Err(PolicyError::invalid(
                field,
                format!("{len} values, expected {expected} ({}x{}x3)", self.width, self.height),
            ));
        }
        Ok(())
    }
}

/// The task instruction.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum Instruction {
    /// No instruction.
    #[default]
    None,
    /// Natural-language text, tokenised by the model's tokenizer.
    Text(String),
    /// Already tokenised ids with their attention mask (LeRobot's
    /// `observation.language.tokens` / `attention_mask`), used as they are.
    Tokens {
        /// Token ids.
        ids: Vec<i64>,
        /// Attention mask, same length as `ids`.
        mask: Vec<bool>,
    },
}

/// One earlier frame of the same observation stream.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Frame {
    /// Camera name → image.
    pub images: Vec<(String, Image)>,
    /// State in robot units, if any.
    pub state: Option<Vec<f32>>,
}

/// What the robot sees now.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Observation {
    /// Camera name → image, in any order.
    pub images: Vec<(String, Image)>,
    /// Proprioceptive state in robot units.
    pub state: Option<Vec<f32>>,
    /// The instruction.
    pub instruction: Instruction,
    /// Earlier frames, oldest first (at most [`PolicySpec::history_frames`]).
    pub history: Vec<Frame>,
}

impl Observation {
    /// The image of camera `name`, if present.
    pub fn image(&self, name: &str) -> Option<&Image> {
        self.images.iter().find(|(n, _)| n == name).map(|(_, img)| img)
    }
}

/// Explicit noise for one request, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Noise {
    /// Dimensions (must equal [`PolicySpec::noise_shape`]).
    pub shape: Vec<usize>,
    /// Values.
    pub values: Vec<f32>,
}

/// Sampler controls of one request.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Sampling {
    /// Seed of the noise generator; `None` draws from OS entropy.
    pub seed: Option<u64>,
    /// Explicit noise; overrides `seed`.
    pub noise: Option<Noise>,
    /// Denoising steps; `None` uses the model default.
    pub num_steps: Option<usize>,
}

/// Query points of a stage-one request: N × C × 3 in the model's frame.
#[derive(Debug, Clone, PartialEq)]
pub struct PointQuery {
    /// Number of points N.
    pub num_points: usize,
    /// Context frames C (the last is the current time).
    pub frames: usize,
    /// N × C × 3 coordinates, row-major.
    pub xyz: Vec<f32>,
    /// N validity flags.
    pub valid: Vec<bool>,
    /// Future steps requested (≤ the model's horizon).
    pub horizon: usize,
}

/// One request, as the model sees it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Request {
    /// The observation.
    pub observation: Observation,
    /// Query points, for stage-one models.
    pub points: Option<PointQuery>,
    /// Sampler controls.
    pub sampling: Sampling,
    /// Dataset statistics key to un-normalise with; `None` uses the model default.
    pub unnorm_key: Option<String>,
    /// Real-time chunking: inpaint the chunk toward an earlier one (flow-matching models only).
    pub guidance: Option<Guidance>,
}

/// Which prepared jobs may share one forward pass.
///
/// Families put whatever changes tensor shapes or the computation into the key (number of
/// present cameras, prompt length bucket, step count, un-normalisation key).
#[derive(Debug, Clone, PartialEq, Eq, Hash, Default)]
pub struct BatchKey(pub Vec<u64>);

/// A request after CPU preprocessing, opaque to the server.
pub struct Prepared {
    key: BatchKey,
    data: Box<dyn Any + Send + Sync>,
}

impl Prepared {
    /// Wraps a family's prepared data.
    pub fn new<T: Any + Send + Sync>(key: BatchKey, data: T) -> Self {
        Prepared { key, data: Box::new(data) }
    }

    /// Jobs with equal keys may run in one batch.
    pub fn batch_key(&self) -> &BatchKey {
        &self.key
    }

    /// The family's data; an error (not a panic) if another family prepared it.
    pub fn get<T: Any>(&self) -> Result<&T> {
        self.data
            .downcast_ref::<T>()
            .ok_or_else(|| PolicyError::Internal(format!("prepared job is not a {}", std::any::type_name::<T>())))
    }
}

impl fmt::Debug for Prepared {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Prepared").field("key", &self.key).finish_non_exhaustive()
    }
}

/// An action chunk in robot units.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionChunk {
    /// Number of actions.
    pub steps: usize,
    /// Values per action.
    pub dim: usize,
    /// `steps * dim` values, row-major.
    pub values: Vec<f32>,
    /// Discrete token ids, `steps * dim` (OpenVLA only).
    pub tokens: Option<Vec<i64>>,
}

impl ActionChunk {
    /// Action `i` of the chunk.
    pub fn step(&self, i: usize) -> &[f32] {
        &self.values[i * self.dim..(i + 1) * self.dim]
    }
}

/// Predicted point trajectories: N × H × 3 in the query's frame.
#[derive(Debug, Clone, PartialEq)]
pub struct PointTracks {
    /// Number of points N.
    pub num_points: usize,
    /// Future steps H.
    pub horizon: usize,
    /// N × H × 3 coordinates, row-major.
    pub xyz: Vec<f32>,
    /// N validity flags.
    pub valid: Vec<bool>,
}

/// The result of one request.
#[derive(Debug, Clone, PartialEq)]
pub enum Output {
    /// From a stage-two model.
    Actions(ActionChunk),
    /// From a stage-one model.
    Tracks(PointTracks),
}

/// Something that happened inside a forward pass, for streaming.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// Action `index` of batch item `item` is final.
    Step {
        /// Index of the request in the batch.
        item: usize,
        /// Step index in the chunk.
        index: usize,
        /// The action in robot units.
        action: Vec<f32>,
        /// Its token ids (OpenVLA).
        tokens: Option<Vec<i64>>,
    },
    /// Autoregressive progress: dimension `dim` of step `step` of item `item` is decoded.
    Token {
        /// Index of the request in the batch.
        item: usize,
        /// Step index in the chunk.
        step: usize,
        /// Action dimension.
        dim: usize,
        /// Token id.
        token: i64,
        /// Value in robot units.
        value: f32,
    },
}

/// Receives [`Event`]s during a forward pass.
pub trait EventSink {
    /// Called on the model thread; must not block.
    fn emit(&mut self, event: Event);
}

/// Discards events.
pub struct NoEvents;

impl EventSink for NoEvents {
    fn emit(&mut self, _event: Event) {}
}

impl EventSink for Vec<Event> {
    fn emit(&mut self, event: Event) {
        self.push(event);
    }
}

/// A condition a running forward pass polls between its steps; see [`with_stop`].
pub type StopCondition = Arc<dyn Fn() -> bool + Send + Sync>;

/// Message of the tensor error a shared block (`nn/`) raises when it stops between layers; the
/// block's callers see a candle error, the server sees its stop condition hold.
pub(crate) const STOPPED: &str = "stopped between layers: the stop condition holds";

thread_local! {
    static STOP: RefCell<Option<StopCondition>> = const { RefCell::new(None) };
}

/// Runs `f` (typically `Policy::forward`) with `stop` installed on this thread (call it inside
/// `Device::with_context`, which may run its closure on a pool thread): the families'
/// loops call [`check_stop`] between denoising steps and decoded tokens, and end with
/// [`PolicyError::Cancelled`] once `stop` returns true. Scoped like `Device::with_context`, so
/// that the forward signatures stay free of server concerns (deadlines, callers, shutdown).
pub fn with_stop<R>(stop: StopCondition, f: impl FnOnce() -> R) -> R {
    struct Restore(Option<StopCondition>);
    impl Drop for Restore {
        fn drop(&mut self) {
            let previous = self.0.take();
            STOP.with(|s| *s.borrow_mut() = previous);
        }
    }
    let _restore = Restore(STOP.with(|s| s.borrow_mut().replace(stop)));
    f()
}

/// Whether the condition installed by [`with_stop`] asks the forward pass on this thread to stop.
pub fn stop_requested() -> bool {
    let stop = STOP.with(|s| s.borrow().clone());
    stop.is_some_and(|f| f())
}

/// [`PolicyError::Cancelled`] when [`stop_requested`]; a forward calls it between its steps.
pub fn check_stop() -> Result<()> {
    if stop_requested() { Err(PolicyError::Cancelled) } else { Ok(()) }
}

/// One loaded model of any family and stage.
///
/// Implementations are synchronous and stateless across requests: per-call caches live on the
/// stack of `forward`, so one instance serves any number of requests, one batch at a time.
pub trait Policy: Send + Sync {
    /// What the model expects and returns.
    fn spec(&self) -> &PolicySpec;

    /// CPU preprocessing of one request (validation, resizing, tokenisation, normalisation,
    /// noise). Runs off the model thread; errors name the offending field.
    fn prepare(&self, request: &Request) -> Result<Prepared>;

    /// Runs one batch of jobs with equal batch keys, returning one output per job in order.
    /// Chunk models emit each finished step to `events` before returning; autoregressive ones
    /// emit progress as they decode.
    fn forward(&self, batch: &[&Prepared], events: &mut dyn EventSink) -> Result<Vec<Output>>;

    /// The longest prompt the model takes, from its own limits; `None` when it reads no text.
    fn prompt_limit(&self) -> Option<PromptLimit> {
        None
    }
}

/// How long a tokenised prompt may be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PromptLimit {
    /// Most prompt tokens (template and special tokens included).
    pub max_tokens: usize,
    /// Whether longer prompts are cut to `max_tokens`, as the reference tokenizer does, rather
    /// than refused.
    pub truncates: bool,
}

/// Most characters of client input quoted back in an error message.
pub const ECHO_CHARS: usize = 64;

/// Client input as it may appear in an error message: at most [`ECHO_CHARS`] characters, then
/// `…`. Every message that quotes a name, key or text from a request goes through this.
pub fn echo(s: &str) -> String {
    match s.char_indices().nth(ECHO_CHARS) {
        Some((cut, _)) => format!("{}…", &s[..cut]),
        None => s.to_string(),
    }
}

/// Largest coordinate accepted in query points, in the model's units (metres): far beyond any
/// workspace, small enough that normalising it stays finite.
pub const MAX_POINT_COORDINATE: f32 = 1.0e4;

impl PolicySpec {
    /// Checks a request against the spec (cameras, state, history, noise, steps, points) so
    /// that families only see well-formed input. Field names follow the protobuf paths.
    pub fn validate(&self, req: &Request) -> Result<()> {
        let obs = &req.observation;
        self.validate_images(&obs.images, "observation.images")?;
        if let Some(cam) = self.cameras.iter().find(|c| c.required && obs.image(&c.name).is_none()) {
            return Err(PolicyError::invalid(
                format!("observation.images[\"{}\"]", cam.name),
                "required camera is missing",
            ));
        }
        if self.stage == Stage::Action {
            validate_state(self.state_dim, obs.state.as_deref(), "observation.state")?;
        }
        if obs.history.len() > self.history_frames {
            return Err(PolicyError::invalid(
                "observation.history",
                format!("{} frames, the model uses at most {}", obs.history.len(), self.history_frames),
            ));
        }
        for (i, frame) in obs.history.iter().enumerate() {
            self.validate_images(&frame.images, &format!("observation.history[{i}].images"))?;
            if self.stage == Stage::Action && frame.state.as_ref().is_some_and(|s| !s.is_empty()) {
                validate_state(self.state_dim, frame.state.as_deref(), &format!("observation.history[{i}].state"))?;
            }
        }
        match &obs.instruction {
            Instruction::None if self.needs_instruction => {
                return Err(PolicyError::invalid("observation.instruction", "the model needs an instruction"));
            }
            Instruction::Tokens { ids, mask } if ids.len() != mask.len() => {
                return Err(PolicyError::invalid(
                    "observation.instruction",
                    format!("{} token ids but {} mask values", ids.len(), mask.len()),
                ));
            }
            _ => {}
        }
        self.validate_sampling(&req.sampling)?;
        if let Some(key) = &req.unnorm_key
            && !self.unnorm_keys.iter().any(|k| k == key)
        {
            return Err(PolicyError::invalid(
                "unnorm_key",
                format!("unknown key {:?}; the model has {:?}", echo(key), self.unnorm_keys),
            ));
        }
        if let Some(g) = &req.guidance {
            if !self.supports_guidance() {
                return Err(PolicyError::invalid(
                    "guidance",
                    format!("{} ({}) takes no real-time chunking guidance", self.family, self.stage),
                ));
            }
            g.validate(self.chunk_size, self.action_dim, "guidance")?;
        }
        match (&self.affordance, &req.points) {
            (Some(aff), Some(points)) => validate_points(aff, points),
            (Some(_), None) => Err(PolicyError::invalid("query", "an affordance model needs query points")),
            (None, Some(_)) => Err(PolicyError::WrongStage {
                stage: self.stage,
                reason: "query points are only accepted by affordance (stage-one) models".into(),
            }),
            (None, None) => Ok(()),
        }
    }

    /// Whether requests may carry [`Guidance`]: stage-two flow-matching models (π0, π0.5).
    pub fn supports_guidance(&self) -> bool {
        matches!(self.family, Family::Pi0 | Family::Pi05) && self.stage == Stage::Action
    }

    fn validate_images(&self, images: &[(String, Image)], field: &str) -> Result<()> {
        for (i, (name, img)) in images.iter().enumerate() {
            let f = format!("{field}[\"{}\"]", echo(name));
            if !self.cameras.iter().any(|c| &c.name == name) {
                let known: Vec<&str> = self.cameras.iter().map(|c| c.name.as_str()).collect();
                return Err(PolicyError::invalid(f, format!("unknown camera; the model reads {known:?}")));
            }
            if images[..i].iter().any(|(n, _)| n == name) {
                return Err(PolicyError::invalid(f, "camera given twice"));
            }
            img.check(&f)?;
        }
        Ok(())
    }

    fn validate_sampling(&self, s: &Sampling) -> Result<()> {
        if let Some(steps) = s.num_steps {
            if self.num_steps.is_none() {
                return Err(PolicyError::invalid("sampling.num_steps", "the model is deterministic"));
            }
            if steps == 0 || steps > MAX_NUM_STEPS {
                return Err(PolicyError::invalid(
                    "sampling.num_steps",
                    format!("{steps} is outside 1..={MAX_NUM_STEPS}"),
                ));
            }
        }
        if let Some(noise) = &s.noise {
            let Some(shape) = &self.noise_shape else {
                return Err(PolicyError::invalid("sampling.noise", "the model is deterministic"));
            };
            if &noise.shape != shape {
                return Err(PolicyError::invalid(
                    "sampling.noise.shape",
                    format!("{:?}, expected {shape:?}", noise.shape),
                ));
            }
            let n: usize = shape.iter().product();
            if noise.values.len() != n {
                return Err(PolicyError::invalid(
                    "sampling.noise.values",
                    format!("{} values, expected {n}", noise.values.len()),
                ));
            }
            check_finite(&noise.values, "sampling.noise.values")?;
        }
        Ok(())
    }
}

/// Upper bound on denoising steps, requested or configured (the server's default bound per
/// model is lower: a multiple of the model's own default).
pub const MAX_NUM_STEPS: usize = 1000;
/// Upper bound on a configured action chunk (or horizon), in steps.
pub const MAX_CHUNK_SIZE: usize = 1024;
/// Upper bound on a configured prompt length, in tokens.
pub const MAX_PROMPT_TOKENS: usize = 8192;

fn validate_state(dim: Option<usize>, state: Option<&[f32]>, field: &str) -> Result<()> {
    match (dim, state) {
        (Some(d), Some(s)) if s.len() != d => {
            Err(PolicyError::invalid(field, format!("{} values, expected {d}", s.len())))
        }
        (Some(d), None) => Err(PolicyError::invalid(field, format!("missing, expected {d} values"))),
        (None, Some(s)) if !s.is_empty() => Err(PolicyError::invalid(field, "the model takes no state")),
        (_, Some(s)) => check_finite(s, field),
        (None, None) => Ok(()),
    }
}

fn validate_points(aff: &AffordanceSpec, p: &PointQuery) -> Result<()> {
    if p.num_points != aff.num_points {
        return Err(PolicyError::invalid(
            "query.num_points",
            format!("{}, the model takes {}", p.num_points, aff.num_points),
        ));
    }
    if p.frames != aff.context_frames {
        return Err(PolicyError::invalid(
            "query.frames",
            format!("{}, the model takes {} context frames", p.frames, aff.context_frames),
        ));
    }
    let n = p.num_points * p.frames * 3;
    if p.xyz.len() != n {
        return Err(PolicyError::invalid("query.xyz", format!("{} values, expected {n}", p.xyz.len())));
    }
    if p.valid.len() != p.num_points {
        return Err(PolicyError::invalid("query.valid", format!("{} flags, expected {}", p.valid.len(), p.num_points)));
    }
    if p.horizon == 0 || p.horizon > aff.horizon {
        return Err(PolicyError::invalid("horizon", format!("{} is outside 1..={}", p.horizon, aff.horizon)));
    }
    check_finite(&p.xyz, "query.xyz")?;
    match p.xyz.iter().position(|x| x.abs() > MAX_POINT_COORDINATE) {
        Some(i) => Err(PolicyError::invalid(
            format!("query.xyz[{i}]"),
            format!("{} is beyond the largest coordinate accepted, {MAX_POINT_COORDINATE}", p.xyz[i]),
        )),
        None => Ok(()),
    }
}

/// Fails on the first NaN or infinity, naming its index.
pub fn check_finite(values: &[f32], field: &str) -> Result<()> {
    match values.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(PolicyError::invalid(format!("{field}[{i}]"), format!("{} is not finite", values[i]))),
        None => Ok(()),
    }
}
