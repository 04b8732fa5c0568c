//! `a4a-server predict`: the offline runner. Loads a model directory, runs a safetensors batch
//! of LeRobot-named inputs through `prepare` + `forward` exactly as the server does, and
//! writes the outputs (see `a4a_models::batch_io` for the names).

use std::path::PathBuf;
use std::time::Instant;

use a4a_models::LoadOptions;
use a4a_models::batch_io::{self, BatchOptions};
use a4a_server::config::{parse_device, parse_dtype};
use anyhow::Context;
use clap::Args;

/// Arguments of `a4a-server predict`.
#[derive(Args, Debug)]
pub struct PredictArgs {
    /// Model directory (LeRobot π0/π0.5, OpenVLA(-OFT) or Octo layout).
    #[arg(long)]
    model: PathBuf,
    /// Input batch (safetensors, LeRobot names).
    #[arg(long)]
    inputs: PathBuf,
    /// Output file (safetensors).
    #[arg(long)]
    out: PathBuf,
    /// Seed of sample 0; sample i uses seed + i. Ignored when the inputs carry `noise`.
    #[arg(long)]
    seed: Option<u64>,
    /// Denoising steps (stochastic models).
    #[arg(long)]
    num_steps: Option<usize>,
    /// Dataset statistics key for un-normalisation.
    #[arg(long)]
    unnorm_key: Option<String>,
    /// `tokenizer.json` to use instead of the model directory's.
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// Future steps for affordance models (default: the model's horizon).
    #[arg(long)]
    horizon: Option<usize>,
    /// Device: `cpu` or `cuda:N`.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Compute dtype: `f32`, `bf16` or `f16`.
    #[arg(long, default_value = "f32")]
    dtype: String,
}

/// Runs the command.
pub fn run(args: PredictArgs) -> anyhow::Result<()> {
    let device = parse_device(&args.device)?;
    let opts = LoadOptions {
        device: device.clone(),
        tokenizer: args.tokenizer.clone(),
        unnorm_key: args.unnorm_key.clone(),
        dtype: parse_dtype(&args.dtype)?,
    };
    tracing::info!(host = %a4a_models::nn::gemm::describe(), "cpu");
    let t0 = Instant::now();
    let policy = a4a_models::load(&args.model, &opts).with_context(|| format!("loading {}", args.model.display()))?;
    tracing::info!(
        model = %args.model.display(),
        family = %policy.spec().family,
        dtype = %policy.spec().dtype,
        secs = t0.elapsed().as_secs_f64(),
        peak_rss_bytes = a4a_models::peak_rss_bytes().unwrap_or(0),
        "loaded"
    );
    let batch_opts = BatchOptions {
        seed: args.seed,
        num_steps: args.num_steps,
        unnorm_key: args.unnorm_key.clone(),
        horizon: args.horizon,
    };
    let requests = batch_io::read_requests(&args.inputs, policy.as_ref(), &batch_opts)?;
    let t1 = Instant::now();
    let outputs = device.with_context(|| batch_io::run_requests(policy.as_ref(), &requests))?;
    tracing::info!(batch = requests.len(), secs = t1.elapsed().as_secs_f64(), "ran");
    batch_io::write_outputs(&args.out, &outputs)?;
    Ok(())
}
