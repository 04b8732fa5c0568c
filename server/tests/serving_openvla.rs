//! The server on the repository's tiny OpenVLA and OpenVLA-OFT checkpoints: what GetModel and
//! ListModels report, gRPC results equal to the offline runner, OpenVLA's progress streamed while
//! it decodes, and batches across clients equal to singles.

mod common;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use a4a_client::{Observation, PredictOptions, StreamEvent};
use a4a_models::{Event, EventSink, Instruction, LoadOptions, Output, Policy, PolicySpec, Prepared, Request, batch_io};
use a4a_proto::v1 as pb;
use common::{limits, model, serve, wait_serving};

/// The server and the offline runner run the same code on the same inputs.
const RUNNER_TOL: f32 = 1e-6;
/// Batched and single forwards differ only in float summation order.
const BATCH_TOL: f32 = 1e-4;
const SIDE: u32 = 224;
const OPENVLA_KEY: &str = "bridge_tiny";
/// Instructions of different token lengths, so that batches are ragged.
const TASKS: [&str; 4] = [
    "close the microwave",
    "pick up the black bowl and place it on the plate",
    "stack the cups",
    "put both the alphabet soup and the tomato sauce in the basket",
];
const EEF_NAMES: [&str; 7] = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"];

fn checkpoint(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/openvla").join(name)
}

fn load(name: &str) -> Arc<dyn Policy> {
    Arc::from(a4a_models::load(&checkpoint(name), &LoadOptions::default()).expect("tiny checkpoint loads"))
}

fn pixels(salt: u8) -> Vec<u8> {
    (0..SIDE * SIDE * 3).map(|i| ((i * 13 + u32::from(salt) * 37) % 253) as u8).collect()
}

fn cameras(spec: &PolicySpec) -> Vec<String> {
    spec.cameras.iter().map(|c| c.name.clone()).collect()
}

fn observation(spec: &PolicySpec, i: usize) -> Observation {
    let mut obs = Observation::new().instruction(TASKS[i % TASKS.len()]);
    for (k, cam) in cameras(spec).iter().enumerate() {
        obs = obs.rgb8(cam.clone(), SIDE, SIDE, pixels((i * 2 + k) as u8));
    }
    match spec.state_dim {
        Some(d) => obs.state((0..d).map(|k| 0.05 * k as f32 - 0.1 * i as f32).collect::<Vec<_>>()),
        None => obs,
    }
}

fn request(spec: &PolicySpec, i: usize, unnorm_key: Option<&str>) -> Request {
    let images = cameras(spec)
        .iter()
        .enumerate()
        .map(|(k, cam)| (cam.clone(), a4a_models::Image::rgb8(224, 224, pixels((i * 2 + k) as u8)).unwrap()))
        .collect();
    Request {
        observation: a4a_models::Observation {
            images,
            state: spec.state_dim.map(|d| (0..d).map(|k| 0.05 * k as f32 - 0.1 * i as f32).collect()),
            instruction: Instruction::Text(TASKS[i % TASKS.len()].into()),
            history: vec![],
        },
        unnorm_key: unnorm_key.map(str::to_string),
        ..Default::default()
    }
}

