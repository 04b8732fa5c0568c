//! A fixed-rate control loop against an a4a server, the way a robot runs one: every tick
//! executes one action from the current chunk, and the next chunk is requested in the
//! background before the queue runs dry, so the loop never blocks on the network.
//!
//! ```sh
//! cargo run --release -p a4a-server -- serve &
//! cargo run --release -p a4a-client --example control_loop -- --model pi0_tiny --hz 20 --ticks 100
//! ```
//!
//! The "robot" is simulated: camera frames are a moving test pattern and the state integrates
//! the executed actions.

use std::time::{Duration, Instant};

use a4a_client::{ActionQueue, Client, Observation, PredictOptions};
use anyhow::Context;
use clap::Parser;
use tokio::sync::mpsc;
use tokio::time::MissedTickBehavior;

#[derive(Parser)]
struct Args {
    /// Server endpoint.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    endpoint: String,
    /// Model name (default: the first model the server lists).
    #[arg(long)]
    model: Option<String>,
    /// Control rate, Hz.
    #[arg(long, default_value_t = 10.0)]
    hz: f64,
    /// Control ticks to run.
    #[arg(long, default_value_t = 50)]
    ticks: u64,
    /// Request the next chunk when this many actions are left (default: half a chunk).
    #[arg(long)]
    refill_at: Option<usize>,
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

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    anyhow::ensure!(args.hz > 0.0 && args.hz.is_finite(), "--hz must be positive");
    let client = Client::connect(args.endpoint.clone()).await.context("connecting")?;
    let info = match &args.model {
        Some(name) => client.model_info(name).await?,
        None => client.list_models().await?.into_iter().next().context("the server lists no model")?,
    };
    let refill_at = args.refill_at.unwrap_or(info.chunk_size as usize / 2);
    println!(
        "{}: {} cameras, state {}, actions {} x {}; {} Hz, refill at {refill_at} actions left",
        info.name,
        info.cameras.len(),
        info.state_dim,
        info.chunk_size,
        info.action_dim,
        args.hz
    );

    let mut queue = ActionQueue::new(refill_at);
    let mut state = vec![0.0f32; info.state_dim as usize];
    let (tx, mut rx) = mpsc::unbounded_channel();
    let mut ticker = tokio::time::interval(Duration::from_secs_f64(1.0 / args.hz));
    ticker.set_missed_tick_behavior(MissedTickBehavior::Skip);
    let (mut executed, mut starved, mut requests) = (0u64, 0u64, 0u64);
    let mut latencies: Vec<Duration> = Vec::new();
    for tick in 0..args.ticks {
        ticker.tick().await;
        while let Ok((answer, stamp, latency)) = rx.try_recv() {
            match answer {
                Ok(chunk) => {
                    queue.receive(&chunk, stamp);
                    latencies.push(latency);
                }
                Err(e) => {
                    eprintln!("tick {tick}: request failed: {e}");
                    queue.request_failed();
                }
            }
        }
        if queue.should_request() {
            let mut obs = Observation::new();
            for cam in &info.cameras {
                obs = obs.image(&cam.name, &frame(cam.width, cam.height, tick));
            }
            let obs = obs.state(state.clone()).instruction(args.instruction.clone());
            let stamp = queue.request_sent();
            requests += 1;
            let (client, model, tx) = (client.clone(), info.name.clone(), tx.clone());
            tokio::spawn(async move {
                let t0 = Instant::now();
                let answer = client.predict_with(&model, obs, &PredictOptions::seeded(tick)).await.map(|p| p.chunk);
                let _ = tx.send((answer, stamp, t0.elapsed()));
            });
        }
        match queue.pop() {
            Some(action) => {
                executed += 1;
                for (s, a) in state.iter_mut().zip(&action) {
                    *s += a / args.hz as f32;
                }
            }
            None => starved += 1,
        }
    }
    latencies.sort();
    let pct = |q: f64| latencies.get(((latencies.len() as f64 - 1.0) * q).round() as usize).copied();
    println!(
        "{} ticks: {executed} actions executed, {starved} ticks without an action, {requests} requests",
        args.ticks
    );
    if let (Some(p50), Some(max)) = (pct(0.5), latencies.last()) {
        println!("request latency p50 {:.2} ms, max {:.2} ms", p50.as_secs_f64() * 1e3, max.as_secs_f64() * 1e3);
    }
    Ok(())
}
