//! Octo throughput (run by tests/bench/octo_bench.sh): calls per second of `prepare` + `forward`
//! on a checkpoint directory, at the given batch sizes, with the instruction cache on (T5 runs
//! once) and off (T5 runs for every request, as the reference does). Prints one JSON line per
//! configuration.
//!
//!   cargo run --release -p a4a-models --example octo_bench -- DIR [ITERS] [BATCH...]

// The server's allocator (server/src/main.rs), so that this times what is served.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::path::PathBuf;
use std::time::Instant;

use a4a_models::policies::octo::{self, OctoPolicy};
use a4a_models::{Image, Instruction, LoadOptions, Pixels, Policy, Prepared, Request};
use anyhow::Context;
use candle_core::Device;

fn requests(policy: &OctoPolicy, batch: usize) -> Vec<Request> {
    (0..batch)
        .map(|b| {
            let mut r = Request::default();
            for cam in policy.spec().cameras.iter().filter(|c| !c.name.starts_with(octo::GOAL_PREFIX)) {
                let data = (0..cam.height * cam.width * 3).map(|i| (i * 7 + b * 13) as u8).collect();
                let img = Image { height: cam.height, width: cam.width, pixels: Pixels::Rgb8(data) };
                r.observation.images.push((cam.name.clone(), img.clone()));
            }
            let hist = r.observation.images.clone();
            r.observation.history = vec![a4a_models::Frame { images: hist, state: None }];
            r.observation.instruction = Instruction::Text("pick up the fork".into());
            r.sampling.seed = Some(b as u64);
            r.unnorm_key = policy.spec().unnorm_keys.first().cloned();
            r
        })
        .collect()
}

fn call(policy: &OctoPolicy, reqs: &[Request]) -> anyhow::Result<()> {
    let prepared: Vec<Prepared> = reqs.iter().map(|r| policy.prepare(r)).collect::<a4a_models::Result<_>>()?;
    let batch: Vec<&Prepared> = prepared.iter().collect();
    Device::Cpu.with_context(|| policy.forward(&batch, &mut a4a_models::NoEvents))?;
    Ok(())
}

/// CPU seconds this process has used (all threads), from /proc/self/stat; 0 elsewhere.
fn cpu_seconds() -> f64 {
    const TICKS_PER_SECOND: f64 = 100.0;
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // After the parenthesised command name come fields 3.. of proc(5): utime is 14, stime 15.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let field = |n: usize| f.get(n - 3).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    (field(14) + field(15)) / TICKS_PER_SECOND
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(args.next().context("usage: octo_bench DIR [ITERS] [BATCH...]")?);
    let iters: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(10);
    let batches: Vec<usize> = args.map(|s| s.parse()).collect::<Result<_, _>>()?;
    let batches = if batches.is_empty() { vec![1, 8] } else { batches };
    let t0 = Instant::now();
    let mut policy = octo::load(&dir, &LoadOptions::default())?;
    eprintln!("loaded {} in {:.1} s", dir.display(), t0.elapsed().as_secs_f64());
    for &batch in &batches {
        for cached in [true, false] {
            policy = policy.with_cache_capacity(if cached { octo::INSTRUCTION_CACHE_CAPACITY } else { 0 });
            let reqs = requests(&policy, batch);
            call(&policy, &reqs)?;
            let (t, cpu) = (Instant::now(), cpu_seconds());
            for _ in 0..iters {
                call(&policy, &reqs)?;
            }
            let secs = t.elapsed().as_secs_f64() / iters as f64;
            let cpu = (cpu_seconds() - cpu) / iters as f64;
            println!(
                "{{\"impl\": \"a4a\", \"batch\": {batch}, \"t5\": \"{}\", \"iters\": {iters}, \"ms_per_call\": {:.1}, \"calls_per_s\": {:.3}, \"cpu_ms_per_call\": {:.0}}}",
                if cached { "cached" } else { "uncached" },
                secs * 1e3,
                1.0 / secs,
                cpu * 1e3
            );
        }
    }
    Ok(())
}
