//! OpenVLA and OpenVLA-OFT loaded in BF16 against the references' bf16 path
//! (`fixtures/openvla/cases/cases_bf16.json`: every module `.to(torch.bfloat16)`, bf16 inputs).
//!
//! Two bf16 implementations agree only up to rounding: one ulp of bf16 is 2^-8 relative, and a
//! matmul, softmax or norm computed in another order, or rounded at another point, moves a value
//! by an ulp, which the following layers carry on. The tolerances below are therefore stated
//! relative to how far the reference's own bf16 path lies from its float32 path on the same
//! inputs (`BF16_BUDGET`): a4a in bf16 must stay within that distance of the bf16 reference.
//! Greedy token ids are compared exactly where the reference's own top-2 margin exceeds the
//! measured logit error; otherwise the agreement rate is checked.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use a4a_models::nn::llama::{self, AttentionKind, SeqLayout};
use a4a_models::policies::openvla::{self, OpenVla};
use a4a_models::{Event, Image, Instruction, LoadOptions, Observation, Output, Policy, Request};
use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use serde_json::Value;

/// a4a-bf16 vs reference-bf16 may differ by at most this fraction of reference-bf16 vs
/// reference-f32 (plus an absolute floor of one bf16 ulp at the value's scale).
const BF16_BUDGET: f32 = 1.0;
/// One bf16 ulp relative to the value (8 mantissa bits with the implicit one).
const BF16_ULP: f32 = 1.0 / 128.0;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/openvla")
}

struct Cases {
    json: Value,
    tensors: HashMap<String, Tensor>,
}

fn cases(stem: &str) -> Result<Cases> {
    let dir = fixtures().join("cases");
    let json: Value = serde_json::from_str(&std::fs::read_to_string(dir.join(format!("{stem}.json")))?)?;
    let mut tensors = candle_core::safetensors::load(dir.join(format!("{stem}.safetensors")), &Device::Cpu)?;
    if stem != "cases" {
        // The images live in the float32 cases file.
        for (k, v) in candle_core::safetensors::load(dir.join("cases.safetensors"), &Device::Cpu)? {
            tensors.entry(k).or_insert(v);
        }
    }
    Ok(Cases { json, tensors })
}

impl Cases {
    fn image(&self, name: &str) -> Result<Image> {
        let t = self.tensors.get(name).with_context(|| format!("no image {name}"))?;
        let (h, w, _) = t.dims3()?;
        Ok(Image::rgb8(h, w, t.flatten_all()?.to_vec1::<u8>()?)?)
    }

    fn items(&self, family: &str) -> Result<Vec<Value>> {
        Ok(self.json[family]["items"].as_array().context("items")?.clone())
    }

    fn vec(&self, key: &str) -> Result<Vec<f32>> {
        Ok(self.tensors.get(key).with_context(|| key.to_string())?.flatten_all()?.to_vec1()?)
    }
}

fn load(name: &str, oft: bool) -> Result<OpenVla> {
    let opts = LoadOptions { dtype: DType::BF16, ..Default::default() };
    Ok(openvla::load(&fixtures().join(name), &opts, oft)?)
}

fn floats(v: &Value) -> Vec<f32> {
    let mut out = Vec::new();
    match v {
        Value::Array(a) => a.iter().for_each(|x| out.extend(floats(x))),
        Value::Number(n) => out.push(n.as_f64().unwrap_or(f64::NAN) as f32),
        _ => {}
    }
    out
}

