//! The Llama decoder on its own against transformers' greedy `generate` (fixture
//! `fixtures/openvla/llama_2head`: two 128-wide heads, a non-default RoPE base and epsilon):
//! a left-padded batch of two prompt lengths, decoded through the KV cache, gives each
//! prompt's tokens and per-step logits; recomputing the prefix gives the same.

use std::path::{Path, PathBuf};

use a4a_models::checkpoint::{self, Weights};
use a4a_models::nn::llama::{self, AttentionKind, KvCache, Llama, LlamaConfig, SeqLayout};
use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use serde_json::Value;

/// Per-step logits, relative to the largest reference logit.
const TOL: f32 = 1e-4;
const NEW_TOKENS: usize = 5;

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/openvla/llama_2head")
}

struct Case {
    ids: Vec<u32>,
    generated: Vec<u32>,
    step_logits: Vec<Vec<f32>>,
}

fn cases() -> Result<Vec<Case>> {
    let json: Value = serde_json::from_str(&std::fs::read_to_string(dir().join("reference.json"))?)?;
    let u32s = |v: &Value| -> Vec<u32> {
        v.as_array().into_iter().flatten().filter_map(Value::as_u64).map(|x| x as u32).collect()
    };
    json["cases"]
        .as_array()
        .context("cases")?
        .iter()
        .map(|c| {
            let step_logits = c["step_logits"]
                .as_array()
                .context("step_logits")?
                .iter()
                .map(|row| row.as_array().into_iter().flatten().filter_map(Value::as_f64).map(|x| x as f32).collect())
                .collect();
            Ok(Case { ids: u32s(&c["input_ids"]), generated: u32s(&c["generated"]), step_logits })
        })
        .collect()
}

fn model() -> Result<Llama> {
    let cfg: LlamaConfig = checkpoint::read_json(&dir().join("config.json"))?;
    assert_eq!((cfg.rms_norm_eps, cfg.rope_theta), (1e-5, 500.0), "stated values win over defaults");
    let w = Weights::open(&[dir().join("model.safetensors")])?;
    let llm = Llama::new(&cfg, true, w.var_builder(DType::F32, &Device::Cpu))?;
    assert_eq!((llm.dims().num_heads, llm.dims().head_dim), (2, 128));
    Ok(llm)
}

fn check_logits(got: &Tensor, want: &[f32], what: &str) -> Result<()> {
    let got: Vec<f32> = got.to_vec1()?;
    let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
    let d = got.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max) / scale;
    assert!(d < TOL, "{what}: logits differ by {d} (relative)");
    Ok(())
}

#[test]
fn left_padded_batch_with_kv_cache_matches_generate() -> Result<()> {
    let llm = model()?;
    let cases = cases()?;
    let dev = Device::Cpu;
    let max_len = cases.iter().map(|c| c.ids.len()).max().unwrap_or(0);
    let pad: Vec<usize> = cases.iter().map(|c| max_len - c.ids.len()).collect();
    assert!(pad.iter().any(|&p| p > 0));
    // Padding slots hold zero vectors; the mask hides them.
    let rows = cases
        .iter()
        .zip(&pad)
        .map(|(c, &p)| {
            let e = llm.embed(&Tensor::new(c.ids.as_slice(), &dev)?.unsqueeze(0)?)?.squeeze(0)?;
            Tensor::cat(&[Tensor::zeros((p, llm.dims().hidden_size), DType::F32, &dev)?, e], 0)
        })
        .collect::<candle_core::Result<Vec<_>>>()?;
    let mut xs = Tensor::stack(&rows, 0)?;
    let mut cache = KvCache::new(llm.dims().num_layers, max_len + NEW_TOKENS);
    let mut layout = SeqLayout { pad_left: pad, offset: 0, kind: AttentionKind::Causal };
    let mut generated = vec![Vec::new(); cases.len()];
    for step in 0..NEW_TOKENS {
        layout.offset = cache.len();
        let logits = llm.logits(&llama::last_position(&llm.forward(&xs, &layout, Some(&mut cache))?)?)?;
        for (b, c) in cases.iter().enumerate() {
            check_logits(&logits.get(b)?, &c.step_logits[step], &format!("sequence {b}, step {step}"))?;
        }
        let next = llama::argmax_rows(&logits)?;
        for (g, t) in generated.iter_mut().zip(&next) {
            g.push(*t);
        }
        xs = llm.embed(&Tensor::new(next.as_slice(), &dev)?.unsqueeze(1)?)?;
    }
    for (g, c) in generated.iter().zip(&cases) {
        assert_eq!(g, &c.generated);
    }
    Ok(())
}

#[test]
fn recomputing_the_prefix_equals_the_cache() -> Result<()> {
    let llm = model()?;
    let dev = Device::Cpu;
    for c in cases()? {
        let mut ids = c.ids.clone();
        for (step, want) in c.generated.iter().enumerate() {
            let xs = llm.embed(&Tensor::new(ids.as_slice(), &dev)?.unsqueeze(0)?)?;
            let layout = SeqLayout { pad_left: vec![0], offset: 0, kind: AttentionKind::Causal };
            let logits = llm.logits(&llama::last_position(&llm.forward(&xs, &layout, None)?)?)?.squeeze(0)?;
            check_logits(&logits, &c.step_logits[step], &format!("no cache, step {step}"))?;
            ids.push(*want);
        }
    }
    Ok(())
}
