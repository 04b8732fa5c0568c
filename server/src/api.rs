//! Protobuf ⇄ domain conversion, with every check that belongs to the network side: raw byte
//! lengths, JPEG/PNG decoding, tensor shapes, NaN/Inf in what the model spec does not cover,
//! and the request limits. Model-level checks (state length, noise shape, points) stay in
//! `PolicySpec::validate`, which the service calls next.
//!
//! The rule here: every cost a request can cause is bounded before it is paid. Nothing is
//! allocated in proportion to a wire value that has not been checked; images are counted, their
//! cameras checked and their pixels summed from the JPEG/PNG headers before any is decoded.

use std::io::Cursor;
use std::sync::Arc;
use std::time::Duration;

use a4a_models::policy::{MAX_NUM_STEPS, check_finite, echo};
use a4a_models::{
    ActionChunk, Family, Frame, Image, Instruction, Noise, Observation, Pixels, PointQuery, PointTracks, Policy,
    PolicyError, PolicySpec, PromptLimit, Request, Sampling, Stage,
};
use a4a_proto::v1 as pb;
use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader};

use crate::budget::PixelBudget;
use crate::error::ServeError;

/// Bytes per pixel of the decoded images (RGB8).
const RGB_CHANNELS: u64 = 3;
/// Decoder working memory allowed per output byte (JPEG/PNG decoders buffer rows and planes).
const DECODE_ALLOC_FACTOR: u64 = 4;
/// Default largest image, pixels (4096 × 4096).
pub const DEFAULT_MAX_IMAGE_PIXELS: u64 = 4096 * 4096;
/// Default largest sum of pixels over one request's images: one largest image's worth, which
/// bounds a request's decoding and resizing time whatever its image count.
pub const DEFAULT_MAX_REQUEST_PIXELS: u64 = 4096 * 4096;
/// Default decoded pixels per model and second: four largest requests' worth (a robot at 30 Hz
/// with two 256² cameras uses 4 M).
pub const DEFAULT_MAX_PIXELS_PER_SECOND: u64 = 4 * DEFAULT_MAX_REQUEST_PIXELS;
/// Default most images per request, history included.
pub const DEFAULT_MAX_IMAGES: usize = 16;
/// Default longest instruction, bytes (hundreds of prompt tokens; tokenising it takes
/// microseconds).
pub const DEFAULT_MAX_INSTRUCTION_BYTES: usize = 8 << 10;
/// Default largest message, bytes.
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 64 << 20;
/// Without `--max-num-steps`, a request may ask for this many times the model's default steps.
pub const DEFAULT_STEPS_FACTOR: usize = 4;

/// Server-wide limits on one request (flags); [`ModelLimits::new`] resolves them per model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RequestLimits {
    /// Largest image accepted, in pixels (width × height), raw or encoded.
    pub max_image_pixels: u64,
    /// Largest sum of width × height over one request's images, history included.
    pub max_request_pixels: u64,
    /// Decoded pixels per model and second, charged from the headers before decoding.
    pub max_pixels_per_second: u64,
    /// Most images in one request, history included.
    pub max_images: usize,
    /// Longest instruction, UTF-8 bytes, checked before tokenising.
    pub max_instruction_bytes: usize,
    /// Largest `Sampling.num_steps`; `None` allows [`DEFAULT_STEPS_FACTOR`] × the model's default.
    pub max_num_steps: Option<usize>,
    /// Largest request or response message, bytes (enforced by the transport).
    pub max_message_bytes: usize,
}

impl Default for RequestLimits {
    fn default() -> Self {
        RequestLimits {
            max_image_pixels: DEFAULT_MAX_IMAGE_PIXELS,
            max_request_pixels: DEFAULT_MAX_REQUEST_PIXELS,
            max_pixels_per_second: DEFAULT_MAX_PIXELS_PER_SECOND,
            max_images: DEFAULT_MAX_IMAGES,
            max_instruction_bytes: DEFAULT_MAX_INSTRUCTION_BYTES,
            max_num_steps: None,
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
        }
    }
}

