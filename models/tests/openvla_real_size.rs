//! OpenVLA-7B and OFT-7B at their real size, loaded in BF16: load time, peak resident memory
//! against the checkpoint's size on disk, and seconds per action. The checkpoints are the random
//! ones of `tests/bench/gen_openvla_7b.py` (15 GB each), so these tests are ignored by default:
//!
//! ```text
//! A4A_OPENVLA_7B_DIR=/path/openvla-7b cargo test -p a4a-models --test openvla_real_size -- --ignored openvla_7b
//! A4A_OFT_7B_DIR=/path/oft-7b cargo test -p a4a-models --test openvla_real_size -- --ignored oft_7b
//! ```
//!
//! Run one at a time: the peak resident memory is the process's, and each needs ~16 GB.

use std::path::{Path, PathBuf};
use std::time::Instant;

use a4a_models::checkpoint::memory_usage;
use a4a_models::policies::openvla;
use a4a_models::{Event, Image, Instruction, LoadOptions, Observation, Output, Policy, Request};
use anyhow::{Context, Result};
use candle_core::{DType, Device};

/// Peak resident memory may exceed the checkpoint's bytes on disk by this factor (the issue's
/// target): the weights once, plus activations, the KV cache and per-matmul temporaries.
const MAX_PEAK_OVER_DISK: f64 = 1.15;
const INSTRUCTION: &str = "put the black bowl on the plate";

fn dir_from_env(var: &str) -> Result<PathBuf> {
    std::env::var_os(var).map(PathBuf::from).with_context(|| format!("set {var} to a real-size checkpoint directory"))
}

fn bytes_on_disk(dir: &Path) -> Result<u64> {
    let mut total = 0;
    for e in std::fs::read_dir(dir)? {
        let meta = e?.metadata()?;
        if meta.is_file() {
            total += meta.len();
        }
    }
    Ok(total)
}

/// A deterministic 224×224 test pattern (the weights are random, so content does not matter).
fn image() -> Result<Image> {
    let (h, w) = (224, 224);
    let data = (0..h * w * 3).map(|i| ((i % 3) * 51 + (i / 3 % w) * 7 + (i / 3 / w) * 13) as u8).collect();
    Ok(Image::rgb8(h, w, data)?)
}

fn run(var: &str, oft: bool) -> Result<()> {
    let dir = dir_from_env(var)?;
    let disk = bytes_on_disk(&dir)?;
    let opts = LoadOptions { dtype: DType::BF16, ..Default::default() };
    let t0 = Instant::now();
    let policy = openvla::load(&dir, &opts, oft)?;
    let load_s = t0.elapsed().as_secs_f64();
    let (_, peak_load) = memory_usage().context("no /proc/self/status")?;
    let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
    // Printed before the forward, which takes minutes on a small CPU.
    println!(
        "{}: {:.2} GiB on disk; loaded in {load_s:.1} s, peak RSS {:.2} GiB = {:.3} x disk",
        dir.display(),
        gib(disk),
        gib(peak_load),
        peak_load as f64 / disk as f64
    );
    let mut images = vec![(openvla::PRIMARY_CAMERA.to_string(), image()?)];
    if oft {
        images.push((openvla::WRIST_CAMERA.to_string(), image()?));
    }
    let request = Request {
        observation: Observation {
            images,
            state: oft.then(|| vec![0.1; 8]),
            instruction: Instruction::Text(INSTRUCTION.into()),
            ..Default::default()
        },
        ..Default::default()
    };
    let t1 = Instant::now();
    let prepared = policy.prepare(&request)?;
    let mut events: Vec<Event> = Vec::new();
    let out = Device::Cpu.with_context(|| policy.forward(&[&prepared], &mut events))?;
    let forward_s = t1.elapsed().as_secs_f64();
    let (_, peak) = memory_usage().context("no /proc/self/status")?;
    let Output::Actions(chunk) = &out[0] else { anyhow::bail!("expected actions, got {:?}", out[0]) };
    println!(
        "{}: {} on disk {:.2} GiB; load {load_s:.1} s, peak RSS after load {:.2} GiB; one request {forward_s:.1} s \
         ({:.1} s per action, {} steps x {}); peak RSS {:.2} GiB = {:.3} x disk",
        dir.display(),
        if oft { "OFT-7B" } else { "OpenVLA-7B" },
        gib(disk),
        gib(peak_load),
        forward_s / chunk.steps as f64,
        chunk.steps,
        chunk.dim,
        gib(peak),
        peak as f64 / disk as f64,
    );
    println!("first action: {:?}, tokens {:?}", &chunk.values[..chunk.dim], chunk.tokens);
    assert_eq!((chunk.steps, chunk.dim), if oft { (8, 7) } else { (1, 7) });
    assert!(chunk.values.iter().all(|v| v.is_finite()), "non-finite actions");
    let ratio = peak as f64 / disk as f64;
    assert!(ratio <= MAX_PEAK_OVER_DISK, "peak RSS {:.2} GiB is {ratio:.3}x the checkpoint", gib(peak));
    Ok(())
}

#[test]
#[ignore = "needs a 15 GB checkpoint in A4A_OPENVLA_7B_DIR (tests/bench/gen_openvla_7b.py)"]
fn openvla_7b_loads_and_answers_in_bf16() -> Result<()> {
    run("A4A_OPENVLA_7B_DIR", false)
}

#[test]
#[ignore = "needs a 15 GB checkpoint in A4A_OFT_7B_DIR (tests/bench/gen_openvla_7b.py oft)"]
fn oft_7b_loads_and_answers_in_bf16() -> Result<()> {
    run("A4A_OFT_7B_DIR", true)
}
