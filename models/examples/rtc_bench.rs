//! What real-time chunking costs a π0 / π0.5 forward: the same batch with and without
//! `guidance`, A/B interleaved so that load drifts hit both variants alike.
//!
//!     cargo run --release -p a4a-models --example rtc_bench -- MODEL_DIR REPS IN.safetensors...
//!
//! The prefix is what a session sends: the previous chunk of the same observations (another
//! seed) from the executed steps on, so `chunk − execute` rows in robot units, `delay` actions
//! pinned and the guided horizon at `chunk − execute` (the server's RTC defaults for
//! `execution_steps = execute`). Per input file it prints the medians of
//! - `prepare` + `forward` of the whole batch (one chunk per item), plain and guided;
//! - the denoising loop alone (`sample_guided` on one shared prefix cache), per Euler step;
//! - single denoising steps (velocity + update), plain and guided alternating step by step
//!   (`A4A_RTC_STEP_PAIRS` pairs, default 40);
//! - the guidance update alone (`BatchGuidance::guide`, the closed form applied per step);
//!
//! and the median of the paired guided / plain ratios. `A4A_RTC_DELAY` (default 4) and
//! `A4A_RTC_EXECUTE` (default half the chunk) change the prefix.

// The server's allocator (server/src/main.rs), so that this times what is served.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::path::Path;
use std::time::Instant;

use a4a_models::batch_io::{self, BatchOptions};
use a4a_models::policies::pi0::Pi0Policy;
use a4a_models::{ActionSpace, Guidance, NoEvents, Output, Policy, PrefixSchedule, Prepared, Request};
use anyhow::Context;
use candle_core::Device;

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { (v[n / 2 - 1] + v[n / 2]) / 2.0 }
}

fn env_usize(name: &str) -> anyhow::Result<Option<usize>> {
    std::env::var(name).ok().map(|s| s.parse().with_context(|| format!("{name}={s}"))).transpose()
}

/// Plain and guided timings of one quantity, paired by repetition.
#[derive(Default)]
struct Pairs {
    plain: Vec<f64>,
    guided: Vec<f64>,
}

impl Pairs {
    fn push(&mut self, guided: bool, secs: f64) {
        if guided { self.guided.push(secs) } else { self.plain.push(secs) }
    }

    fn ratio(&self) -> f64 {
        let r: Vec<f64> = self.plain.iter().zip(&self.guided).map(|(p, g)| g / p).collect();
        median(&r)
    }

    fn line(&self, what: &str, scale: f64, unit: &str) -> String {
        format!(
            "{what}: plain {:.4} {unit}, RTC {:.4} {unit}, RTC / plain {:.4} (median of {} pairs; plain {:.4}..{:.4})",
            median(&self.plain) * scale,
            median(&self.guided) * scale,
            self.ratio(),
            self.plain.len(),
            self.plain.iter().copied().fold(f64::INFINITY, f64::min) * scale,
            self.plain.iter().copied().fold(0.0, f64::max) * scale,
        )
    }
}