impl RequestLimits {
    /// Refuses limits that would make every request fail (or none be bounded); `flag` spells
    /// each value's option name in the error.
    pub fn check(&self) -> Result<(), String> {
        let zero = [
            ("--max-image-pixels", self.max_image_pixels == 0),
            ("--max-request-pixels", self.max_request_pixels == 0),
            ("--max-pixels-per-second", self.max_pixels_per_second == 0),
            ("--max-images", self.max_images == 0),
            ("--max-instruction-bytes", self.max_instruction_bytes == 0),
            ("--max-num-steps", self.max_num_steps == Some(0)),
            ("--max-message-bytes", self.max_message_bytes == 0),
        ];
        if let Some((flag, _)) = zero.iter().find(|(_, z)| *z) {
            return Err(format!("{flag} must be at least 1"));
        }
        if let Some(n) = self.max_num_steps.filter(|&n| n > MAX_NUM_STEPS) {
            return Err(format!("--max-num-steps {n} exceeds {MAX_NUM_STEPS}"));
        }
        Ok(())
    }
}

/// The limits of one model: the server's, plus what the model itself bounds.
#[derive(Debug, Clone)]
pub struct ModelLimits {
    /// The server-wide limits.
    pub server: RequestLimits,
    /// Most history frames (the model's window).
    pub history_frames: usize,
    /// The model's prompt bound, if it reads text.
    pub prompt: Option<PromptLimit>,
    /// Largest `Sampling.num_steps`; `None` for deterministic models.
    pub num_steps: Option<usize>,
    /// Query points per request, for stage-one models.
    pub points: Option<usize>,
    /// The model's decoded-pixel budget; `None` charges nothing (offline conversion).
    pub pixels: Option<(String, Arc<PixelBudget>)>,
}

impl ModelLimits {
    /// Resolves `server` for `policy`.
    pub fn new(policy: &dyn Policy, server: &RequestLimits) -> Self {
        let spec = policy.spec();
        let num_steps = spec.num_steps.map(|default| {
            server.max_num_steps.unwrap_or(default.saturating_mul(DEFAULT_STEPS_FACTOR)).clamp(1, MAX_NUM_STEPS)
        });
        ModelLimits {
            server: *server,
            history_frames: spec.history_frames,
            prompt: policy.prompt_limit(),
            num_steps,
            points: spec.affordance.as_ref().map(|a| a.num_points),
            pixels: None,
        }
    }

    /// The same limits, charging `model`'s decoded pixels to `budget`.
    pub fn with_budget(mut self, model: &str, budget: Arc<PixelBudget>) -> Self {
        self.pixels = Some((model.to_string(), budget));
        self
    }

    /// As `GetModel` reports them.
    pub fn to_pb(&self) -> pb::RequestLimitsInfo {
        let u32_of = |n: usize| u32::try_from(n).unwrap_or(u32::MAX);
        pb::RequestLimitsInfo {
            max_message_bytes: self.server.max_message_bytes as u64,
            max_image_pixels: self.server.max_image_pixels,
            max_request_pixels: self.server.max_request_pixels,
            max_pixels_per_second: self.server.max_pixels_per_second,
            max_images: u32_of(self.server.max_images),
            max_history_frames: u32_of(self.history_frames),
            max_instruction_bytes: self.server.max_instruction_bytes as u64,
            max_prompt_tokens: self.prompt.map_or(0, |p| u32_of(p.max_tokens)),
            prompt_truncated: self.prompt.is_some_and(|p| p.truncates),
            max_num_steps: self.num_steps.map_or(0, u32_of),
            max_points: self.points.map_or(0, u32_of),
        }
    }
}

/// The domain request of a `Predict` / `PredictStream` call.
pub fn action_request(req: pb::PredictRequest, spec: &PolicySpec, limits: &ModelLimits) -> Result<Request, ServeError> {
    let sampling = sampling(req.sampling, "sampling", limits)?;
    Ok(Request {
        observation: observation(req.observation, spec, limits)?,
        points: None,
        sampling,
        unnorm_key: non_empty(req.unnorm_key),
        guidance: None,
    })
}

