//! Times OpenVLA / OpenVLA-OFT forwards for `docs/benchmarks.md`; driven by
//! `tests/bench/openvla/run.sh`, which also times the PyTorch reference in the same run.
//!
//! Usage: `openvla_bench MODEL_DIR BATCH ITERS` — prints one JSON object with median
//! milliseconds of `Policy::forward` and, for OpenVLA, decode tokens/s with the KV cache and
//! with the prefix recomputed at every step.

// The server's allocator (server/src/main.rs), so that this times what is served.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::path::PathBuf;
use std::time::Instant;

use a4a_models::nn::llama::{self, AttentionKind, KvCache, SeqLayout};
use a4a_models::policies::openvla::{self, OpenVla};
use a4a_models::{Family, Image, Instruction, LoadOptions, Observation, Policy, Prepared, Request};
use anyhow::{Context, Result};
use candle_core::{Device, Tensor};

/// The benchmark's instruction (a LIBERO task).
const TASK: &str = "pick up the black bowl and place it on the plate";

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn time<T>(iters: usize, mut f: impl FnMut() -> Result<T>) -> Result<f64> {
    f()?; // warm-up
    let mut ms = Vec::with_capacity(iters);
    for _ in 0..iters {
        let t = Instant::now();
        f()?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(ms))
}

fn request(policy: &OpenVla, seed: u8) -> Result<Request> {
    let pixels: Vec<u8> = (0..224 * 224 * 3).map(|i: usize| (i.wrapping_mul(31) as u8).wrapping_add(seed)).collect();
    let images = policy
        .spec()
        .cameras
        .iter()
        .map(|c| Ok((c.name.clone(), Image::rgb8(224, 224, pixels.clone())?)))
        .collect::<Result<Vec<_>>>()?;
    Ok(Request {
        observation: Observation {
            images,
            state: policy.spec().state_dim.map(|d| vec![0.1; d]),
            instruction: Instruction::Text(TASK.into()),
            ..Default::default()
        },
        unnorm_key: Some(policy.spec().unnorm_keys[0].clone()),
        ..Default::default()
    })
}

/// Vision, prefill, then `steps` greedy tokens with the cache, and the same tokens recomputing
/// the whole sequence each step: ms of (vision, prefill, cached decode, recomputed decode).
fn decode_times(policy: &OpenVla, batch: usize, steps: usize) -> Result<[f64; 4]> {
    let llm = policy.net().llm();
    let req = request(policy, 0)?;
    let pixels = policy.image_pixels(&req.observation.images[0].1)?.repeat((batch, 1, 1, 1))?;
    let t = Instant::now();
    let patches = policy.net().patches(&pixels)?;
    let vision = t.elapsed().as_secs_f64() * 1e3;
    let ids = policy.prompt_ids(&req.observation.instruction)?;
    let text = llm.embed(&Tensor::new(ids.as_slice(), &Device::Cpu)?.unsqueeze(0)?.repeat((batch, 1))?)?;
    let seq = Tensor::cat(&[text.narrow(1, 0, 1)?, patches, text.narrow(1, 1, ids.len() - 1)?], 1)?;
    let mut layout = SeqLayout { pad_left: vec![0; batch], offset: 0, kind: AttentionKind::Causal };
    let mut cache = KvCache::new(llm.dims().num_layers, seq.dim(1)? + steps + 1);
    let t = Instant::now();
    let h = llm.forward(&seq, &layout, Some(&mut cache))?;
    let mut next = llama::argmax_rows(&llm.logits(&llama::last_position(&h)?)?)?;
    let prefill = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let mut generated = vec![next.clone()];
    for _ in 0..steps {
        layout.offset = cache.len();
        let x = llm.embed(&Tensor::new(next.as_slice(), &Device::Cpu)?.unsqueeze(1)?)?;
        let h = llm.forward(&x, &layout, Some(&mut cache))?;
        next = llama::argmax_rows(&llm.logits(&llama::last_position(&h)?)?)?;
        generated.push(next.clone());
    }
    let cached = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let mut seq = seq;
    layout.offset = 0;
    for tokens in generated.iter().take(steps) {
        let x = llm.embed(&Tensor::new(tokens.as_slice(), &Device::Cpu)?.unsqueeze(1)?)?;
        seq = Tensor::cat(&[seq, x], 1)?;
        let h = llm.forward(&seq, &layout, None)?;
        llama::argmax_rows(&llm.logits(&llama::last_position(&h)?)?)?;
    }
    Ok([vision, prefill, cached, t.elapsed().as_secs_f64() * 1e3])
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = PathBuf::from(args.get(1).context("usage: openvla_bench MODEL_DIR BATCH ITERS")?);
    let batch: usize = args.get(2).map_or(Ok(1), |s| s.parse())?;
    let iters: usize = args.get(3).map_or(Ok(5), |s| s.parse())?;
    let oft = a4a_models::policies::detect(&dir)? == Family::OpenVlaOft;
    let policy = openvla::load(&dir, &LoadOptions::default(), oft)?;
    let prepared: Vec<Prepared> =
        (0..batch).map(|i| Ok(policy.prepare(&request(&policy, i as u8)?)?)).collect::<Result<_>>()?;
    let refs: Vec<&Prepared> = prepared.iter().collect();
    Device::Cpu.with_context(|| -> Result<()> {
        let forward_ms = time(iters, || Ok(policy.forward(&refs, &mut a4a_models::NoEvents)?))?;
        let mut out = serde_json::json!({
            "family": policy.spec().family.as_str(), "batch": batch, "forward_ms": forward_ms,
            "threads": candle_core::utils::get_num_threads(),
        });
        if !oft {
            let steps = policy.spec().action_dim - 1;
            let runs = (0..iters.max(1)).map(|_| decode_times(&policy, batch, steps)).collect::<Result<Vec<_>>>()?;
            let part = |i: usize| median(runs.iter().map(|r| r[i]).collect());
            let (cached, recomputed) = (part(2), part(3));
            let tokens = (steps * batch) as f64;
            out["vision_ms"] = part(0).into();
            out["prefill_ms"] = part(1).into();
            out["decode_cached_tok_s"] = (tokens / cached * 1e3).into();
            out["decode_recomputed_tok_s"] = (tokens / recomputed * 1e3).into();
        }
        println!("{out}");
        Ok(())
    })
}
