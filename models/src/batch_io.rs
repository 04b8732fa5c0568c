//! Safetensors batches with LeRobot's names, in and out: the file format of the offline runner
//! (`a4a-server predict`) and of every parity fixture.
//!
//! Inputs (batch dimension B first):
//! - `observation.images.<camera>`: float32 `[B,3,H,W]` in [0,1], or uint8 `[B,H,W,3]`;
//! - `observation.state`: float32 `[B,S]` in robot units;
//! - `noise`: float32 `[B, ...]`, one explicit noise tensor per sample;
//! - the instruction, either as metadata `task` (a JSON list of B strings) or pre-tokenised as
//!   `observation.language.tokens` int64 `[B,L]` + `observation.language.attention_mask`
//!   (uint8 or bool `[B,L]`);
//! - stage one: `observation.points` float32 `[B,N,C,3]` and optionally
//!   `observation.points_valid` (uint8 or bool `[B,N]`);
//! - earlier frames (models with an observation window, e.g. Octo): `history.<k>.` followed by
//!   the names above (`history.<k>.observation.images.<camera>`, `history.<k>.observation.state`),
//!   k = 0 the oldest, and optionally `history.<k>.valid` (uint8 or bool `[B]`): sample b gets
//!   frame k in its `Observation::history` only where it is non-zero (default: all valid).
//!
//! Outputs: `action` float32 `[B,chunk,dim]` in robot units, `action_tokens` int64
//! `[B,chunk*dim]` for token models, `tracks` float32 `[B,N,H,3]` and `tracks_valid` uint8
//! `[B,N]` for affordance models.

use std::collections::HashMap;
use std::path::Path;

use safetensors::SafeTensors;
use safetensors::tensor::{Dtype, TensorView};

use crate::error::{PolicyError, Result};
use crate::policy::{Frame, Image, Instruction, Noise, Output, PointQuery, Policy, Prepared, Request};

/// Per-batch settings of [`read_requests`] that the file does not carry.
#[derive(Debug, Clone, Default)]
pub struct BatchOptions {
    /// Sample `i` gets seed `seed + i` (when the file has no `noise`).
    pub seed: Option<u64>,
    /// Denoising steps for every sample.
    pub num_steps: Option<usize>,
    /// Un-normalisation key for every sample.
    pub unnorm_key: Option<String>,
    /// Future steps for affordance requests; `None` means the model's horizon.
    pub horizon: Option<usize>,
}

const IMAGE_PREFIX: &str = "observation.images.";
const HISTORY_PREFIX: &str = "history.";