/// The domain request of a `PredictAffordance` call; `spec` supplies the default horizon.
pub fn affordance_request(
    req: pb::AffordanceRequest,
    spec: &PolicySpec,
    limits: &ModelLimits,
) -> Result<Request, ServeError> {
    let query = req.query.ok_or_else(|| ServeError::invalid("query", "missing; an affordance model needs points"))?;
    let Some(aff) = &spec.affordance else {
        return Err(ServeError::Policy(PolicyError::WrongStage {
            stage: spec.stage,
            reason: "query points are only accepted by affordance (stage-one) models".into(),
        }));
    };
    // The sizes are checked before anything is allocated from them (the default mask).
    let num_points = query.num_points as usize;
    if num_points != aff.num_points {
        return Err(ServeError::invalid(
            "query.num_points",
            format!("{num_points}, the model takes {}", aff.num_points),
        ));
    }
    let frames = query.frames as usize;
    if frames != aff.context_frames {
        return Err(ServeError::invalid(
            "query.frames",
            format!("{frames}, the model takes {} context frames", aff.context_frames),
        ));
    }
    if !query.valid.is_empty() && query.valid.len() != num_points {
        return Err(ServeError::invalid("query.valid", format!("{} flags, expected {num_points}", query.valid.len())));
    }
    let valid = if query.valid.is_empty() { vec![true; num_points] } else { query.valid };
    let horizon = if req.horizon == 0 { aff.horizon } else { req.horizon as usize };
    let sampling = sampling(req.sampling, "sampling", limits)?;
    Ok(Request {
        observation: observation(req.observation, spec, limits)?,
        points: Some(PointQuery { num_points, frames, xyz: query.xyz, valid, horizon }),
        sampling,
        unnorm_key: None,
        guidance: None,
    })
}

fn non_empty(s: String) -> Option<String> {
    if s.is_empty() { None } else { Some(s) }
}

/// One image of a request before decoding: where it goes and its field path.
struct Pending {
    field: String,
    name: String,
    image: pb::Image,
    frame: Option<usize>,
}

/// Converts an observation. Instruction length, history length, image count, camera names and
/// the request's summed pixels (from the headers) are checked before any image is decoded.
pub fn observation(
    obs: Option<pb::Observation>,
    spec: &PolicySpec,
    limits: &ModelLimits,
) -> Result<Observation, ServeError> {
    let obs = obs.ok_or_else(|| ServeError::invalid("observation", "missing"))?;
    let server = &limits.server;
    if obs.instruction.len() > server.max_instruction_bytes {
        return Err(ServeError::invalid(
            "observation.instruction",
            format!(
                "{} bytes exceeds the server's limit of {} bytes",
                obs.instruction.len(),
                server.max_instruction_bytes
            ),
        ));
    }
    if obs.history.len() > limits.history_frames {
        return Err(ServeError::invalid(
            "observation.history",
            format!("{} frames, the model uses at most {}", obs.history.len(), limits.history_frames),
        ));
    }
    let count = obs.images.len() + obs.history.iter().map(|f| f.images.len()).sum::<usize>();
    if count > server.max_images {
        return Err(ServeError::invalid(
            "observation.images",
            format!(
                "{count} images (history included) exceeds the server's limit of {} per request",
                server.max_images
            ),
        ));
    }
    let mut pending = Vec::with_capacity(count);
    let mut states = Vec::with_capacity(obs.history.len());
    collect(obs.images, "observation.images", None, spec, &mut pending)?;
    for (i, f) in obs.history.into_iter().enumerate() {
        collect(f.images, &format!("observation.history[{i}].images"), Some(i), spec, &mut pending)?;
        states.push(Some(f.state).filter(|s| !s.is_empty()));
    }
    let mut total = 0u64;
    for p in &pending {
        let (w, h) = header(&p.image, &p.field, server)?;
        total += u64::from(w) * u64::from(h);
        if total > server.max_request_pixels {
            return Err(ServeError::invalid(
                &p.field,
                format!(
                    "the request's images add up to more than the server's limit of {} pixels per request",
                    server.max_request_pixels
                ),
            ));
        }
    }
    if let (Some((model, budget)), Some(first)) = (&limits.pixels, pending.first()) {
        budget.take(total, model, if pending.len() == 1 { &first.field } else { "observation.images" })?;
    }
    let mut current = Vec::new();
    let mut history: Vec<Frame> = states.into_iter().map(|state| Frame { images: Vec::new(), state }).collect();
    for p in pending {
        let img = image(p.image, &p.field, server)?;
        match p.frame {
            None => current.push((p.name, img)),
            Some(i) => history[i].images.push((p.name, img)),
        }
    }
    let instruction = if obs.instruction.is_empty() { Instruction::None } else { Instruction::Text(obs.instruction) };
    let state = Some(obs.state).filter(|s| !s.is_empty());
    Ok(Observation { images: current, state, instruction, history })
}

