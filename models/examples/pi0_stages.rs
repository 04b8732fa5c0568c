//! Where a π0 / π0.5 forward spends its time: median seconds of preprocessing, the prefix
//! embedding (SigLIP + token embedding), the prefix pass (K/V cache) and one denoising step.
//!
//!     RAYON_NUM_THREADS=1 cargo run --release -p a4a-models --example pi0_stages -- MODEL_DIR IN.safetensors [ITERS]

// The server's allocator (server/src/main.rs), so that this times what is served.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::path::Path;
use std::time::Instant;

use a4a_models::batch_io::{self, BatchOptions};
use a4a_models::policies::pi0::Pi0Policy;
use a4a_models::{Policy, Prepared};
use anyhow::Context;
use candle_core::Device;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (model, inputs) = (args.get(1).context("MODEL_DIR")?, args.get(2).context("IN.safetensors")?);
    let iters: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(3);
    let policy = Pi0Policy::load(Path::new(model), None, &Device::Cpu)?;
    let opts = BatchOptions { seed: Some(0), ..Default::default() };
    let requests = batch_io::read_requests(Path::new(inputs), &policy, &opts)?;
    let mut t = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
    Device::Cpu.with_context(|| -> anyhow::Result<()> {
        for i in 0..=iters {
            let s = Instant::now();
            let prepared: Vec<Prepared> = requests.iter().map(|r| policy.prepare(r)).collect::<Result<_, _>>()?;
            let refs: Vec<&Prepared> = prepared.iter().collect();
            let inputs = policy.batch_inputs(&refs)?;
            let t_prepare = s.elapsed().as_secs_f64();
            let s = Instant::now();
            let prefix = policy.model().embed_prefix(&inputs.images, &inputs.tokens)?;
            let t_embed = s.elapsed().as_secs_f64();
            let s = Instant::now();
            let cache =
                policy.model().prefill(&prefix, &inputs.prefix_pad(policy.model().vision_config().num_patches()))?;
            let t_prefill = s.elapsed().as_secs_f64();
            let s = Instant::now();
            policy.model().velocity(&cache, &inputs.noise, 1.0, inputs.state.as_ref())?;
            let t_step = s.elapsed().as_secs_f64();
            if i > 0 {
                for (acc, v) in t.iter_mut().zip([t_prepare, t_embed, t_prefill, t_step]) {
                    acc.push(v);
                }
            }
        }
        Ok(())
    })?;
    let [prep, embed, prefill, step] = t.map(median);
    println!(
        "batch {}: prepare {prep:.4} s, embed_prefix {embed:.4} s, prefix pass {prefill:.4} s, one step {step:.4} s",
        requests.len()
    );
    Ok(())
}