/// Reads a batch file into one [`Request`] per sample.
pub fn read_requests(path: &Path, policy: &dyn Policy, opts: &BatchOptions) -> Result<Vec<Request>> {
    let bytes = std::fs::read(path).map_err(|e| PolicyError::checkpoint(path, e.to_string()))?;
    let err = |reason: String| PolicyError::checkpoint(path, reason);
    let st = SafeTensors::deserialize(&bytes).map_err(|e| err(format!("not a safetensors file: {e}")))?;
    let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| err(e.to_string()))?;
    let metadata: HashMap<String, String> = meta.metadata().clone().unwrap_or_default();

    let batch = st
        .tensors()
        .iter()
        .filter(|(name, _)| name.starts_with("observation.") || name == "noise")
        .map(|(_, t)| t.shape().first().copied().unwrap_or(0))
        .max()
        .ok_or_else(|| err("no `observation.*` tensors".into()))?;
    let mut requests: Vec<Request> = (0..batch).map(|_| Request::default()).collect();

    let mut names: Vec<String> = st.names().into_iter().map(str::to_string).collect();
    names.sort();
    let mut history: std::collections::BTreeMap<usize, (Vec<Frame>, Vec<bool>)> = Default::default();
    for name in &names {
        let view = st.tensor(name).map_err(|e| err(e.to_string()))?;
        let shape = view.shape().to_vec();
        if shape.first() != Some(&batch) {
            return Err(err(format!("{name}: batch dimension {:?} differs from {batch}", shape.first())));
        }
        if let Some(camera) = name.strip_prefix(IMAGE_PREFIX) {
            for (i, req) in requests.iter_mut().enumerate() {
                let img = image_item(&view, i).map_err(|r| err(format!("{name}: {r}")))?;
                req.observation.images.push((camera.to_string(), img));
            }
        } else if name == "observation.state" {
            let rows = f32_rows(&view).map_err(|r| err(format!("{name}: {r}")))?;
            for (req, row) in requests.iter_mut().zip(rows) {
                req.observation.state = Some(row);
            }
        } else if name == "noise" {
            let rows = f32_rows(&view).map_err(|r| err(format!("{name}: {r}")))?;
            for (req, row) in requests.iter_mut().zip(rows) {
                req.sampling.noise = Some(Noise { shape: shape[1..].to_vec(), values: row });
            }
        } else if let Some(rest) = name.strip_prefix(HISTORY_PREFIX) {
            let (k, field) = rest
                .split_once('.')
                .and_then(|(k, f)| k.parse::<usize>().ok().map(|k| (k, f)))
                .ok_or_else(|| err(format!("{name}: expected history.<k>.<name>")))?;
            let frames = history.entry(k).or_insert_with(|| (vec![Frame::default(); batch], vec![true; batch]));
            if let Some(camera) = field.strip_prefix(IMAGE_PREFIX) {
                for (i, frame) in frames.0.iter_mut().enumerate() {
                    let img = image_item(&view, i).map_err(|r| err(format!("{name}: {r}")))?;
                    frame.images.push((camera.to_string(), img));
                }
            } else if field == "observation.state" {
                let rows = f32_rows(&view).map_err(|r| err(format!("{name}: {r}")))?;
                for (frame, row) in frames.0.iter_mut().zip(rows) {
                    frame.state = Some(row);
                }
            } else if field == "valid" {
                frames.1 = bool_rows(&view)
                    .map_err(|r| err(format!("{name}: {r}")))?
                    .iter()
                    .map(|r| r.iter().all(|&b| b))
                    .collect();
            } else {
                return Err(err(format!("{name}: unknown history field")));
            }
        }
    }
    // Oldest first; a sample skips the frames marked invalid for it.
    for (frames, valid) in history.into_values() {
        for ((req, frame), ok) in requests.iter_mut().zip(frames).zip(valid) {
            if ok {
                req.observation.history.push(frame);
            }
        }
    }

    if let Some(tokens) = tensor_opt(&st, "observation.language.tokens") {
        let mask = tensor_opt(&st, "observation.language.attention_mask")
            .ok_or_else(|| err("observation.language.tokens without observation.language.attention_mask".into()))?;
        let ids = i64_rows(&tokens).map_err(|r| err(format!("observation.language.tokens: {r}")))?;
        let masks = bool_rows(&mask).map_err(|r| err(format!("observation.language.attention_mask: {r}")))?;
        for ((req, ids), mask) in requests.iter_mut().zip(ids).zip(masks) {
            req.observation.instruction = Instruction::Tokens { ids, mask };
        }
    } else if let Some(task) = metadata.get("task") {
        let tasks: Vec<String> = serde_json::from_str(task)
            .map_err(|e| err(format!("metadata `task` is not a JSON list of strings: {e}")))?;
        if tasks.len() != batch {
            return Err(err(format!("metadata `task` has {} entries for a batch of {batch}", tasks.len())));
        }
        for (req, task) in requests.iter_mut().zip(tasks) {
            req.observation.instruction = Instruction::Text(task);
        }
    }

    if let Some(points) = tensor_opt(&st, "observation.points") {
        let shape = points.shape().to_vec();
        if shape.len() != 4 || shape[3] != 3 {
            return Err(err(format!("observation.points: shape {shape:?}, expected [B,N,C,3]")));
        }
        let rows = f32_rows(&points).map_err(|r| err(format!("observation.points: {r}")))?;
        let valid = match tensor_opt(&st, "observation.points_valid") {
            Some(v) => bool_rows(&v).map_err(|r| err(format!("observation.points_valid: {r}")))?,
            None => vec![vec![true; shape[1]]; batch],
        };
        let horizon = opts.horizon.or(policy.spec().affordance.as_ref().map(|a| a.horizon)).unwrap_or(0);
        for ((req, xyz), valid) in requests.iter_mut().zip(rows).zip(valid) {
            req.points = Some(PointQuery { num_points: shape[1], frames: shape[2], xyz, valid, horizon });
        }
    }

    for (i, req) in requests.iter_mut().enumerate() {
        if req.sampling.noise.is_none() {
            req.sampling.seed = opts.seed.map(|s| s + i as u64);
        }
        req.sampling.num_steps = opts.num_steps;
        req.unnorm_key = opts.unnorm_key.clone();
    }
    Ok(requests)
}

/// Prepares every request and runs them in batches of equal batch keys, keeping order.
pub fn run_requests(policy: &dyn Policy, requests: &[Request]) -> Result<Vec<Output>> {
    let prepared: Vec<Prepared> = requests.iter().map(|r| policy.prepare(r)).collect::<Result<_>>()?;
    let mut outputs: Vec<Option<Output>> = vec![None; prepared.len()];
    let mut done = vec![false; prepared.len()];
    for i in 0..prepared.len() {
        if done[i] {
            continue;
        }
        let members: Vec<usize> =
            (i..prepared.len()).filter(|&j| !done[j] && prepared[j].batch_key() == prepared[i].batch_key()).collect();
        let batch: Vec<&Prepared> = members.iter().map(|&j| &prepared[j]).collect();
        let outs = policy.forward(&batch, &mut crate::policy::NoEvents)?;
        if outs.len() != members.len() {
            return Err(PolicyError::Internal(format!("{} outputs for a batch of {}", outs.len(), members.len())));
        }
        for (j, out) in members.into_iter().zip(outs) {
            outputs[j] = Some(out);
            done[j] = true;
        }
    }
    Ok(outputs.into_iter().flatten().collect())
}