fn run(policy: &Pi0Policy, requests: &[Request]) -> anyhow::Result<Vec<Vec<f32>>> {
    let prepared: Vec<Prepared> = requests.iter().map(|r| policy.prepare(r)).collect::<Result<_, _>>()?;
    let refs: Vec<&Prepared> = prepared.iter().collect();
    policy
        .forward(&refs, &mut NoEvents)?
        .into_iter()
        .map(|o| match o {
            Output::Actions(a) => Ok(a.values),
            Output::Tracks(_) => anyhow::bail!("a stage-one checkpoint: RTC guides action chunks"),
        })
        .collect()
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let model = args.get(1).context("MODEL_DIR REPS IN.safetensors...")?;
    let reps: usize = args.get(2).context("REPS")?.parse().context("REPS")?;
    anyhow::ensure!(reps > 0 && args.len() > 3, "usage: rtc_bench MODEL_DIR REPS IN.safetensors...");
    println!("host: {}", a4a_models::nn::gemm::describe());
    let policy = Pi0Policy::load(Path::new(model), None, &Device::Cpu)?;
    let spec = policy.spec();
    let (chunk, dim) = (spec.chunk_size, spec.action_dim);
    let delay = env_usize("A4A_RTC_DELAY")?.unwrap_or(4);
    let execute = env_usize("A4A_RTC_EXECUTE")?.unwrap_or(chunk.div_ceil(2));
    anyhow::ensure!(execute < chunk && delay <= chunk - execute, "delay {delay}, execute {execute}, chunk {chunk}");
    let rows = chunk - execute;
    let step_pairs = env_usize("A4A_RTC_STEP_PAIRS")?.unwrap_or(40);
    println!(
        "{model}: chunk {chunk} x {dim}; prefix {rows} rows (previous chunk from step {execute}), delay {delay}, \
         guided horizon {rows}, LINEAR, beta 10; {reps} A/B pairs, {step_pairs} single-step pairs"
    );
    for input in &args[3..] {
        let plain =
            batch_io::read_requests(Path::new(input), &policy, &BatchOptions { seed: Some(0), ..Default::default() })?;
        let b_sz = plain.len();
        Device::Cpu.with_context(|| -> anyhow::Result<()> {
            // The chunk being executed: the same observations, other noise.
            let mut earlier = plain.clone();
            for (i, r) in earlier.iter_mut().enumerate() {
                r.sampling.noise = None;
                r.sampling.seed = Some(1000 + i as u64);
            }
            let previous = run(&policy, &earlier)?;
            let guided: Vec<Request> = plain
                .iter()
                .zip(&previous)
                .map(|(r, prev)| {
                    let mut r = r.clone();
                    r.guidance = Some(Guidance {
                        prefix: prev[execute * dim..].to_vec(),
                        rows,
                        space: ActionSpace::Robot,
                        delay,
                        horizon: rows,
                        schedule: PrefixSchedule::Linear,
                        max_guidance_weight: a4a_models::rtc::DEFAULT_MAX_GUIDANCE_WEIGHT,
                    });
                    r
                })
                .collect();
            // Warm-up of both variants; the guided chunk also shows that guidance acts.
            run(&policy, &plain)?;
            let out = run(&policy, &guided)?;
            let frozen = out
                .iter()
                .zip(&previous)
                .flat_map(|(new, prev)| {
                    new[..delay * dim].iter().zip(&prev[execute * dim..]).map(|(a, b)| (a - b).abs())
                })
                .fold(0.0f32, f32::max);

            let mut chunks = Pairs::default();
            let mut steps = Pairs::default();
            let mut guide = Pairs::default();
            let prep = |reqs: &[Request]| -> anyhow::Result<_> {
                let p: Vec<Prepared> = reqs.iter().map(|r| policy.prepare(r)).collect::<Result<_, _>>()?;
                let refs: Vec<&Prepared> = p.iter().collect();
                Ok(policy.batch_inputs(&refs)?)
            };
            let (inputs_plain, inputs_guided) = (prep(&plain)?, prep(&guided)?);
            let g = inputs_guided.guidance.as_ref().context("the guided batch carries guidance")?;
            let m = policy.model();
            let cache = m.prefill(
                &m.embed_prefix(&inputs_plain.images, &inputs_plain.tokens)?,
                &inputs_plain.prefix_pad(m.vision_config().num_patches()),
            )?;
            let n = inputs_plain.num_steps;
            for rep in 0..reps {
                // ABBA: each variant goes first in half of the pairs.
                let order = if rep % 2 == 0 { [false, true] } else { [true, false] };
                for guided_first in order {
                    let s = Instant::now();
                    run(&policy, if guided_first { &guided } else { &plain })?;
                    chunks.push(guided_first, s.elapsed().as_secs_f64());
                }
                for guided_first in order {
                    let s = Instant::now();
                    let x = m.sample_guided(
                        &cache,
                        &inputs_plain.noise,
                        inputs_plain.state.as_ref(),
                        n,
                        guided_first.then_some(g),
                    )?;
                    x.sum_all()?.to_scalar::<f32>()?;
                    steps.push(guided_first, s.elapsed().as_secs_f64() / n as f64);
                }
            }
            // One Euler step at a time, plain and guided alternating (ABBA) at every flow time:
            // the finest interleaving, so that load swings cancel in the paired ratio.
            let mut single = Pairs::default();
            for pair in 0..step_pairs {
                let k = pair % n;
                let t = 1.0 - k as f64 / n as f64;
                let order = if pair % 2 == 0 { [false, true] } else { [true, false] };
                for guided_first in order {
                    let s = Instant::now();
                    let mut v = m.velocity(&cache, &inputs_plain.noise, t as f32, inputs_plain.state.as_ref())?;
                    if guided_first {
                        v = g.guide(&inputs_plain.noise, &v, t)?;
                    }
                    let x = (&inputs_plain.noise + (v * (-1.0 / n as f64))?)?;
                    x.sum_all()?.to_scalar::<f32>()?;
                    single.push(guided_first, s.elapsed().as_secs_f64());
                }
            }
            for rep in 0..reps {
                let order = if rep % 2 == 0 { [false, true] } else { [true, false] };
                // The update alone against the same elementwise work without it (v·dt + x).
                let (x, v) = (&inputs_plain.noise, &((&inputs_plain.noise * 0.5)? + 0.1)?);
                for guided_first in order {
                    let iters = 200;
                    let s = Instant::now();
                    for k in 0..iters {
                        let t = 1.0 - (k % n) as f64 / n as f64;
                        let v = if guided_first { g.guide(x, v, t)? } else { v.clone() };
                        (x + (v * (-1.0 / n as f64))?)?;
                    }
                    guide.push(guided_first, s.elapsed().as_secs_f64() / iters as f64);
                }
            }
            println!("batch {b_sz} ({input}): frozen-prefix max |RTC − previous| {frozen:.2e}");
            println!("  {}", chunks.line("chunk (prepare + forward)", 1.0, "s"));
            println!("  {}", steps.line(&format!("denoising step (loop of {n} / {n})"), 1e3, "ms"));
            println!("  {}", single.line("one denoising step (velocity + update), alternating", 1e3, "ms"));
            println!("  {}", guide.line("Euler update, plain vs guided", 1e6, "us"));
            let added = median(&guide.guided) - median(&guide.plain);
            println!(
                "  guidance alone adds {:.2} us per step = {:.4}% of the plain denoising step",
                added * 1e6,
                100.0 * added / median(&steps.plain)
            );
            Ok(())
        })?;
    }
    Ok(())
}
