//! The server on the repository's tiny π0 / π0.5 checkpoints: gRPC results equal the offline
//! runner (`batch_io::run_requests`) for the same seed, batches equal singles, and the
//! embedded default serves both models.

mod common;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use a4a_client::{Observation, PredictOptions, StreamEvent};
use a4a_models::{Instruction, LoadOptions, Output, Policy, Request, Sampling, batch_io};
use clap::Parser;
use common::{limits, model, serve};

/// Batched and single forwards differ only in float summation order.
const BATCH_TOL: f32 = 1e-4;
/// The server and the offline runner run the same code on the same inputs.
const RUNNER_TOL: f32 = 1e-6;
const INSTRUCTION: &str = "pick up the red cube";
/// Working size of the tiny checkpoints' cameras.
const SIDE: u32 = 224;
/// The wrist camera is sent at another size, so the resize-with-pad path is served too.
const WRIST: (u32, u32) = (320, 240);

fn checkpoint(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/pi0").join(name)
}

fn load(name: &str) -> Arc<dyn Policy> {
    Arc::from(a4a_models::load(&checkpoint(name), &LoadOptions::default()).expect("tiny checkpoint loads"))
}

fn pixels(w: u32, h: u32, salt: u8) -> Vec<u8> {
    (0..w * h * 3).map(|i| ((i * 7 + u32::from(salt) * 31) % 251) as u8).collect()
}

fn state(i: u8) -> Vec<f32> {
    (0..8).map(|k| 0.1 * f32::from(i) - 0.05 * k as f32).collect()
}

fn observation(i: u8) -> Observation {
    Observation::new()
        .rgb8("image", SIDE, SIDE, pixels(SIDE, SIDE, i))
        .rgb8("wrist_image", WRIST.0, WRIST.1, pixels(WRIST.0, WRIST.1, i + 100))
        .state(state(i))
        .instruction(INSTRUCTION)
}

fn request(i: u8, seed: u64) -> Request {
    let img = |w: u32, h: u32, salt| a4a_models::Image::rgb8(h as usize, w as usize, pixels(w, h, salt)).unwrap();
    Request {
        observation: a4a_models::Observation {
            images: vec![("image".into(), img(SIDE, SIDE, i)), ("wrist_image".into(), img(WRIST.0, WRIST.1, i + 100))],
            state: Some(state(i)),
            instruction: Instruction::Text(INSTRUCTION.into()),
            history: vec![],
        },
        points: None,
        sampling: Sampling { seed: Some(seed), ..Default::default() },
        unnorm_key: None,
        guidance: None,
    }
}