/// Moves one image map into `out`, sorted by name (errors about several bad images are then
/// reproducible), refusing cameras the model does not read.
fn collect(
    map: std::collections::HashMap<String, pb::Image>,
    field: &str,
    frame: Option<usize>,
    spec: &PolicySpec,
    out: &mut Vec<Pending>,
) -> Result<(), ServeError> {
    let mut entries: Vec<(String, pb::Image)> = map.into_iter().collect();
    entries.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, image) in entries {
        let field = format!("{field}[\"{}\"]", echo(&name));
        if !spec.cameras.iter().any(|c| c.name == name) {
            let known: Vec<&str> = spec.cameras.iter().map(|c| c.name.as_str()).collect();
            return Err(ServeError::invalid(field, format!("unknown camera; the model reads {known:?}")));
        }
        out.push(Pending { field, name, image, frame });
    }
    Ok(())
}

/// The size of an image from its header (raw: the declared size, checked against the data),
/// after the per-image pixel limit; nothing is decoded.
fn header(img: &pb::Image, field: &str, limits: &RequestLimits) -> Result<(u32, u32), ServeError> {
    let format = match format(img, field)? {
        None => {
            check_raw(img, field, limits)?;
            return Ok((img.width, img.height));
        }
        Some(f) => f,
    };
    let name = format_name(format);
    let read = || -> Result<(u32, u32), ServeError> {
        let (w, h) = reader(img, format, limits).into_decoder().map_err(undecodable(name, field))?.dimensions();
        check_pixels(u64::from(w), u64::from(h), field, limits)?;
        Ok((w, h))
    };
    // The header parsers read untrusted bytes too: a panic is bad input, not a server fault.
    std::panic::catch_unwind(read).unwrap_or_else(|_| {
        Err(ServeError::invalid(format!("{field}.data"), format!("undecodable {name}: the decoder failed")))
    })
}

/// Converts one image: raw RGB8 is checked against width × height × 3, JPEG/PNG are decoded
/// to RGB8 after their header passes the pixel limit.
pub fn image(img: pb::Image, field: &str, limits: &RequestLimits) -> Result<Image, ServeError> {
    match format(&img, field)? {
        None => raw_image(img, field, limits),
        Some(format) => decode_image(&img, format, field, limits),
    }
}

/// `None` for raw RGB8, else the file format.
fn format(img: &pb::Image, field: &str) -> Result<Option<ImageFormat>, ServeError> {
    let encoding = pb::ImageEncoding::try_from(img.encoding)
        .map_err(|_| ServeError::invalid(format!("{field}.encoding"), format!("unknown value {}", img.encoding)))?;
    Ok(Some(match encoding {
        pb::ImageEncoding::Rgb8 => return Ok(None),
        pb::ImageEncoding::Jpeg => ImageFormat::Jpeg,
        pb::ImageEncoding::Png => ImageFormat::Png,
        pb::ImageEncoding::Unspecified => match image::guess_format(&img.data) {
            Ok(f @ (ImageFormat::Jpeg | ImageFormat::Png)) => f,
            _ if img.data.is_empty() => return Err(ServeError::invalid(format!("{field}.data"), "empty")),
            _ => {
                return Err(ServeError::invalid(
                    format!("{field}.data"),
                    "neither a JPEG nor a PNG file; set encoding = IMAGE_ENCODING_RGB8 for raw pixels",
                ));
            }
        },
    }))
}

fn format_name(format: ImageFormat) -> &'static str {
    if format == ImageFormat::Jpeg { "JPEG" } else { "PNG" }
}

fn undecodable<'a>(name: &'a str, field: &'a str) -> impl Fn(image::ImageError) -> ServeError + 'a {
    move |e| ServeError::invalid(format!("{field}.data"), format!("undecodable {name}: {e}"))
}

