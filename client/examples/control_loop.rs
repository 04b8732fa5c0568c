//! A fixed-rate control loop against an a4a server, the way a robot runs one: a `Session` owns
//! the control clock, every tick executes the action of the current absolute step, and the
//! next chunk is requested early enough (from the measured delay) that the loop never waits on
//! the network. `--mode rtc` asks the server for real-time chunking (π0, π0.5), `--mode chunk`
//! for plain chunks; the boundary jump printed at the end shows the difference.
//!
//! ```sh
//! cargo run --release -p a4a-server -- serve &
//! cargo run --release -p a4a-client --example control_loop -- --model pi0_tiny --hz 20 --ticks 200 --mode rtc
//! ```
//!
//! The "robot" is simulated: camera frames are a moving test pattern and the state integrates
//! the executed actions.

use std::time::Duration;

use a4a_client::session::{Session, SessionMode, SessionOptions};
use a4a_client::{Client, Observation};
use anyhow::Context;
use clap::{Parser, ValueEnum};
use tokio::time::MissedTickBehavior;

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Mode {
    /// Plain chunks, appended.
    Chunk,
    /// Real-time chunking.
    Rtc,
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
    #[arg(long, default_value_t = 10.0)]
    hz: f64,
    /// Control ticks to run.
    #[arg(long, default_value_t = 50)]
    ticks: u64,
    /// Chunking mode.
    #[arg(long, value_enum, default_value_t = Mode::Rtc)]
    mode: Mode,
    /// Actions executed per chunk (0: the server's default).
    #[arg(long, default_value_t = 0)]
    execution_steps: u32,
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
    let period = Duration::from_secs_f64(1.0 / args.hz);
    let mode = match args.mode {
        Mode::Chunk => SessionMode::Chunk,
        Mode::Rtc => SessionMode::Rtc,
    };
    let mut options = SessionOptions::new(info.name.clone(), mode, period);
    options.execution_steps = args.execution_steps;
    options.seed = Some(0);
    let session = Session::open(&client, options).await.context("opening the session")?;
    let opened = session.opened();
    println!(
        "{}: generation {}, mode {:?}, chunk {} x {}, {} executed per chunk; {} Hz",
        info.name, opened.generation, args.mode, opened.chunk_size, opened.action_dim, opened.execution_steps, args.hz
    );

    let mut state = vec![0.0f32; info.state_dim as usize];
    let mut ticker = tokio::time::interval(period);
    ticker.set_missed_tick_behavior(MissedTickBehavior::Skip);
    let (mut executed, mut sent) = (0u64, 0u64);
    let mut last: Option<(u64, Vec<f32>)> = None;
    let mut max_boundary_jump = 0.0f32;
    for tick in 0..args.ticks {
        ticker.tick().await;
        let t = session.tick(|| {
            let mut obs = Observation::new();
            for cam in &info.cameras {
                obs = obs.image(&cam.name, &frame(cam.width, cam.height, tick));
            }
            obs.state(state.clone()).instruction(args.instruction.clone())
        })?;
        sent += u64::from(t.sent.is_some());
        let Some(action) = t.action else { continue };
        executed += 1;
        if let Some((chunk, prev)) = &last
            && *chunk != t.chunk_id
        {
            let jump = prev.iter().zip(&action).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            max_boundary_jump = max_boundary_jump.max(jump);
        }
        for (s, a) in state.iter_mut().zip(&action) {
            *s += a / args.hz as f32;
        }
        last = Some((t.chunk_id, action));
    }
    println!(
        "{} ticks: {executed} actions executed, {} ticks without an action, {sent} observations sent, delay estimate {:?} steps",
        args.ticks,
        session.missed(),
        session.delay()
    );
    println!("largest action jump at a chunk boundary: {max_boundary_jump:.4}");
    Ok(())
}
