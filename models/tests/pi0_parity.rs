//! π0 / π0.5 against lerobot 0.6.1: the cases in `fixtures/pi0/cases/` were produced by
//! `tests/parity/pi0/run.sh` (real preprocessor → `predict_action_chunk(noise=…)` →
//! postprocessor). Intermediates are compared first so that a failure says where.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use a4a_models::batch_io::{self, BatchOptions};
use a4a_models::policies::pi0::Pi0Policy;
use a4a_models::{Output, Policy, Prepared};
use anyhow::{Context, Result, ensure};
use candle_core::{DType, Device, IndexOp, Tensor};

/// Final actions, robot units, F32.
const ACTION_TOL: f32 = 1e-4;
/// Preprocessed pixels (bilinear resize, [-1, 1]).
const IMAGE_TOL: f32 = 1e-6;
/// Prefix embeddings and one-step velocity.
const HIDDEN_TOL: f32 = 1e-5;
/// Stride of the stored preprocessed-image samples.
const SUBSAMPLE: usize = 8;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/pi0")
}

fn load(path: &Path) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(path, &Device::Cpu).with_context(|| path.display().to_string())
}

fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    ensure!(a.dims() == b.dims(), "shapes differ: {:?} vs {:?}", a.dims(), b.dims());
    let a = a.to_dtype(DType::F32)?;
    let b = b.to_dtype(DType::F32)?;
    Ok((a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?)
}

struct Case {
    policy: Pi0Policy,
    prepared: Vec<Prepared>,
    expected: HashMap<String, Tensor>,
}

fn case(name: &str) -> Result<Case> {
    let cases: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(root().join("cases/cases.json"))?)?;
    let model = cases[name]["model"].as_str().context("case without a model")?;
    let policy = Pi0Policy::load(&root().join(model), None, &Device::Cpu)?;
    let requests = batch_io::read_requests(
        &root().join(format!("cases/{name}.in.safetensors")),
        &policy,
        &BatchOptions::default(),
    )?;
    let prepared = requests.iter().map(|r| policy.prepare(r)).collect::<a4a_models::Result<Vec<_>>>()?;
    let expected = load(&root().join(format!("cases/{name}.expected.safetensors")))?;
    Ok(Case { policy, prepared, expected })
}

fn actions(outputs: &[Output]) -> Result<Tensor> {
    let mut rows = Vec::new();
    for o in outputs {
        let Output::Actions(a) = o else { anyhow::bail!("not an action chunk") };
        rows.push(Tensor::from_vec(a.values.clone(), (a.steps, a.dim), &Device::Cpu)?);
    }
    Ok(Tensor::stack(&rows, 0)?)
}

/// Checks every stage against lerobot and returns the final max |Δaction|.
fn check(name: &str) -> Result<f32> {
    Device::Cpu.with_context(|| check_inner(name))
}

fn check_inner(name: &str) -> Result<f32> {
    let Case { policy, prepared, expected } = case(name)?;
    let refs: Vec<&Prepared> = prepared.iter().collect();
    let inputs = policy.batch_inputs(&refs)?;
    let model = policy.model();
    let patches = model.vision_config().num_patches();

    // Language: our prompt and tokenizer against lerobot's processor (trailing padding trimmed).
    let seq_len = inputs.tokens.dim(1)?;
    let want_tokens = &expected["lang_tokens"];
    let want_mask = expected["lang_mask"].to_dtype(DType::U8)?.to_vec2::<u8>()?;
    ensure!(
        want_mask.iter().all(|m| m[seq_len..].iter().all(|&v| v == 0)),
        "{name}: lerobot has tokens past {seq_len}"
    );
    let got_tokens = inputs.tokens.to_dtype(DType::I64)?;
    ensure!(max_diff(&got_tokens, &want_tokens.narrow(1, 0, seq_len)?)? == 0.0, "{name}: token ids differ");
    for (b, m) in inputs.lang_mask.iter().enumerate() {
        let want: Vec<bool> = want_mask[b][..seq_len].iter().map(|&v| v != 0).collect();
        ensure!(m == &want, "{name}: attention mask of item {b} differs");
    }

    // Images: present cameras come first in lerobot's list too.
    for (i, img) in inputs.images.iter().enumerate() {
        let side = img.dim(2)?;
        let idx = Tensor::arange_step(0u32, side as u32, SUBSAMPLE as u32, &Device::Cpu)?;
        let sub = img.index_select(&idx, 2)?.index_select(&idx, 3)?;
        let d = max_diff(&sub, &expected[&format!("image_{i}")])?;
        ensure!(d <= IMAGE_TOL, "{name}: preprocessed image {i} differs by {d}");
    }
    if let (Some(state), Some(want)) = (&inputs.state, expected.get("state_normalized")) {
        let d = max_diff(&state.narrow(1, 0, want.dim(1)?)?, want)?;
        ensure!(d <= 1e-6, "{name}: normalised state differs by {d}");
    }

    // Prefix embeddings: lerobot also embeds the missing cameras (masked); we skip them.
    let prefix = model.embed_prefix(&inputs.images, &inputs.tokens)?;
    let want_prefix = &expected["prefix_embs"];
    let n_img = inputs.images.len() * patches;
    let total_img = expected["image_masks"].dim(1)? * patches;
    let d_img = max_diff(&prefix.narrow(1, 0, n_img)?, &want_prefix.narrow(1, 0, n_img)?)?;
    let d_lang = max_diff(&prefix.narrow(1, n_img, seq_len)?, &want_prefix.narrow(1, total_img, seq_len)?)?;
    ensure!(
        d_img <= HIDDEN_TOL && d_lang <= HIDDEN_TOL,
        "{name}: prefix embeddings differ (images {d_img}, language {d_lang})"
    );

    // One velocity evaluation at t = 1 against the cached prefix.
    let cache = model.prefill(&prefix, &inputs.prefix_pad(patches))?;
    let v = model.velocity(&cache, &inputs.noise, 1.0, inputs.state.as_ref())?;
    let d_v = max_diff(&v, &expected["velocity_t1"])?;
    ensure!(d_v <= HIDDEN_TOL, "{name}: velocity at t=1 differs by {d_v}");

    let normalized = policy.run(&inputs)?;
    let dim = policy.spec().action_dim;
    let d_norm = max_diff(&normalized.narrow(2, 0, dim)?, &expected["action_normalized"])?;
    let got = actions(&policy.forward(&refs, &mut a4a_models::NoEvents)?)?;
    let d = max_diff(&got, &expected["action"])?;
    ensure!(d <= ACTION_TOL, "{name}: actions differ by {d} (normalised {d_norm})");
    eprintln!(
        "{name}: max |Δaction| {d:.2e}, normalised {d_norm:.2e}, velocity {d_v:.2e}, prefix {d_img:.2e}/{d_lang:.2e}"
    );
    Ok(d)
}