fn reader<'a>(img: &'a pb::Image, format: ImageFormat, limits: &RequestLimits) -> ImageReader<Cursor<&'a [u8]>> {
    let mut reader = ImageReader::with_format(Cursor::new(&img.data[..]), format);
    let mut decode_limits = image::Limits::default();
    decode_limits.max_alloc = Some(limits.max_image_pixels * RGB_CHANNELS * DECODE_ALLOC_FACTOR);
    reader.limits(decode_limits);
    reader
}

fn check_pixels(width: u64, height: u64, field: &str, limits: &RequestLimits) -> Result<(), ServeError> {
    let pixels = width * height;
    if pixels > limits.max_image_pixels {
        return Err(ServeError::invalid(
            field,
            format!("{width}x{height} = {pixels} pixels exceeds the server's limit of {}", limits.max_image_pixels),
        ));
    }
    Ok(())
}

fn check_raw(img: &pb::Image, field: &str, limits: &RequestLimits) -> Result<(), ServeError> {
    if img.width == 0 || img.height == 0 {
        return Err(ServeError::invalid(
            field,
            format!("raw RGB8 needs width and height (got {}x{})", img.width, img.height),
        ));
    }
    let (w, h) = (u64::from(img.width), u64::from(img.height));
    check_pixels(w, h, field, limits)?;
    let expected = w * h * RGB_CHANNELS;
    if img.data.len() as u64 != expected {
        return Err(ServeError::invalid(
            field,
            format!("raw image has {} bytes, expected {expected} ({w}x{h}x3)", img.data.len()),
        ));
    }
    Ok(())
}

fn raw_image(img: pb::Image, field: &str, limits: &RequestLimits) -> Result<Image, ServeError> {
    check_raw(&img, field, limits)?;
    Ok(Image { height: img.height as usize, width: img.width as usize, pixels: Pixels::Rgb8(img.data) })
}

fn decode_image(
    img: &pb::Image,
    format: ImageFormat,
    field: &str,
    limits: &RequestLimits,
) -> Result<Image, ServeError> {
    let name = format_name(format);
    // The decoders parse untrusted bytes: a panic inside one is bad input, not a server fault.
    std::panic::catch_unwind(|| decode_unguarded(img, format, name, field, limits)).unwrap_or_else(|_| {
        Err(ServeError::invalid(format!("{field}.data"), format!("undecodable {name}: the decoder failed")))
    })
}

fn decode_unguarded(
    img: &pb::Image,
    format: ImageFormat,
    name: &str,
    field: &str,
    limits: &RequestLimits,
) -> Result<Image, ServeError> {
    let bad = undecodable(name, field);
    let decoder = reader(img, format, limits).into_decoder().map_err(&bad)?;
    let (w, h) = decoder.dimensions();
    check_pixels(u64::from(w), u64::from(h), field, limits)?;
    if (img.width != 0 && img.width != w) || (img.height != 0 && img.height != h) {
        return Err(ServeError::invalid(
            field,
            format!("the {name} is {w}x{h} but the request says {}x{}", img.width, img.height),
        ));
    }
    if w == 0 || h == 0 {
        return Err(ServeError::invalid(field, format!("empty {name} ({w}x{h})")));
    }
    let rgb = DynamicImage::from_decoder(decoder).map_err(&bad)?.into_rgb8();
    Ok(Image { height: h as usize, width: w as usize, pixels: Pixels::Rgb8(rgb.into_raw()) })
}

/// Converts sampler controls; `field` is the message's path.
pub fn sampling(s: Option<pb::Sampling>, field: &str, limits: &ModelLimits) -> Result<Sampling, ServeError> {
    let Some(s) = s else { return Ok(Sampling::default()) };
    if let Some(max) = limits.num_steps
        && s.num_steps as usize > max
    {
        return Err(ServeError::invalid(
            format!("{field}.num_steps"),
            format!("{} exceeds the server's limit of {max} for this model", s.num_steps),
        ));
    }
    let noise = match s.noise {
        Some(t) if !(t.shape.is_empty() && t.values.is_empty()) => Some(noise(t, &format!("{field}.noise"))?),
        _ => None,
    };
    Ok(Sampling { seed: s.seed, noise, num_steps: (s.num_steps > 0).then_some(s.num_steps as usize) })
}

