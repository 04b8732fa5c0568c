//! `a4a-server bench`: times `prepare` + `forward` of one batch file, the unit the server runs,
//! and prints one JSON line per run (see `tests/bench/` for the comparison with the reference).

use std::path::PathBuf;
use std::time::Instant;

use a4a_models::batch_io::{self, BatchOptions};
use a4a_models::{LoadOptions, Prepared};
use a4a_server::config::{parse_device, parse_dtype};
use anyhow::Context;
use clap::Args;

/// Arguments of `a4a-server bench`.
#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Model directory.
    #[arg(long)]
    model: PathBuf,
    /// Input batch (safetensors, LeRobot names), run as one batch.
    #[arg(long)]
    inputs: PathBuf,
    /// Timed iterations.
    #[arg(long, default_value_t = 5)]
    iters: usize,
    /// Untimed iterations first (allocations, thread-pool start).
    #[arg(long, default_value_t = 1)]
    warmup: usize,
    /// Denoising steps (stochastic models).
    #[arg(long)]
    num_steps: Option<usize>,
    /// Device: `cpu` or `cuda:N`.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Compute dtype: `f32`, `bf16` or `f16`.
    #[arg(long, default_value = "f32")]
    dtype: String,
}

/// Runs the command.
pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    let device = parse_device(&args.device)?;
    let opts = LoadOptions { device: device.clone(), dtype: parse_dtype(&args.dtype)?, ..Default::default() };
    let t0 = Instant::now();
    let policy = a4a_models::load(&args.model, &opts).with_context(|| format!("loading {}", args.model.display()))?;
    let load_s = t0.elapsed().as_secs_f64();
    let load_peak_rss = a4a_models::peak_rss_bytes();
    let opts = BatchOptions { seed: Some(0), num_steps: args.num_steps, ..Default::default() };
    let requests = batch_io::read_requests(&args.inputs, policy.as_ref(), &opts)?;
    let mut times = Vec::with_capacity(args.iters);
    device.with_context(|| -> anyhow::Result<()> {
        for i in 0..args.warmup + args.iters {
            let t0 = Instant::now();
            let prepared: Vec<Prepared> = requests.iter().map(|r| policy.prepare(r)).collect::<Result<_, _>>()?;
            let batch: Vec<&Prepared> = prepared.iter().collect();
            policy.forward(&batch, &mut a4a_models::NoEvents)?;
            if i >= args.warmup {
                times.push(t0.elapsed().as_secs_f64());
            }
        }
        Ok(())
    })?;
    times.sort_by(f64::total_cmp);
    let median = times.get(times.len() / 2).copied().unwrap_or(f64::NAN);
    let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
    let line = serde_json::json!({
        "model": args.model.display().to_string(),
        "device": args.device,
        "host": a4a_models::nn::gemm::describe(),
        "dtype": policy.spec().dtype,
        "load_s": load_s,
        "load_peak_rss_bytes": load_peak_rss,
        "peak_rss_bytes": a4a_models::peak_rss_bytes(),
        "batch": requests.len(),
        "num_steps": args.num_steps.or(policy.spec().num_steps),
        "iters": times.len(),
        "median_s": median,
        "mean_s": mean,
        "min_s": times.first().copied().unwrap_or(f64::NAN),
    });
    println!("{line}");
    Ok(())
}
