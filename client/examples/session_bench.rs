//! A control-loop benchmark of the `Session` stream: one simulated robot at a fixed rate, with an
//! optional extra latency on every reply, reporting how smooth the executed actions are at
//! chunk boundaries and how many ticks found no action.
//!
//! ```sh
//! target/release/a4a-server serve &
//! cargo run --release -p a4a-client --example session_bench -- --mode rtc --hz 50 --seconds 10 \
//!     --simulated-delay-ms 100 --json
//! ```
//!
//! The loop is `a4a_client::session::Clock`, the schedule and trigger logic of
//! `a4a_client::Session`, driven here by hand so that replies can be held back:
//! `--simulated-delay-ms D` holds every message from the server D ms after it arrived before the
//! clock sees it (a FIFO delay line), which is what a slow network or a slower accelerator looks
//! like to the robot. The server is not slowed down and its batching is unchanged; the measured
//! delay that the client sends with each observation (steps between sending it and merging its
//! chunk) includes the hold, so RTC pins as many actions as the loop really executed meanwhile.
//!
//! Statistics (every action is compared with the previous *executed* one, holds skipped; |Δ| is
//! the largest absolute change over the action's dimensions, robot units):
//! - `boundary`: consecutive executed actions that come from different chunks;
//! - `within`: consecutive executed actions of the same chunk;
//! - `seam` (disagreement): at each switch from chunk A to chunk B, |B − A| at the last step
//!   executed from A (where B covers it): how well the new chunk continues what was executed.
//!   For a policy whose consecutive actions are far apart anyway (a random checkpoint), this
//!   separates the modes where the boundary jump cannot;
//! - `missed`: ticks without an action after the first chunk arrived (the robot holds), and
//!   the cold start (ticks before the first chunk) separately.

use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use a4a_client::session::{Clock, SessionMode};
use a4a_client::{Client, Observation};
use a4a_proto::v1 as pb;
use anyhow::Context;
use clap::{Parser, ValueEnum};
use tokio::sync::mpsc;
use tokio::time::MissedTickBehavior;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Mode {
    /// Plain chunks, appended.
    Chunk,
    /// Real-time chunking.
    Rtc,
    /// ACT temporal ensembling on the server.
    Ensemble,
}

#[derive(Parser)]
struct Args {
    /// Server endpoint.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    endpoint: String,
    /// Model name (default: the first model the server lists).
    #[arg(long)]
    model: Option<String>,
    /// Control rate, Hz.
    #[arg(long, default_value_t = 20.0)]
    hz: f64,
    /// Seconds of control (ticks = hz × seconds).
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Chunking mode.
    #[arg(long, value_enum, default_value_t = Mode::Rtc)]
    mode: Mode,
    /// Actions executed per chunk (0: the server's default for the mode).
    #[arg(long, default_value_t = 0)]
    execution_steps: u32,
    /// Extra latency: every reply is held this long on the client before the loop sees it.
    #[arg(long, default_value_t = 0)]
    simulated_delay_ms: u64,
    /// Sampler seed of the session.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// Instruction.
    #[arg(long, default_value = "pick up the red cube")]
    instruction: String,
}

/// A camera frame that changes with time, so consecutive observations differ.
fn frame(width: u32, height: u32, tick: u64) -> image::RgbImage {
    image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([(x as u64 + tick) as u8, (y as u64 * 2 + tick) as u8, ((x + y) / 2) as u8])
    })
}

/// What the reply side shares with the loop.
struct Shared {
    clock: Clock,
    dim: usize,
    merged: u64,
    notices: u64,
    inference_us: Vec<u64>,
    /// Every merged chunk: id → (start step, values).
    chunks: std::collections::HashMap<u64, (u64, Vec<f32>)>,
    error: Option<String>,
}

fn lock(shared: &Mutex<Shared>) -> std::sync::MutexGuard<'_, Shared> {
    shared.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Applies the server's messages to the clock, each `hold` after it arrived (in order).
async fn apply(
    mut line: mpsc::UnboundedReceiver<(Instant, pb::SessionResponse)>,
    shared: Arc<Mutex<Shared>>,
    hold: Duration,
) {
    while let Some((arrived, msg)) = line.recv().await {
        tokio::time::sleep_until((arrived + hold).into()).await;
        let mut s = lock(&shared);
        match msg.msg {
            Some(pb::session_response::Msg::Chunk(c)) => {
                let (values, dim) = c.chunk.as_ref().map(|a| (a.values.clone(), a.dim as usize)).unwrap_or_default();
                if dim != s.dim || values.len() % dim.max(1) != 0 {
                    s.error = Some(format!("chunk of dim {dim}, the session has {}", s.dim));
                    return;
                }
                if s.clock.merge(&c, &values, dim) {
                    s.merged += 1;
                    s.chunks.insert(c.chunk_id, (c.start_step, values));
                    if let Some(t) = &c.timing {
                        s.inference_us.push(t.inference_us);
                    }
                }
            }
            Some(pb::session_response::Msg::Notice(n)) => {
                s.notices += 1;
                s.clock.notice(n.sequence);
            }
            _ => {}
        }
    }
}