fn offline(policy: &dyn Policy, req: Request) -> Vec<f32> {
    let out = candle_core::Device::Cpu.with_context(|| batch_io::run_requests(policy, &[req])).expect("runs");
    match out.into_iter().next() {
        Some(Output::Actions(c)) => c.values,
        other => panic!("{other:?}"),
    }
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[tokio::test]
async fn predict_and_predict_stream_equal_the_offline_runner() {
    for name in ["pi0_tiny", "pi05_tiny"] {
        let policy = load(name);
        let (server, client) = serve(vec![model(name, Arc::clone(&policy), limits(8, 0, 8))]).await;
        let want = offline(policy.as_ref(), request(3, 7));
        let spec = policy.spec();

        let got = client.predict_with(name, observation(3), &PredictOptions::seeded(7)).await.unwrap();
        assert_eq!((got.chunk.steps, got.chunk.dim), (spec.chunk_size, spec.action_dim));
        let d = max_diff(&got.chunk.values, &want);
        assert!(d <= RUNNER_TOL, "{name}: Predict differs from the runner by {d}");
        assert_eq!(got.timing.batch_size, 1);

        let mut stream = client.predict_stream(name, observation(3), &PredictOptions::seeded(7)).await.unwrap();
        let mut streamed = Vec::new();
        let mut done = false;
        while let Some(event) = stream.next().await.unwrap() {
            match event {
                StreamEvent::Step { index, action, .. } => {
                    assert_eq!(index, streamed.len() / spec.action_dim, "steps arrive in order");
                    streamed.extend(action);
                }
                StreamEvent::Progress { .. } => {}
                StreamEvent::Done(timing) => {
                    assert!(timing.total_us >= timing.inference_us);
                    done = true;
                }
            }
        }
        assert!(done, "{name}: no timing");
        let d = max_diff(&streamed, &want);
        assert!(d <= RUNNER_TOL, "{name}: PredictStream differs from the runner by {d}");

        let other = client.predict_with(name, observation(3), &PredictOptions::seeded(8)).await.unwrap();
        assert!(max_diff(&other.chunk.values, &want) > 1e-3, "{name}: the seed does not reach the sampler");
        server.shutdown().await.unwrap();
    }
}

#[tokio::test]
async fn eight_concurrent_clients_run_in_batches_equal_to_singles() {
    let name = "pi0_tiny";
    let policy = load(name);
    let (server, client) = serve(vec![model(name, Arc::clone(&policy), limits(8, 500, 16))]).await;
    common::wait_serving(server.local_addr(), name).await;
    let handles: Vec<_> = (0..8u8)
        .map(|i| {
            let client = client.clone();
            tokio::spawn(async move {
                client.predict_with(name, observation(i), &PredictOptions::seeded(40 + u64::from(i))).await.unwrap()
            })
        })
        .collect();
    let mut results = Vec::new();
    for h in handles {
        results.push(h.await.unwrap());
    }
    let largest = results.iter().map(|p| p.timing.batch_size).max().unwrap();
    assert!(largest > 1, "no batch formed");
    for (i, p) in results.iter().enumerate() {
        let single = offline(policy.as_ref(), request(i as u8, 40 + i as u64));
        let d = max_diff(&p.chunk.values, &single);
        assert!(d <= BATCH_TOL, "client {i} in a batch of {}: differs from a single by {d}", p.timing.batch_size);
    }
    server.shutdown().await.unwrap();
}

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    serve: a4a_server::config::ServeArgs,
}

#[tokio::test]
async fn with_no_model_configured_the_embedded_default_serves_pi0_and_pi05() {
    let args = Cli::try_parse_from(["serve"]).unwrap().serve;
    let plan = args.plan(None).unwrap();
    let embedded = a4a_server::embedded::Materialized::create().unwrap();
    let specs = a4a_server::config::load(&plan, Some(&embedded)).unwrap();
    let (server, client) = common::serve_with(specs, args.server_options().unwrap()).await;
    let models = client.list_models().await.unwrap();
    let names: Vec<(&str, &str)> = models.iter().map(|m| (m.name.as_str(), m.source.as_str())).collect();
    assert_eq!(names, [("pi0_tiny", "embedded:pi0_tiny"), ("pi05_tiny", "embedded:pi05_tiny")]);
    assert!(models.iter().all(|m| m.version.starts_with("fnv1a64:")));
    let on_disk = a4a_server::registry::checkpoint_version(&checkpoint("pi0_tiny")).unwrap();
    assert_eq!(models[0].version, on_disk, "the embedded files are the repository's");
    for m in &models {
        let chunk = client.predict(&m.name, observation(1)).await.unwrap();
        assert_eq!((chunk.steps, chunk.dim), (m.chunk_size as usize, m.action_dim as usize));
        assert!(chunk.values.iter().all(|v| v.is_finite()));
    }
    server.shutdown().await.unwrap();
    let dir = embedded.root().to_path_buf();
    drop(embedded);
    assert!(!dir.exists(), "the embedded checkpoints are cleaned up");
}

/// `--dtype bf16` applies to the embedded default too, and GetModel says so.
#[tokio::test]
async fn serve_with_dtype_bf16_reports_it_and_answers() {
    let args = Cli::try_parse_from(["serve", "--dtype", "bf16"]).unwrap().serve;
    let plan = args.plan(None).unwrap();
    let embedded = a4a_server::embedded::Materialized::create().unwrap();
    let specs = a4a_server::config::load(&plan, Some(&embedded)).unwrap();
    let (server, client) = common::serve_with(specs, args.server_options().unwrap()).await;
    for m in client.list_models().await.unwrap() {
        assert_eq!(client.model_info(&m.name).await.unwrap().dtype, "bf16", "{}", m.name);
        let chunk = client.predict(&m.name, observation(2)).await.unwrap();
        assert!(chunk.values.iter().all(|v| v.is_finite()));
    }
    server.shutdown().await.unwrap();
}