fn noise(t: pb::Tensor, field: &str) -> Result<Noise, ServeError> {
    let shape: Vec<usize> = t.shape.iter().map(|&d| d as usize).collect();
    // The dims come from the client: a product that overflows is a bad shape, not a panic.
    let Some(n) = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)) else {
        return Err(ServeError::invalid(format!("{field}.shape"), format!("{shape:?} has too many elements")));
    };
    if t.values.len() != n {
        return Err(ServeError::invalid(
            format!("{field}.values"),
            format!("{} values for shape {shape:?} ({n})", t.values.len()),
        ));
    }
    check_finite(&t.values, &format!("{field}.values"))?;
    Ok(Noise { shape, values: t.values })
}

/// An action chunk on the wire.
pub fn chunk_to_pb(chunk: ActionChunk) -> pb::ActionChunk {
    pb::ActionChunk {
        steps: chunk.steps as u32,
        dim: chunk.dim as u32,
        values: chunk.values,
        tokens: chunk.tokens.unwrap_or_default(),
    }
}

/// Predicted tracks on the wire.
pub fn tracks_to_pb(tracks: PointTracks) -> pb::PointTracks {
    pb::PointTracks {
        num_points: tracks.num_points as u32,
        frames: tracks.horizon as u32,
        xyz: tracks.xyz,
        valid: tracks.valid,
    }
}

/// The wire value of a family.
pub fn family_to_pb(f: Family) -> pb::Family {
    match f {
        Family::Pi0 => pb::Family::Pi0,
        Family::Pi05 => pb::Family::Pi05,
        Family::OpenVla => pb::Family::Openvla,
        Family::OpenVlaOft => pb::Family::OpenvlaOft,
        Family::Octo => pb::Family::Octo,
    }
}

/// The wire value of a stage.
pub fn stage_to_pb(s: Stage) -> pb::Stage {
    match s {
        Stage::Action => pb::Stage::Action,
        Stage::Affordance => pb::Stage::Affordance,
    }
}

/// Where a `ModelInfo` comes from besides the spec.
#[derive(Debug, Clone)]
pub struct ModelDescription<'a> {
    /// Model name.
    pub name: &'a str,
    /// Checkpoint content hash.
    pub version: &'a str,
    /// Where it was loaded from (a path, or `embedded:<name>` for the built-in default); only
    /// its last component is published (see [`public_source`]).
    pub source: &'a str,
    /// Device name, e.g. `cpu`.
    pub device: &'a str,
    /// Batching limits.
    pub batching: pb::BatchingInfo,
}

/// What `ModelInfo.source` says of a model's origin: the checkpoint directory's name, never
/// the path to it (which tells a caller the server's file layout and user names). Sources
/// that are not paths (`embedded:pi0_tiny`) pass unchanged.
pub fn public_source(source: &str) -> String {
    std::path::Path::new(source)
        .components()
        .filter_map(|c| match c {
            std::path::Component::Normal(name) => name.to_str(),
            _ => None,
        })
        .next_back()
        .unwrap_or_default()
        .to_string()
}

/// Describes a model for `ListModels` / `GetModel`.
pub fn model_info(spec: &PolicySpec, d: ModelDescription<'_>) -> pb::ModelInfo {
    pb::ModelInfo {
        name: d.name.to_string(),
        family: family_to_pb(spec.family) as i32,
        stage: stage_to_pb(spec.stage) as i32,
        version: d.version.to_string(),
        source: public_source(d.source),
        cameras: spec
            .cameras
            .iter()
            .map(|c| pb::CameraInfo {
                name: c.name.clone(),
                width: c.width as u32,
                height: c.height as u32,
                required: c.required,
            })
            .collect(),
        state_dim: spec.state_dim.unwrap_or(0) as u32,
        action_dim: spec.action_dim as u32,
        action_names: spec.action_names.clone(),
        chunk_size: spec.chunk_size as u32,
        history_frames: spec.history_frames as u32,
        num_steps: spec.num_steps.unwrap_or(0) as u32,
        noise_shape: spec.noise_shape.iter().flatten().map(|&d| d as u32).collect(),
        affordance: spec.affordance.as_ref().map(|a| pb::AffordanceInfo {
            num_points: a.num_points as u32,
            context_frames: a.context_frames as u32,
            horizon: a.horizon as u32,
            frame: a.frame.clone(),
        }),
        normalized: spec.normalized,
        unnorm_keys: spec.unnorm_keys.clone(),
        default_unnorm_key: spec.default_unnorm_key.clone().unwrap_or_default(),
        device: d.device.to_string(),
        dtype: spec.dtype.clone(),
        batching: Some(d.batching),
        needs_instruction: spec.needs_instruction,
        // Filled by the service, which holds the server's limits (`ModelLimits::to_pb`).
        limits: None,
    }
}

