//! OpenVLA and OpenVLA-OFT against the reference fixtures of `tests/parity/openvla/run.sh`
//! (timm ViTs + transformers `LlamaForCausalLM`, `predict_action` re-run in float32):
//! identical prompt and action token ids, actions within 1e-4, batches equal to singles.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use a4a_models::nn::llama::{self, AttentionKind, SeqLayout};
use a4a_models::policies::openvla::{self, OpenVla};
use a4a_models::{Event, Image, Instruction, LoadOptions, Observation, Output, Policy, Prepared, Request};
use anyhow::{Context, Result, ensure};
use candle_core::{Device, Tensor};
use serde_json::Value;

/// Actions and intermediates must match the reference this closely (float32 on both sides).
const TOL: f32 = 1e-4;
/// One projector's output, float32 on both sides.
const HIDDEN_TOL: f32 = 1e-5;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/openvla")
}

struct Cases {
    json: Value,
    tensors: HashMap<String, Tensor>,
}

fn cases() -> Result<Cases> {
    let dir = fixtures().join("cases");
    let json: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("cases.json"))?)?;
    let tensors = candle_core::safetensors::load(dir.join("cases.safetensors"), &Device::Cpu)?;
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
}

fn load(name: &str, oft: bool) -> Result<OpenVla> {
    Ok(openvla::load(&fixtures().join(name), &LoadOptions::default(), oft)?)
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

fn openvla_request(c: &Cases, item: &Value) -> Result<Request> {
    let image = c.image(item["image"].as_str().context("image")?)?;
    Ok(Request {
        observation: Observation {
            images: vec![(openvla::PRIMARY_CAMERA.into(), image)],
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

fn run(policy: &dyn Policy, prepared: &[Prepared]) -> Result<(Vec<Output>, Vec<Event>)> {
    let batch: Vec<&Prepared> = prepared.iter().collect();
    let mut events = Vec::new();
    let out = Device::Cpu.with_context(|| policy.forward(&batch, &mut events))?;
    Ok((out, events))
}

fn actions(out: &Output) -> Result<&a4a_models::ActionChunk> {
    match out {
        Output::Actions(a) => Ok(a),
        other => anyhow::bail!("expected actions, got {other:?}"),
    }
}

#[test]
fn openvla_matches_reference_one_by_one() -> Result<()> {
    let c = cases()?;
    let policy = load("openvla_tiny", false)?;
    assert!(!policy.center_crop(), "OXE-style statistics: no centre crop");
    for (i, item) in c.items("openvla")?.iter().enumerate() {
        let req = openvla_request(&c, item)?;
        let ids = policy.prompt_ids(&req.observation.instruction)?;
        let want_ids: Vec<u32> = ints(&item["input_ids"]).into_iter().map(|v| v as u32).collect();
        assert_eq!(ids, want_ids, "item {i}: prompt ids");

        let (out, _) = run(&policy, &[policy.prepare(&req)?])?;
        let a = actions(&out[0])?;
        assert_eq!((a.steps, a.dim), (1, 7));
        assert_eq!(a.tokens.as_deref(), Some(ints(&item["action_tokens"]).as_slice()), "item {i}: action tokens");
        let d = max_diff(&a.values, &floats(&item["action"]));
        assert!(d < TOL, "item {i}: actions differ by {d}");
    }
    Ok(())
}

#[test]
fn openvla_intermediates_match_reference() -> Result<()> {
    let c = cases()?;
    let policy = load("openvla_tiny", false)?;
    let items = c.items("openvla")?;
    Device::Cpu.with_context(|| -> Result<()> {
        for (i, item) in items.iter().enumerate() {
            let req = openvla_request(&c, item)?;
            let image = &req.observation.images[0].1;
            let patches = policy.net().patches(&policy.image_pixels(image)?)?;
            if let Some(want) = c.tensors.get(&format!("openvla.{i}.projected_patches")) {
                let d = max_diff(&patches.flatten_all()?.to_vec1()?, &want.flatten_all()?.to_vec1()?);
                assert!(d < TOL, "item {i}: projected patches differ by {d}");
            }
            // Step-0 logits over the whole vocabulary: [BOS, patches, prompt] through the decoder.
            let llm = policy.net().llm();
            let ids = policy.prompt_ids(&req.observation.instruction)?;
            let text = llm.embed(&Tensor::new(ids.as_slice(), &Device::Cpu)?.unsqueeze(0)?)?;
            let seq = Tensor::cat(&[text.narrow(1, 0, 1)?, patches, text.narrow(1, 1, ids.len() - 1)?], 1)?;
            let layout = SeqLayout { pad_left: vec![0], offset: 0, kind: AttentionKind::Causal };
            let logits = llm.logits(&llama::last_position(&llm.forward(&seq, &layout, None)?)?)?;
            let want = &c.tensors[&format!("openvla.{i}.logits_step0")];
            let want: Vec<f32> = want.to_vec1()?;
            // Logits reach tens: compare relative to the largest one.
            let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
            let d = max_diff(&logits.flatten_all()?.to_vec1()?, &want) / scale;
            assert!(d < TOL, "item {i}: step-0 logits differ by {d} (relative to {scale})");
        }
        Ok(())
    })
}

#[test]
fn openvla_batch_of_different_prompt_lengths_equals_singles() -> Result<()> {
    let c = cases()?;
    let policy = load("openvla_tiny", false)?;
    let items = c.items("openvla")?;
    let prepared: Vec<Prepared> =
        items.iter().map(|it| Ok(policy.prepare(&openvla_request(&c, it)?)?)).collect::<Result<_>>()?;
    let lens: Vec<usize> = items.iter().map(|it| ints(&it["input_ids"]).len()).collect();
    ensure!(lens.windows(2).any(|w| w[0] != w[1]), "the cases need prompts of different lengths");
    ensure!(prepared.windows(2).all(|w| w[0].batch_key() == w[1].batch_key()), "one batch key for all prompts");
    let (batched, events) = run(&policy, &prepared)?;
    for (i, p) in prepared.iter().enumerate() {
        let (single, _) = run(&policy, std::slice::from_ref(p))?;
        let (b, s) = (actions(&batched[i])?, actions(&single[0])?);
        assert_eq!(b.tokens, s.tokens, "item {i}: batched tokens");
        let d = max_diff(&b.values, &s.values);
        assert!(d < 1e-6, "item {i}: batched actions differ by {d}");
        assert_eq!(b.tokens.as_deref(), Some(ints(&items[i]["action_tokens"]).as_slice()));
    }
    // Progress: a Token event per decoded dimension and item, then one Step per item.
    let tokens = events.iter().filter(|e| matches!(e, Event::Token { .. })).count();
    assert_eq!(tokens, 7 * items.len());
    let first_step = events.iter().position(|e| matches!(e, Event::Step { .. })).context("no step event")?;
    assert_eq!(first_step, tokens, "steps come after their tokens");
    for e in &events {
        if let Event::Token { item, dim, token, value, .. } = e {
            let a = actions(&batched[*item])?;
            assert_eq!(a.tokens.as_ref().map(|t| t[*dim]), Some(*token));
            assert_eq!(a.values[*dim], *value, "token events carry un-normalised values");
        }
    }
    Ok(())
}

#[test]
fn oft_matches_reference_one_by_one_and_batched() -> Result<()> {
    let c = cases()?;
    let policy = load("oft_tiny", true)?;
    assert!(policy.center_crop(), "OFT checkpoints are evaluated with the centre crop");
    let spec = policy.spec();
    assert_eq!((spec.chunk_size, spec.action_dim, spec.state_dim), (8, 7, Some(8)));
    let items = c.items("oft")?;
    let mut prepared = Vec::new();
    for (i, item) in items.iter().enumerate() {
        let req = oft_request(&c, item)?;
        let want_ids: Vec<u32> = ints(&item["input_ids"]).into_iter().map(|v| v as u32).collect();
        assert_eq!(policy.prompt_ids(&req.observation.instruction)?, want_ids, "item {i}: prompt ids");
        let p = policy.prepare(&req)?;
        let (out, events) = run(&policy, std::slice::from_ref(&p))?;
        let a = actions(&out[0])?;
        assert_eq!((a.steps, a.dim, a.tokens.is_none()), (8, 7, true));
        let d = max_diff(&a.values, &floats(&item["action"]));
        assert!(d < TOL, "item {i}: actions differ by {d}");
        let steps: Vec<usize> =
            events.iter().filter_map(|e| if let Event::Step { index, .. } = e { Some(*index) } else { None }).collect();
        assert_eq!(steps, (0..8).collect::<Vec<_>>());
        prepared.push(p);
    }
    let (batched, _) = run(&policy, &prepared)?;
    for (i, item) in items.iter().enumerate() {
        let d = max_diff(&actions(&batched[i])?.values, &floats(&item["action"]));
        assert!(d < TOL, "item {i}: batched actions differ from the reference by {d}");
    }
    Ok(())
}

#[test]
fn oft_proprio_projector_runs_bf16_rounded_weights() -> Result<()> {
    // proprio_projector--*.pt holds float32, but OFT casts the module to bfloat16 before loading
    // it; the reference token is computed from the rounded weights, which the unrounded ones miss
    // by far more than float32 noise.
    let c = cases()?;
    let policy = load("oft_tiny", true)?;
    let projector = policy.proprio_projector().context("OFT has a proprio projector")?;
    for (i, item) in c.items("oft")?.iter().enumerate() {
        let proprio = floats(&item["normalized_proprio"]);
        let n = proprio.len();
        let token = Device::Cpu.with_context(|| {
            candle_core::Module::forward(projector, &Tensor::from_vec(proprio, (1, n), &Device::Cpu)?)
        })?;
        let d = max_diff(&token.flatten_all()?.to_vec1::<f32>()?, &floats(&item["proprio_token"]));
        assert!(d < HIDDEN_TOL, "item {i}: proprio token differs by {d}");
    }
    Ok(())
}

#[test]
fn oft_reads_dataset_statistics_over_config_norm_stats() -> Result<()> {
    // The fixture's config.json carries stale statistics under the same key; the reference
    // (like `_load_dataset_stats`) uses dataset_statistics.json, and so must the loader.
    let c = cases()?;
    let policy = load("oft_tiny", true)?;
    let item = &c.items("oft")?[0];
    let (out, _) = run(&policy, &[policy.prepare(&oft_request(&c, item)?)?])?;
    let d = max_diff(&actions(&out[0])?.values, &floats(&item["action"]));
    assert!(d < TOL);
    Ok(())
}

#[test]
fn preprocessing_matches_pillow_and_the_tf_crop() -> Result<()> {
    let pre = candle_core::safetensors::load(fixtures().join("cases/preprocess.safetensors"), &Device::Cpu)?;
    let u8s = |name: &str| -> Result<(Vec<u8>, usize, usize)> {
        let t = pre.get(name).with_context(|| name.to_string())?;
        let (h, w, _) = t.dims3()?;
        Ok((t.flatten_all()?.to_vec1::<u8>()?, h, w))
    };
    for name in ["down", "up", "mixed"] {
        let (src, h, w) = u8s(&format!("resize.{name}.input"))?;
        let (want, oh, ow) = u8s(&format!("resize.{name}.output"))?;
        let got = a4a_models::preprocess::resize_bicubic_pil(&src, h, w, oh, ow);
        assert_eq!(got, want, "PIL bicubic {name}: {h}x{w} -> {oh}x{ow}");
    }
    for name in ["square", "wide"] {
        let (src, h, w) = u8s(&format!("crop.{name}.input"))?;
        let (want, oh, _) = u8s(&format!("crop.{name}.output"))?;
        let got = a4a_models::preprocess::center_crop_tf(&src, h, w, 0.9, oh);
        assert_eq!(got, want, "centre crop {name}");
    }
    Ok(())
}