#[test]
fn pi0_batch_of_two_with_resized_cameras() -> Result<()> {
    check("pi0_batch2").map(drop)
}

#[test]
fn pi05_batch_of_two_with_state_outside_the_unit_range() -> Result<()> {
    check("pi05_batch2").map(drop)
}

#[test]
fn pi0_missing_camera() -> Result<()> {
    check("pi0_missing_camera").map(drop)
}

#[test]
fn pi05_openpi_key_layout_without_embed_tokens() -> Result<()> {
    check("pi05_openpi_layout").map(drop)
}

#[test]
fn one_euler_step_is_noise_minus_velocity() -> Result<()> {
    Device::Cpu.with_context(|| {
        let Case { policy, prepared, expected } = case("pi0_batch2")?;
        let refs: Vec<&Prepared> = prepared.iter().collect();
        let mut inputs = policy.batch_inputs(&refs)?;
        inputs.num_steps = 1;
        let got = policy.run(&inputs)?;
        let want = (&inputs.noise - &expected["velocity_t1"])?;
        let d = max_diff(&got, &want)?;
        ensure!(d <= HIDDEN_TOL, "one step differs by {d}");
        Ok(())
    })
}

/// "A batch of N equals N singles" for both models: lerobot pads every prompt to the same
/// length, a4a trims to the batch's longest, so this also proves the trimming exact.
#[test]
fn batch_of_two_equals_two_singles() -> Result<()> {
    Device::Cpu.with_context(|| {
        for name in ["pi0_batch2", "pi05_batch2", "pi05_openpi_layout"] {
            let Case { policy, prepared, .. } = case(name)?;
            let refs: Vec<&Prepared> = prepared.iter().collect();
            let batched = actions(&policy.forward(&refs, &mut a4a_models::NoEvents)?)?;
            for (i, p) in prepared.iter().enumerate() {
                let single = actions(&policy.forward(&[p], &mut a4a_models::NoEvents)?)?;
                let d = max_diff(&batched.i(i..i + 1)?, &single)?;
                ensure!(d <= 1e-5, "{name}: item {i} differs by {d} between batch and single");
            }
        }
        Ok(())
    })
}

#[test]
fn resize_with_pad_matches_torch() -> Result<()> {
    let t = load(&root().join("cases/resize.safetensors"))?;
    for i in 0.. {
        let Some(input) = t.get(&format!("in_{i}")) else { break };
        let want = &t[&format!("out_{i}")];
        let (h, w, _) = input.dims3()?;
        let (oh, ow, _) = want.dims3()?;
        let chw = a4a_models::preprocess::hwc_to_chw(&input.flatten_all()?.to_vec1::<f32>()?, h, w, 3);
        let got = a4a_models::preprocess::resize_with_pad(&chw, 3, h, w, oh, ow);
        let got = Tensor::from_vec(got, (3, oh, ow), &Device::Cpu)?.permute((1, 2, 0))?;
        let d = max_diff(&got, want)?;
        ensure!(d <= IMAGE_TOL, "resize {i} ({h}x{w} → {oh}x{ow}) differs by {d}");
    }
    Ok(())
}