/// Writes outputs under the names in the module docs.
pub fn write_outputs(path: &Path, outputs: &[Output]) -> Result<()> {
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    let actions: Vec<_> =
        outputs.iter().filter_map(|o| if let Output::Actions(a) = o { Some(a) } else { None }).collect();
    let tracks: Vec<_> =
        outputs.iter().filter_map(|o| if let Output::Tracks(t) = o { Some(t) } else { None }).collect();
    if let Some(first) = actions.first() {
        if actions.iter().any(|a| a.steps != first.steps || a.dim != first.dim) {
            return Err(PolicyError::Internal("action chunks of different shapes in one batch".into()));
        }
        let values: Vec<f32> = actions.iter().flat_map(|a| a.values.iter().copied()).collect();
        tensors.push(("action".into(), Dtype::F32, vec![actions.len(), first.steps, first.dim], le_bytes(&values)));
        if actions.iter().all(|a| a.tokens.is_some()) {
            let ids: Vec<i64> = actions.iter().flat_map(|a| a.tokens.iter().flatten().copied()).collect();
            let bytes = ids.iter().flat_map(|v| v.to_le_bytes()).collect();
            tensors.push(("action_tokens".into(), Dtype::I64, vec![actions.len(), first.steps * first.dim], bytes));
        }
    }
    if let Some(first) = tracks.first() {
        if tracks.iter().any(|t| t.num_points != first.num_points || t.horizon != first.horizon) {
            return Err(PolicyError::Internal("point tracks of different shapes in one batch".into()));
        }
        let values: Vec<f32> = tracks.iter().flat_map(|t| t.xyz.iter().copied()).collect();
        let shape = vec![tracks.len(), first.num_points, first.horizon, 3];
        tensors.push(("tracks".into(), Dtype::F32, shape, le_bytes(&values)));
        let valid: Vec<u8> = tracks.iter().flat_map(|t| t.valid.iter().map(|&v| u8::from(v))).collect();
        tensors.push(("tracks_valid".into(), Dtype::U8, vec![tracks.len(), first.num_points], valid));
    }
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(name, dtype, shape, data)| {
            TensorView::new(*dtype, shape.clone(), data)
                .map(|v| (name.clone(), v))
                .map_err(|e| PolicyError::Internal(format!("{name}: {e}")))
        })
        .collect::<Result<_>>()?;
    safetensors::serialize_to_file(views, None, path).map_err(|e| PolicyError::checkpoint(path, e.to_string()))
}

fn le_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn tensor_opt<'a>(st: &'a SafeTensors<'a>, name: &str) -> Option<TensorView<'a>> {
    st.tensor(name).ok()
}

fn per_item(view: &TensorView<'_>) -> usize {
    view.shape()[1..].iter().product()
}

fn f32_rows(view: &TensorView<'_>) -> std::result::Result<Vec<Vec<f32>>, String> {
    if view.dtype() != Dtype::F32 {
        return Err(format!("dtype {:?}, expected F32", view.dtype()));
    }
    let n = per_item(view);
    let values: Vec<f32> = view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    Ok(values.chunks(n.max(1)).map(<[f32]>::to_vec).collect())
}

fn i64_rows(view: &TensorView<'_>) -> std::result::Result<Vec<Vec<i64>>, String> {
    if view.dtype() != Dtype::I64 {
        return Err(format!("dtype {:?}, expected I64", view.dtype()));
    }
    let n = per_item(view);
    let values: Vec<i64> =
        view.data().chunks_exact(8).map(|b| i64::from_le_bytes(b.try_into().unwrap_or([0; 8]))).collect();
    Ok(values.chunks(n.max(1)).map(<[i64]>::to_vec).collect())
}

fn bool_rows(view: &TensorView<'_>) -> std::result::Result<Vec<Vec<bool>>, String> {
    if !matches!(view.dtype(), Dtype::U8 | Dtype::BOOL) {
        return Err(format!("dtype {:?}, expected U8 or BOOL", view.dtype()));
    }
    let n = per_item(view);
    Ok(view.data().chunks(n.max(1)).map(|r| r.iter().map(|&b| b != 0).collect()).collect())
}

/// Sample `i` of an image tensor, as an HWC [`Image`].
fn image_item(view: &TensorView<'_>, i: usize) -> std::result::Result<Image, String> {
    let shape = view.shape();
    match (view.dtype(), shape) {
        (Dtype::F32, [_, 3, h, w]) => {
            let (h, w) = (*h, *w);
            let n = 3 * h * w;
            let chw: Vec<f32> = view.data()[i * n * 4..(i + 1) * n * 4]
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            let mut hwc = vec![0f32; n];
            for c in 0..3 {
                for p in 0..h * w {
                    hwc[p * 3 + c] = chw[c * h * w + p];
                }
            }
            Image::f32(h, w, hwc).map_err(|e| e.to_string())
        }
        (Dtype::U8, [_, h, w, 3]) => {
            let n = h * w * 3;
            Image::rgb8(*h, *w, view.data()[i * n..(i + 1) * n].to_vec()).map_err(|e| e.to_string())
        }
        (dtype, shape) => Err(format!("{dtype:?} {shape:?}; expected float32 [B,3,H,W] or uint8 [B,H,W,3]")),
    }
}