/// max / mean of |Δa| over a set of transitions.
#[derive(Default)]
struct Jumps {
    max: f32,
    sum: f64,
    n: u64,
}

impl Jumps {
    fn add(&mut self, d: f32) {
        self.max = self.max.max(d);
        self.sum += f64::from(d);
        self.n += 1;
    }
    fn mean(&self) -> f64 {
        if self.n == 0 { 0.0 } else { self.sum / self.n as f64 }
    }
}

fn percentile(v: &[u64], p: f64) -> u64 {
    let mut v = v.to_vec();
    v.sort_unstable();
    if v.is_empty() { 0 } else { v[((v.len() - 1) as f64 * p).round() as usize] }
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    anyhow::ensure!(args.hz > 0.0 && args.hz.is_finite(), "--hz must be positive");
    let client = Client::connect(args.endpoint.clone()).await.context("connecting")?;
    let info = match &args.model {
        Some(name) => client.model_info(name).await?,
        None => client.list_models().await?.into_iter().next().context("the server lists no model")?,
    };
    let period = Duration::from_secs_f64(1.0 / args.hz);
    let mode = match args.mode {
        Mode::Chunk => SessionMode::Chunk,
        Mode::Rtc => SessionMode::Rtc,
        Mode::Ensemble => SessionMode::Ensemble,
    };
    let open = pb::SessionOpen {
        model: info.name.clone(),
        mode: mode.into(),
        control_period_us: period.as_micros().min(u128::from(u32::MAX)) as u32,
        execution_steps: args.execution_steps,
        sampling: Some(pb::Sampling { seed: Some(args.seed), noise: None, num_steps: 0 }),
        rtc: None,
        ensemble_coeff: 0.0,
        unnorm_key: String::new(),
    };
    let (tx, rx) = mpsc::channel(4);
    tx.send(pb::SessionRequest { msg: Some(pb::session_request::Msg::Open(open)) }).await?;
    let mut responses = client.raw().session(ReceiverStream::new(rx)).await?.into_inner();
    let opened = match responses.next().await {
        Some(Ok(pb::SessionResponse { msg: Some(pb::session_response::Msg::Opened(o)) })) => o,
        other => anyhow::bail!("expected SessionOpened, got {other:?}"),
    };
    let clock = Clock::new(mode, opened.chunk_size as usize, opened.execution_steps as usize, 1);
    let shared = Arc::new(Mutex::new(Shared {
        clock,
        dim: opened.action_dim as usize,
        merged: 0,
        notices: 0,
        inference_us: Vec::new(),
        chunks: Default::default(),
        error: None,
    }));
    // Reader: stamps each message on arrival; the applier releases it `hold` later.
    let (line_tx, line_rx) = mpsc::unbounded_channel();
    let reader = {
        let shared = Arc::clone(&shared);
        tokio::spawn(async move {
            while let Some(msg) = responses.next().await {
                match msg {
                    Ok(m) => {
                        if line_tx.send((Instant::now(), m)).is_err() {
                            return;
                        }
                    }
                    Err(status) => {
                        lock(&shared).error = Some(status.to_string());
                        return;
                    }
                }
            }
        })
    };
    let applier = tokio::spawn(apply(line_rx, Arc::clone(&shared), Duration::from_millis(args.simulated_delay_ms)));

    let ticks = (args.hz * args.seconds).round().max(1.0) as u64;
    let mut state = vec![0.0f32; info.state_dim as usize];
    let mut ticker = tokio::time::interval(period);
    // A robot's real-time loop runs every step; a late tick here is the host's, not the policy's.
    ticker.set_missed_tick_behavior(MissedTickBehavior::Burst);
    let start = tokio::time::Instant::now();
    let (mut boundary, mut within, mut seam) = (Jumps::default(), Jumps::default(), Jumps::default());
    let dim = opened.action_dim as usize;
    let linf = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
    let (mut cold, mut missed, mut sent, mut executed) = (0u64, 0u64, 0u64, 0u64);
    let mut max_late = Duration::ZERO;
    let mut last: Option<(u64, Vec<f32>, u64)> = None;
    let mut delay_max = 0usize;
    for tick in 0..ticks {
        let due = ticker.tick().await;
        max_late = max_late.max(due.elapsed());
        let (step, got, seam_d) = {
            let mut s = lock(&shared);
            if let Some(e) = s.error.take() {
                anyhow::bail!("session failed: {e}");
            }
            if s.clock.should_request() && tx.capacity() > 0 {
                let delay = s.clock.delay();
                let (sequence, cursor) = s.clock.request_sent();
                let mut obs = Observation::new();
                for cam in &info.cameras {
                    obs = obs.image(&cam.name, &frame(cam.width, cam.height, tick));
                }
                let obs = obs.state(state.clone()).instruction(args.instruction.clone());
                let msg = pb::SessionObservation {
                    sequence,
                    cursor,
                    observation: Some(obs.into_proto()),
                    delay: delay.map(|d| d as u32),
                    chunk_id: 0,
                    continuation: None,
                };
                if tx.try_send(pb::SessionRequest { msg: Some(pb::session_request::Msg::Observation(msg)) }).is_ok() {
                    sent += 1;
                } else {
                    s.clock.notice(sequence);
                }
            }
            delay_max = delay_max.max(s.clock.delay().unwrap_or(0));
            let (step, got) = s.clock.pop();
            // At a switch of chunks: the new chunk's action for the last step executed from the
            // old one, against what was executed there.
            let seam_d = match (&got, &last) {
                (Some(a), Some((prev_id, prev, prev_step))) if a.chunk_id != *prev_id => {
                    s.chunks.get(&a.chunk_id).filter(|(start, _)| start <= prev_step).and_then(|(start, v)| {
                        v.get((prev_step - start) as usize * dim..).map(|r| linf(&r[..dim], prev))
                    })
                }
                _ => None,
            };
            (step, got, seam_d)
        };
        let Some(action) = got else {
            if last.is_none() {
                cold += 1
            } else {
                missed += 1
            }
            continue;
        };
        executed += 1;
        debug_assert_eq!(step, tick);
        if let Some((chunk, prev, _)) = &last {
            let d = linf(prev, &action.action);
            if *chunk == action.chunk_id { within.add(d) } else { boundary.add(d) }
        }
        if let Some(d) = seam_d {
            seam.add(d);
        }
        for (x, a) in state.iter_mut().zip(&action.action) {
            *x += a / args.hz as f32;
        }
        last = Some((action.chunk_id, action.action, step));
    }
    let wall = start.elapsed();
    reader.abort();
    applier.abort();
    let s = lock(&shared);
    let inference_ms_p50 = percentile(&s.inference_us, 0.5) as f64 / 1e3;
    let inference_ms_max = percentile(&s.inference_us, 1.0) as f64 / 1e3;
    let ratio = if within.mean() > 0.0 { boundary.mean() / within.mean() } else { f64::NAN };
    if args.json {
        let summary = serde_json::json!({
            "model": info.name,
            "mode": format!("{:?}", args.mode).to_uppercase(),
            "hz": args.hz,
            "simulated_delay_ms": args.simulated_delay_ms,
            "chunk_size": opened.chunk_size,
            "execution_steps": opened.execution_steps,
            "ticks": ticks,
            "executed": executed,
            "cold_start_ticks": cold,
            "missed_ticks": missed,
            "observations_sent": sent,
            "chunks_merged": s.merged,
            "notices": s.notices,
            "boundaries": boundary.n,
            "boundary_jump_max": boundary.max,
            "boundary_jump_mean": boundary.mean(),
            "within_jump_max": within.max,
            "within_jump_mean": within.mean(),
            "boundary_over_within_mean": ratio,
            "seams": seam.n,
            "seam_disagreement_max": seam.max,
            "seam_disagreement_mean": seam.mean(),
            "delay_estimate_max_steps": delay_max,
            "server_inference_ms_p50": inference_ms_p50,
            "server_inference_ms_max": inference_ms_max,
            "max_tick_late_ms": max_late.as_secs_f64() * 1e3,
            "wall_s": wall.as_secs_f64(),
        });
        println!("{summary}");
    } else {
        println!(
            "{} {:?} at {} Hz, +{} ms: chunk {} x {}, {} executed per chunk",
            info.name,
            args.mode,
            args.hz,
            args.simulated_delay_ms,
            opened.chunk_size,
            opened.action_dim,
            opened.execution_steps
        );
        println!(
            "{ticks} ticks in {:.1} s: {executed} executed, {cold} before the first chunk, {missed} missed after it; \
             {sent} observations, {} chunks merged, {} notices; delay estimate up to {delay_max} steps; \
             server inference p50 {inference_ms_p50:.1} ms, max {inference_ms_max:.1} ms; latest tick {:.1} ms late",
            wall.as_secs_f64(),
            s.merged,
            s.notices,
            max_late.as_secs_f64() * 1e3
        );
        println!(
            "|Δa| at {} chunk boundaries: max {:.4}, mean {:.4}; within chunks ({}): max {:.4}, mean {:.4}; \
             boundary / within (means) {ratio:.2}; new vs executed at the last old step ({}): max {:.4}, mean {:.4}",
            boundary.n,
            boundary.max,
            boundary.mean(),
            within.n,
            within.max,
            within.mean(),
            seam.n,
            seam.max,
            seam.mean()
        );
    }
    Ok(())
}