fn offline(policy: &dyn Policy, req: Request) -> a4a_models::ActionChunk {
    let out = candle_core::Device::Cpu.with_context(|| batch_io::run_requests(policy, &[req])).expect("runs");
    match out.into_iter().next() {
        Some(Output::Actions(c)) => c,
        other => panic!("{other:?}"),
    }
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn keyed(key: Option<&str>) -> PredictOptions {
    PredictOptions { unnorm_key: key.map(str::to_string), ..Default::default() }
}

#[tokio::test]
async fn list_and_get_model_report_chunks_cameras_and_action_names() {
    let (server, client) = serve(vec![
        model("openvla", load("openvla_tiny"), limits(8, 0, 8)),
        model("oft", load("oft_tiny"), limits(8, 0, 8)),
    ])
    .await;
    let names: Vec<String> = client.list_models().await.unwrap().into_iter().map(|m| m.name).collect();
    assert_eq!(names, ["openvla", "oft"]);

    let ov = client.model_info("openvla").await.unwrap();
    assert_eq!(ov.family, pb::Family::Openvla as i32);
    assert_eq!((ov.chunk_size, ov.action_dim, ov.state_dim), (1, 7, 0));
    assert_eq!(ov.action_names, EEF_NAMES);
    assert_eq!(
        ov.cameras.iter().map(|c| (c.name.as_str(), c.width, c.height)).collect::<Vec<_>>(),
        [("image", 224, 224)]
    );
    assert_eq!(ov.unnorm_keys, ["bridge_tiny", "fractal_tiny"]);
    assert_eq!(ov.default_unnorm_key, "");
    assert!(ov.needs_instruction && ov.normalized && ov.noise_shape.is_empty());

    let oft = client.model_info("oft").await.unwrap();
    assert_eq!(oft.family, pb::Family::OpenvlaOft as i32);
    assert_eq!((oft.chunk_size, oft.action_dim, oft.state_dim), (8, 7, 8));
    assert_eq!(oft.action_names, EEF_NAMES);
    assert_eq!(oft.cameras.iter().map(|c| c.name.as_str()).collect::<Vec<_>>(), ["image", "wrist_image"]);
    assert_eq!(oft.default_unnorm_key, "libero_tiny_no_noops");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn predict_and_predict_stream_equal_the_offline_runner() {
    for (name, key) in [("openvla_tiny", Some(OPENVLA_KEY)), ("oft_tiny", None)] {
        let policy = load(name);
        let spec = policy.spec().clone();
        let (server, client) = serve(vec![model(name, Arc::clone(&policy), limits(8, 0, 8))]).await;
        let want = offline(policy.as_ref(), request(&spec, 1, key));

        let got = client.predict_with(name, observation(&spec, 1), &keyed(key)).await.unwrap();
        assert_eq!((got.chunk.steps, got.chunk.dim), (spec.chunk_size, 7));
        let d = max_diff(&got.chunk.values, &want.values);
        assert!(d <= RUNNER_TOL, "{name}: Predict differs from the runner by {d}");
        assert_eq!(got.chunk.tokens, want.tokens.clone().unwrap_or_default(), "{name}: token ids");

        let mut stream = client.predict_stream(name, observation(&spec, 1), &keyed(key)).await.unwrap();
        let (mut steps, mut progress) = (Vec::new(), Vec::new());
        while let Some(event) = stream.next().await.unwrap() {
            match event {
                StreamEvent::Step { index, action, tokens, .. } => steps.push((index, action, tokens)),
                StreamEvent::Progress { step, dim, token, value } => {
                    assert!(steps.is_empty(), "{name}: progress after the step it belongs to");
                    progress.push((step, dim, token, value));
                }
                StreamEvent::Done(_) => {}
            }
        }
        assert_eq!(steps.iter().map(|s| s.0).collect::<Vec<_>>(), (0..spec.chunk_size).collect::<Vec<_>>());
        let streamed: Vec<f32> = steps.iter().flat_map(|s| s.1.clone()).collect();
        assert!(max_diff(&streamed, &want.values) <= RUNNER_TOL, "{name}: PredictStream differs from the runner");
        match &want.tokens {
            Some(tokens) => {
                // One progress message per decoded dimension, carrying its token and value.
                assert_eq!(progress.iter().map(|p| p.2).collect::<Vec<_>>(), *tokens);
                assert_eq!(progress.iter().map(|p| p.1).collect::<Vec<_>>(), (0..7).collect::<Vec<_>>());
                assert!(progress.iter().zip(&want.values).all(|(p, v)| (p.3 - v).abs() <= RUNNER_TOL));
                assert_eq!(&steps[0].2, tokens);
            }
            None => assert!(progress.is_empty(), "{name}: a chunk model sends no progress"),
        }
        server.shutdown().await.unwrap();
    }
}

/// OpenVLA with a pause after each decoded token, to see when the client hears of them.
struct Paced {
    inner: Arc<dyn Policy>,
    pause: Duration,
}

struct PacedSink<'a> {
    inner: &'a mut dyn EventSink,
    pause: Duration,
}

impl EventSink for PacedSink<'_> {
    fn emit(&mut self, event: Event) {
        let token = matches!(event, Event::Token { .. });
        self.inner.emit(event);
        if token {
            std::thread::sleep(self.pause);
        }
    }
}

impl Policy for Paced {
    fn spec(&self) -> &PolicySpec {
        self.inner.spec()
    }
    fn prepare(&self, request: &Request) -> a4a_models::Result<Prepared> {
        self.inner.prepare(request)
    }
    fn forward(&self, batch: &[&Prepared], events: &mut dyn EventSink) -> a4a_models::Result<Vec<Output>> {
        self.inner.forward(batch, &mut PacedSink { inner: events, pause: self.pause })
    }
}

#[tokio::test]
async fn predict_stream_shows_openvla_progress_before_generation_ends() {
    let pause = Duration::from_millis(60);
    let paced = Arc::new(Paced { inner: load("openvla_tiny"), pause });
    let spec = paced.spec().clone();
    let (server, client) = serve(vec![model("openvla", paced, limits(8, 0, 8))]).await;
    wait_serving(server.local_addr(), "openvla").await;
    let mut stream = client.predict_stream("openvla", observation(&spec, 0), &keyed(Some(OPENVLA_KEY))).await.unwrap();
    let (mut first_progress, mut step_at) = (None, None);
    while let Some(event) = stream.next().await.unwrap() {
        match event {
            StreamEvent::Progress { .. } if first_progress.is_none() => first_progress = Some(Instant::now()),
            StreamEvent::Step { .. } => step_at = Some(Instant::now()),
            _ => {}
        }
    }
    let (first, step) = (first_progress.expect("progress"), step_at.expect("step"));
    // Six more tokens are decoded after the first one is announced, each followed by a pause.
    assert!(step - first >= pause * 5, "the first token arrived only {:?} before the action", step - first);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn concurrent_clients_share_ragged_batches_equal_to_singles() {
    for (name, key) in [("openvla_tiny", Some(OPENVLA_KEY)), ("oft_tiny", None)] {
        let policy = load(name);
        let spec = policy.spec().clone();
        let (server, client) = serve(vec![model(name, Arc::clone(&policy), limits(8, 500, 16))]).await;
        wait_serving(server.local_addr(), name).await;
        let calls: Vec<_> = (0..TASKS.len())
            .map(|i| {
                let (client, obs) = (client.clone(), observation(&spec, i));
                tokio::spawn(async move { client.predict_with(name, obs, &keyed(key)).await.unwrap() })
            })
            .collect();
        let mut results = Vec::new();
        for c in calls {
            results.push(c.await.unwrap());
        }
        let max_batch = results.iter().map(|p| p.timing.batch_size).max().unwrap_or(0);
        assert!(max_batch > 1, "{name}: no request shared a batch");
        for (i, got) in results.iter().enumerate() {
            let want = offline(policy.as_ref(), request(&spec, i, key));
            assert_eq!(got.chunk.tokens, want.tokens.clone().unwrap_or_default(), "{name}: client {i} tokens");
            let d = max_diff(&got.chunk.values, &want.values);
            assert!(d <= BATCH_TOL, "{name}: client {i} in a batch of {} differs by {d}", got.timing.batch_size);
        }
        server.shutdown().await.unwrap();
    }
}