/// Microseconds, saturating.
pub fn micros(d: Duration) -> u64 {
    u64::try_from(d.as_micros()).unwrap_or(u64::MAX)
}

/// Parses a `grpc-timeout` header value (`1-8 digits` + `H|M|S|m|u|n`, gRPC over HTTP/2 spec).
pub fn parse_grpc_timeout(value: &str) -> Option<Duration> {
    const MAX_DIGITS: usize = 8;
    let (&unit, digits) = value.as_bytes().split_last()?;
    if digits.is_empty() || digits.len() > MAX_DIGITS || !digits.iter().all(u8::is_ascii_digit) {
        return None;
    }
    let n = digits.iter().fold(0u64, |n, d| n * 10 + u64::from(d - b'0'));
    Some(match unit {
        b'H' => Duration::from_secs(n * 3600),
        b'M' => Duration::from_secs(n * 60),
        b'S' => Duration::from_secs(n),
        b'm' => Duration::from_millis(n),
        b'u' => Duration::from_micros(n),
        b'n' => Duration::from_nanos(n),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn published_sources_are_names_not_paths() {
        assert_eq!(public_source("/home/robot/checkpoints/pi0_libero"), "pi0_libero");
        assert_eq!(public_source("/home/robot/checkpoints/pi0_libero/"), "pi0_libero");
        assert_eq!(public_source("ckpts/./octo"), "octo");
        assert_eq!(public_source("embedded:pi0_tiny"), "embedded:pi0_tiny");
        assert_eq!(public_source("/"), "");
    }

    fn limits() -> RequestLimits {
        RequestLimits { max_image_pixels: 64 * 64, ..Default::default() }
    }

    fn model_limits() -> ModelLimits {
        ModelLimits {
            server: limits(),
            history_frames: 0,
            prompt: None,
            num_steps: Some(10),
            points: None,
            pixels: None,
        }
    }

    fn field_of(e: ServeError) -> String {
        match e {
            ServeError::Policy(a4a_models::PolicyError::InvalidInput { field, .. }) => field,
            other => panic!("not an invalid-input error: {other}"),
        }
    }

    fn encoded(format: ImageFormat, w: u32, h: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7) as u8, (y * 5) as u8, 100]));
        let mut out = Cursor::new(Vec::new());
        DynamicImage::ImageRgb8(img).write_to(&mut out, format).expect("encode");
        out.into_inner()
    }

    #[test]
    fn raw_images_are_checked_against_their_size() {
        let ok = pb::Image { data: vec![1; 4 * 2 * 3], encoding: 1, width: 4, height: 2 };
        let img = image(ok.clone(), "f", &limits()).expect("valid");
        assert_eq!((img.width, img.height), (4, 2));
        let short = pb::Image { data: vec![1; 5], ..ok.clone() };
        let e = image(short, "observation.images[\"front\"]", &limits()).unwrap_err();
        assert!(e.to_string().contains("raw image has 5 bytes, expected 24 (4x2x3)"), "{e}");
        assert_eq!(field_of(e), "observation.images[\"front\"]");
        let no_size = pb::Image { width: 0, ..ok };
        assert!(image(no_size, "f", &limits()).is_err());
    }

    #[test]
    fn png_and_jpeg_decode_and_detect() {
        for format in [ImageFormat::Png, ImageFormat::Jpeg] {
            let data = encoded(format, 16, 8);
            let img = image(pb::Image { data, encoding: 0, width: 0, height: 0 }, "f", &limits()).expect("decodes");
            assert_eq!((img.width, img.height), (16, 8));
            assert!(matches!(img.pixels, Pixels::Rgb8(ref p) if p.len() == 16 * 8 * 3));
        }
        let png = encoded(ImageFormat::Png, 16, 8);
        let wrong = pb::Image { data: png, encoding: pb::ImageEncoding::Png as i32, width: 15, height: 8 };
        assert!(image(wrong, "f", &limits()).unwrap_err().to_string().contains("16x8"));
    }

    #[test]
    fn undecodable_and_oversized_images_name_the_field() {
        let junk = pb::Image { data: vec![0xFF, 0xD8, 0xFF, 0, 1, 2], encoding: 0, width: 0, height: 0 };
        assert_eq!(field_of(image(junk, "cam", &limits()).unwrap_err()), "cam.data");
        let big = encoded(ImageFormat::Png, 65, 64);
        let e = image(pb::Image { data: big, encoding: 0, width: 0, height: 0 }, "cam", &limits()).unwrap_err();
        assert!(e.to_string().contains("exceeds the server's limit of 4096"), "{e}");
        let raw_big = pb::Image { data: vec![0; 65 * 64 * 3], encoding: 1, width: 65, height: 64 };
        assert!(image(raw_big, "cam", &limits()).is_err());
        let text = pb::Image { data: b"hello".to_vec(), encoding: 0, width: 0, height: 0 };
        assert!(image(text, "cam", &limits()).unwrap_err().to_string().contains("neither a JPEG nor a PNG"));
    }

    #[test]
    fn corrupted_files_are_errors_not_panics() {
        // Every truncation and a sweep of byte flips of a small JPEG and PNG: each must come
        // back as Ok or an invalid-input error on the image's field.
        for format in [ImageFormat::Jpeg, ImageFormat::Png] {
            let good = encoded(format, 12, 10);
            let mut variants: Vec<Vec<u8>> = (0..good.len()).map(|n| good[..n].to_vec()).collect();
            for i in (0..good.len()).step_by(3) {
                for flip in [0x01u8, 0x80, 0xFF] {
                    let mut v = good.clone();
                    v[i] ^= flip;
                    variants.push(v);
                }
            }
            for data in variants {
                let encoding = if format == ImageFormat::Jpeg { 2 } else { 3 };
                match image(pb::Image { data, encoding, width: 0, height: 0 }, "cam", &limits()) {
                    Ok(img) => assert_eq!(img.check("cam").ok(), Some(())),
                    Err(e) => assert!(field_of(e).starts_with("cam"), "wrong field"),
                }
            }
        }
    }

    #[test]
    fn noise_shape_and_finiteness() {
        let s = pb::Sampling {
            seed: None,
            noise: Some(pb::Tensor { shape: vec![2, 2], values: vec![0.0, 1.0, f32::NAN, 2.0] }),
            num_steps: 0,
        };
        assert_eq!(field_of(sampling(Some(s), "sampling", &model_limits()).unwrap_err()), "sampling.noise.values[2]");
        let s =
            pb::Sampling { seed: Some(3), noise: Some(pb::Tensor { shape: vec![3], values: vec![0.0] }), num_steps: 4 };
        assert_eq!(field_of(sampling(Some(s), "sampling", &model_limits()).unwrap_err()), "sampling.noise.values");
        let huge = vec![u32::MAX; 3];
        let s = pb::Sampling { seed: None, noise: Some(pb::Tensor { shape: huge, values: vec![] }), num_steps: 0 };
        assert_eq!(field_of(sampling(Some(s), "sampling", &model_limits()).unwrap_err()), "sampling.noise.shape");
        let s = pb::Sampling { seed: Some(3), noise: None, num_steps: 4 };
        assert_eq!(
            sampling(Some(s), "sampling", &model_limits()).expect("ok"),
            Sampling { seed: Some(3), noise: None, num_steps: Some(4) }
        );
    }

    #[test]
    fn grpc_timeout_values() {
        assert_eq!(parse_grpc_timeout("250m"), Some(Duration::from_millis(250)));
        assert_eq!(parse_grpc_timeout("3S"), Some(Duration::from_secs(3)));
        assert_eq!(parse_grpc_timeout("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse_grpc_timeout("99999999u"), Some(Duration::from_micros(99_999_999)));
        assert_eq!(parse_grpc_timeout("123456789n"), None);
        assert_eq!(parse_grpc_timeout("m"), None);
        assert_eq!(parse_grpc_timeout("5x"), None);
        assert_eq!(parse_grpc_timeout(""), None);
        assert_eq!(parse_grpc_timeout("5\u{e9}"), None);
    }
}