fn ints(v: &Value) -> Vec<i64> {
    v.as_array().map(|a| a.iter().filter_map(Value::as_i64).collect()).unwrap_or_default()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn max_abs(a: &[f32]) -> f32 {
    a.iter().fold(0f32, |m, v| m.max(v.abs()))
}

/// The allowed a4a-vs-reference distance, given the reference's own bf16-vs-f32 distance.
fn allowed(ref_gap: f32, scale: f32) -> f32 {
    BF16_BUDGET * ref_gap + BF16_ULP * scale
}

fn openvla_request(c: &Cases, item: &Value) -> Result<Request> {
    Ok(Request {
        observation: Observation {
            images: vec![(openvla::PRIMARY_CAMERA.into(), c.image(item["image"].as_str().context("image")?)?)],
            instruction: Instruction::Text(item["instruction"].as_str().context("instruction")?.into()),
            ..Default::default()
        },
        unnorm_key: item["unnorm_key"].as_str().map(str::to_string),
        ..Default::default()
    })
}

fn oft_request(c: &Cases, item: &Value) -> Result<Request> {
    let mut images = Vec::new();
    for cam in [openvla::PRIMARY_CAMERA, openvla::WRIST_CAMERA] {
        images.push((cam.to_string(), c.image(item["images"][cam].as_str().context("camera")?)?));
    }
    Ok(Request {
        observation: Observation {
            images,
            state: Some(floats(&item["state"])),
            instruction: Instruction::Text(item["instruction"].as_str().context("instruction")?.into()),
            ..Default::default()
        },
        unnorm_key: item["unnorm_key"].as_str().map(str::to_string),
        ..Default::default()
    })
}

fn actions(out: &Output) -> Result<&a4a_models::ActionChunk> {
    match out {
        Output::Actions(a) => Ok(a),
        other => anyhow::bail!("expected actions, got {other:?}"),
    }
}

#[test]
fn bf16_weights_stay_bf16_and_the_spec_says_so() -> Result<()> {
    let policy = load("openvla_tiny", false)?;
    assert_eq!(policy.spec().dtype, "bf16");
    assert_eq!(policy.net().dtype(), DType::BF16);
    // A float32 image goes in, bf16 patches come out: inputs are cast at the boundary.
    let c = cases("cases_bf16")?;
    let item = &c.items("openvla")?[0];
    let pixels = policy.image_pixels(&c.image(item["image"].as_str().context("image")?)?)?;
    assert_eq!(pixels.dtype(), DType::F32);
    assert_eq!(policy.net().patches(&pixels)?.dtype(), DType::BF16);
    Ok(())
}

#[test]
fn openvla_bf16_intermediates_match_the_bf16_reference() -> Result<()> {
    let c16 = cases("cases_bf16")?;
    let c32 = cases("cases")?;
    let policy = load("openvla_tiny", false)?;
    Device::Cpu.with_context(|| -> Result<()> {
        for (i, item) in c16.items("openvla")?.iter().enumerate() {
            let req = openvla_request(&c16, item)?;
            let patches = policy.net().patches(&policy.image_pixels(&req.observation.images[0].1)?)?;
            if i == 0 {
                let key = "openvla.0.projected_patches";
                let (want, want32) = (c16.vec(key)?, c32.vec(key)?);
                let got: Vec<f32> = patches.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
                let (d, gap) = (max_diff(&got, &want), max_diff(&want, &want32));
                println!("projected patches: a4a-bf16 vs ref-bf16 {d}, ref-bf16 vs ref-f32 {gap}");
                assert!(d <= allowed(gap, max_abs(&want)), "projected patches differ by {d} (reference gap {gap})");
            }
            let llm = policy.net().llm();
            let ids = policy.prompt_ids(&req.observation.instruction)?;
            let text = llm.embed(&Tensor::new(ids.as_slice(), &Device::Cpu)?.unsqueeze(0)?)?;
            let seq = Tensor::cat(&[text.narrow(1, 0, 1)?, patches, text.narrow(1, 1, ids.len() - 1)?], 1)?;
            let layout = SeqLayout { pad_left: vec![0], offset: 0, kind: AttentionKind::Causal };
            let logits = llm.logits(&llama::last_position(&llm.forward(&seq, &layout, None)?)?)?;
            let got: Vec<f32> = logits.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
            let key = format!("openvla.{i}.logits_step0");
            let (want, want32) = (c16.vec(&key)?, c32.vec(&key)?);
            let (d, gap) = (max_diff(&got, &want), max_diff(&want, &want32));
            println!("item {i} step-0 logits: a4a-bf16 vs ref-bf16 {d}, ref-bf16 vs ref-f32 {gap}");
            assert!(d <= allowed(gap, max_abs(&want)), "item {i}: step-0 logits differ by {d} (reference gap {gap})");
            // The first token is exact wherever the reference's own margin beats our logit error.
            let mut sorted = want.clone();
            sorted.sort_by(|a, b| b.total_cmp(a));
            let first_ref = ints(&item["action_tokens"])[0];
            let first = llama::argmax_rows(&logits)?[0];
            if sorted[0] - sorted[1] > 2.0 * d {
                assert_eq!(i64::from(first), first_ref, "item {i}: first action token");
            }
        }
        Ok(())
    })
}

#[test]
fn openvla_bf16_tokens_and_actions_track_the_bf16_reference() -> Result<()> {
    let c = cases("cases_bf16")?;
    let policy = load("openvla_tiny", false)?;
    let (mut same, mut total) = (0usize, 0usize);
    for (i, item) in c.items("openvla")?.iter().enumerate() {
        let req = openvla_request(&c, item)?;
        let batch = [policy.prepare(&req)?];
        let refs: Vec<_> = batch.iter().collect();
        let out = Device::Cpu.with_context(|| policy.forward(&refs, &mut Vec::<Event>::new()))?;
        let a = actions(&out[0])?;
        let got = a.tokens.clone().context("tokens")?;
        let want = ints(&item["action_tokens"]);
        // Decoding is autoregressive: compare up to the first divergence, where both sides
        // still condition on the same history.
        let agree = got.iter().zip(&want).take_while(|(g, w)| g == w).count();
        println!("item {i}: a4a-bf16 {got:?}, ref-bf16 {want:?}: {agree}/{} before the first divergence", want.len());
        same += agree;
        total += want.len();
        assert!(a.values.iter().all(|v| v.is_finite()));
        // Where the tokens agree, the actions are the same bin centres un-normalised the same way.
        let d = max_diff(&a.values[..agree], &floats(&item["action"])[..agree]);
        assert!(d < 1e-5, "item {i}: actions of agreeing tokens differ by {d}");
    }
    // The reference's own bf16 and f32 paths share 18 of the 21 ids (first divergences at
    // steps 5 and 6); a4a-bf16 must track the bf16 reference at least as closely.
    println!("token agreement: {same}/{total}");
    assert!(same * 21 >= 18 * total, "only {same}/{total} tokens agree with the bf16 reference");
    Ok(())
}

#[test]
fn oft_bf16_actions_match_the_bf16_reference() -> Result<()> {
    let c16 = cases("cases_bf16")?;
    let c32 = cases("cases")?;
    let policy = load("oft_tiny", true)?;
    assert_eq!(policy.spec().dtype, "bf16");
    let (items16, items32) = (c16.items("oft")?, c32.items("oft")?);
    let mut prepared = Vec::new();
    for (i, (item, item32)) in items16.iter().zip(&items32).enumerate() {
        let p = policy.prepare(&oft_request(&c16, item)?)?;
        let out = Device::Cpu.with_context(|| policy.forward(&[&p], &mut Vec::<Event>::new()))?;
        let got = &actions(&out[0])?.values;
        let (want, want32) = (floats(&item["normalized_action"]), floats(&item32["normalized_action"]));
        let gap = max_diff(&want, &want32);
        // Compare normalised actions (the head's output, in [-1, 1]-ish units) and robot units.
        let d = max_diff(got, &floats(&item["action"]));
        println!("item {i}: actions a4a-bf16 vs ref-bf16 {d}, normalised ref-bf16 vs ref-f32 {gap}");
        // Un-normalisation scales by (q99 - q01) / 2 < 1 in these statistics, so the normalised
        // gap bounds the action gap.
        assert!(d <= allowed(gap, max_abs(&want)), "item {i}: actions differ by {d} (reference gap {gap})");
        prepared.push(p);
    }
    let batch: Vec<_> = prepared.iter().collect();
    let out = Device::Cpu.with_context(|| policy.forward(&batch, &mut Vec::<Event>::new()))?;
    for (i, item) in items16.iter().enumerate() {
        let d = max_diff(&actions(&out[i])?.values, &floats(&item["action"]));
        let gap = max_diff(&floats(&item["normalized_action"]), &floats(&items32[i]["normalized_action"]));
        assert!(d <= allowed(gap, 1.0), "item {i}: batched bf16 actions differ from the reference by {d}");
    }
    Ok(())
}
