//! `PredictAffordance` next to `Predict` on one backbone, for `docs/benchmarks.md`: times
//! `prepare + forward` (what the model thread and the preprocessing pool do per request) of a
//! stage-two checkpoint and of stage-one twins sharing its backbone, and the per-step robust
//! rigid fit of the predicted tracks (the server's post-processing), batch of 1, in one run.
//!
//! `affordance_bench ITERS STAGE2_DIR STAGE1_DIR...` — driven by `tests/bench/affordance/run.sh`.

// The server's allocator (server/src/main.rs), so that this times what is served.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::path::PathBuf;
use std::time::Instant;

use a4a_models::geometry::{self, FitOptions, RobustOptions};
use a4a_models::{Image, Instruction, LoadOptions, Observation, Output, PointQuery, Policy, Request, Sampling};
use anyhow::{Context, Result, bail};

const TASK: &str = "pick up the red block and place it in the bowl";
const SIDE: usize = 224;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn request(policy: &dyn Policy) -> Result<Request> {
    let spec = policy.spec();
    let pixels: Vec<u8> = (0..SIDE * SIDE * 3).map(|i: usize| (i.wrapping_mul(31) % 251) as u8).collect();
    let images = spec
        .cameras
        .iter()
        .map(|c| Ok((c.name.clone(), Image::rgb8(SIDE, SIDE, pixels.clone())?)))
        .collect::<Result<Vec<_>>>()?;
    let points = spec.affordance.as_ref().map(|a| {
        let xyz = (0..a.num_points * a.context_frames * 3)
            .map(|i| match i % 3 {
                2 => 0.6 + 0.001 * (i % 97) as f32,
                _ => 0.002 * (i % 101) as f32 - 0.1,
            })
            .collect();
        PointQuery {
            num_points: a.num_points,
            frames: a.context_frames,
            xyz,
            valid: vec![true; a.num_points],
            horizon: a.horizon,
        }
    });
    Ok(Request {
        observation: Observation {
            images,
            state: spec.state_dim.map(|d| vec![0.1; d]),
            instruction: Instruction::Text(TASK.into()),
            ..Default::default()
        },
        points,
        sampling: Sampling { seed: Some(0), ..Default::default() },
        unnorm_key: None,
        guidance: None,
    })
}

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let iters: usize = args.next().context("usage: affordance_bench ITERS STAGE2_DIR STAGE1_DIR...")?.parse()?;
    let dirs: Vec<PathBuf> = args.map(PathBuf::from).collect();
    if dirs.len() < 2 || iters == 0 {
        bail!("usage: affordance_bench ITERS STAGE2_DIR STAGE1_DIR...");
    }
    let policies =
        dirs.iter().map(|d| Ok(a4a_models::load(d, &LoadOptions::default())?)).collect::<Result<Vec<_>>>()?;
    let requests = policies.iter().map(|p| request(p.as_ref())).collect::<Result<Vec<_>>>()?;
    let run = |i: usize| -> Result<(f64, Vec<Output>)> {
        let t = Instant::now();
        let p = policies[i].prepare(&requests[i])?;
        let out = candle_core::Device::Cpu.with_context(|| policies[i].forward(&[&p], &mut a4a_models::NoEvents))?;
        Ok((t.elapsed().as_secs_f64() * 1e3, out))
    };
    let mut outputs = Vec::new();
    for i in 0..policies.len() {
        outputs.push(run(i)?.1); // warm-up
    }
    // Interleaved, so that load on a shared machine hits every model alike; ratios per round.
    let mut ms = vec![Vec::with_capacity(iters); policies.len()];
    let mut ratios = vec![Vec::with_capacity(iters); policies.len()];
    for _ in 0..iters {
        let round: Vec<f64> = (0..policies.len()).map(|i| run(i).map(|r| r.0)).collect::<Result<_>>()?;
        for (i, t) in round.iter().enumerate() {
            ms[i].push(*t);
            ratios[i].push(t / round[0]);
        }
    }
    let robust = FitOptions { robust: Some(RobustOptions::default()) };
    println!(
        "| model | stage | suffix tokens | prepare + forward, median (ms) | vs. stage two, median of rounds | robust fit of its tracks (ms) |"
    );
    println!("|---|---|---|---|---|---|");
    for (i, dir) in dirs.iter().enumerate() {
        let spec = policies[i].spec();
        let (tokens, fit) = match (&outputs[i][0], &requests[i].points) {
            (Output::Tracks(tracks), Some(q)) => {
                let c = q.frames;
                let current: Vec<f32> =
                    (0..q.num_points).flat_map(|n| q.xyz[(n * c + c - 1) * 3..(n * c + c) * 3].to_vec()).collect();
                let mut fit_ms = Vec::new();
                for _ in 0..iters.max(20) {
                    let t = Instant::now();
                    std::hint::black_box(geometry::fit_step_motions(&current, tracks, &robust));
                    fit_ms.push(t.elapsed().as_secs_f64() * 1e3);
                }
                (1 + tracks.horizon, format!("{:.2}", median(fit_ms)))
            }
            _ => (1 + spec.chunk_size, "–".into()),
        };
        println!(
            "| {} | {} | {tokens} | {:.1} | {:.3} | {fit} |",
            dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
            spec.stage,
            median(ms[i].clone()),
            median(ratios[i].clone())
        );
    }
    Ok(())
}
