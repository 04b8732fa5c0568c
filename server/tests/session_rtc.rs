//! Behavioural proof of real-time chunking through the real server: the bimodal toy of
//! `session_toy` (each independent chunk picks one of two trajectories at random).
//!
//! 1. Chunk boundaries (the Kinetix protocol, driven step by step so that it is deterministic):
//!    an observation at step n0 is answered with a chunk from n0; the robot executes d more
//!    actions of the old chunk while it is computed, then the new one up to n0 + s. Plain
//!    chunks jump between modes at boundaries; RTC chunks continue the executed one.
//! 2. A real-time control loop with the client's `Session` handle at 50 Hz and 200 ms of
//!    inference: no tick after the first chunk misses its action, and every executed action is
//!    the one the server's chunk holds for that step.

mod session_toy;

use std::sync::Arc;
use std::time::Duration;

use a4a_client::session::{Session, SessionMode, SessionOptions};
use a4a_models::Family;
use a4a_proto::v1 as pb;
use a4a_server::ServerOptions;
use a4a_server::batcher::BatchLimits;
use session_toy::{Conn, Toy, mode, open_msg, serve};

const H: usize = 16;
const DELAY: usize = 4;
const EXECUTE: usize = 6;
const BOUNDARIES: usize = 40;
const SEEDS: [u64; 3] = [1, 2, 3];

/// Largest step between consecutive actions of one mode trajectory.
fn natural_step() -> f32 {
    (0..200).map(|n| (mode(1.0, n as f32 + 1.0) - mode(1.0, n as f32)).abs()).fold(0.0, f32::max)
}

/// Seam statistics of one run: (largest jump at a boundary, boundaries that switched mode).
async fn rollout(client: &a4a_client::Client, mode_pb: pb::SessionMode, seed: u64) -> (f32, usize) {
    let mut open = open_msg("toy", mode_pb);
    open.execution_steps = EXECUTE as u32;
    open.sampling = Some(pb::Sampling { seed: Some(seed), noise: None, num_steps: 0 });
    open.rtc = Some(pb::RtcOptions { guided_horizon: (H - EXECUTE) as u32, ..Default::default() });
    let (mut conn, opened) = Conn::open(client, open).await.expect("opens");
    assert_eq!(opened.execution_steps as usize, EXECUTE);
    let mut executed: Vec<f32> = Vec::new();
    let mut seams = Vec::new();
    let mut current: Option<(u64, Vec<f32>)> = None;
    for b in 0..BOUNDARIES {
        let n0 = (b * EXECUTE) as u64;
        conn.observe(b as u64 + 1, n0, "", Some(DELAY as u32)).await;
        let c = conn.chunk().await;
        assert_eq!(c.start_step, n0);
        let new = c.chunk.expect("actions").values;
        let switch = match &current {
            // Cold start: nothing executes while the first chunk is computed.
            None => 0,
            Some((start, old)) => {
                for s in n0..n0 + DELAY as u64 {
                    executed.push(old[(s - start) as usize]);
                }
                DELAY
            }
        };
        if current.is_some() {
            seams.push(executed.len());
        }
        executed.extend_from_slice(&new[switch..EXECUTE]);
        current = Some((n0, new));
    }
    let side = |n: usize, x: f32| (x - mode(1.0, n as f32)).abs() < (x - mode(-1.0, n as f32)).abs();
    let mut jump = 0.0f32;
    let mut switches = 0;
    for &k in &seams {
        jump = jump.max((executed[k] - executed[k - 1]).abs());
        if side(k, executed[k]) != side(k - 1, executed[k - 1]) {
            switches += 1;
        }
    }
    (jump, switches)
}

#[tokio::test]
async fn rtc_keeps_the_mode_across_chunk_boundaries() {
    let toy = Arc::new(Toy::new(Family::Pi0, H));
    let batching = BatchLimits { max_batch: 8, max_delay: Duration::ZERO, queue_capacity: 32 };
    let (_server, client) = serve("toy", toy, batching, ServerOptions::default()).await;
    let (mut naive_jump, mut naive_switches, mut rtc_jump, mut rtc_switches) = (0.0f32, 0, 0.0f32, 0);
    for seed in SEEDS {
        let (j, s) = rollout(&client, pb::SessionMode::Chunk, seed).await;
        naive_jump = naive_jump.max(j);
        naive_switches += s;
        let (j, s) = rollout(&client, pb::SessionMode::Rtc, seed).await;
        rtc_jump = rtc_jump.max(j);
        rtc_switches += s;
    }
    let natural = natural_step();
    let boundaries = SEEDS.len() * (BOUNDARIES - 1);
    eprintln!(
        "{boundaries} boundaries: naive max jump {naive_jump:.3}, {naive_switches} mode switches; \
         RTC max jump {rtc_jump:.3}, {rtc_switches} switches; natural step {natural:.3}"
    );
    // Two independent 50/50 picks disagree at about half the boundaries.
    assert!(naive_switches * 4 > boundaries, "naive chunks rarely switched ({naive_switches}/{boundaries})");
    assert!(naive_jump > 1.0, "naive max jump {naive_jump}");
    assert!(rtc_switches * 10 <= naive_switches, "RTC switched {rtc_switches} times, naive {naive_switches}");
    assert!(rtc_jump < 4.0 * natural, "RTC max jump {rtc_jump} vs natural step {natural}");
    assert!(rtc_jump * 3.0 < naive_jump, "RTC {rtc_jump} vs naive {naive_jump}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_50hz_loop_with_200ms_inference_never_misses_a_tick() {
    const CHUNK: usize = 50;
    const HZ: f64 = 50.0;
    const TICKS: u64 = 150;
    let mut toy = Toy::new(Family::Pi0, CHUNK);
    toy.delay = Duration::from_millis(200);
    let batching = BatchLimits { max_batch: 8, max_delay: Duration::ZERO, queue_capacity: 32 };
    let (_server, client) = serve("toy", Arc::new(toy), batching, ServerOptions::default()).await;
    let period = Duration::from_secs_f64(1.0 / HZ);
    let mut options = SessionOptions::new("toy", SessionMode::Rtc, period);
    options.seed = Some(5);
    let session = Session::open(&client, options).await.expect("opens");
    let mut ticker = tokio::time::interval(period);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
    let mut ticks = Vec::new();
    for _ in 0..TICKS {
        ticker.tick().await;
        let t = session.tick(|| a4a_client::Observation::new().state(vec![0.0])).expect("tick");
        ticks.push(t);
    }
    let first = ticks.iter().position(|t| t.action.is_some()).expect("a chunk arrived");
    let missed: Vec<u64> = ticks[first..].iter().filter(|t| t.action.is_none()).map(|t| t.step).collect();
    assert!(missed.is_empty(), "ticks without an action after the first chunk: {missed:?}");
    let chunks = session.merged_chunks();
    assert!(chunks.len() >= 3, "only {} chunks in {TICKS} ticks", chunks.len());
    for t in &ticks[first..] {
        let (_, start, values) = chunks.iter().find(|(id, _, _)| *id == t.chunk_id).expect("the chunk was merged");
        let offset = (t.step - start) as usize;
        assert_eq!(t.action.as_deref(), values.get(offset..offset + 1), "step {} of chunk {}", t.step, t.chunk_id);
    }
    // The delay estimate counts the steps that passed: about 200 ms at 20 ms per step (fewer
    // when a loaded machine delays the ticks).
    let d = session.delay().expect("measured");
    assert!((5..CHUNK).contains(&d), "delay estimate {d} steps");
}
