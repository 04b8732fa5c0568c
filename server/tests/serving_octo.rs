//! Octo served end to end on 127.0.0.1:0 (the tiny checkpoint of fixtures/octo): GetModel
//! reports the diffusion steps, the noise shape and the history window; a per-request
//! `num_steps` and the history frames reach the model and give exactly what the policy gives
//! in process; a noise tensor shaped for another step count is refused with its field path.

mod common;

use std::path::Path;
use std::sync::Arc;

use a4a_client::{Observation, PredictOptions};
use a4a_models::policies::octo;
use a4a_models::{Frame, Image, Instruction, LoadOptions, Output, Pixels, Policy, Request};
use common::*;
use tonic::Code;

const MODEL: &str = "octo";
const SEED: u64 = 5;

fn pixels(side: usize, seed: u8) -> Vec<u8> {
    (0..side * side * 3).map(|i| (i as u8).wrapping_mul(29).wrapping_add(seed)).collect()
}

fn load() -> octo::OctoPolicy {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/octo/octo_tiny");
    let opts = LoadOptions { unnorm_key: Some("bridge_dataset".into()), ..Default::default() };
    octo::load(&dir, &opts).expect("the tiny Octo checkpoint loads")
}

fn observation() -> Observation {
    let earlier = Observation::new().rgb8("primary", 64, 64, pixels(64, 9)).rgb8("wrist", 32, 32, pixels(32, 8));
    Observation::new()
        .rgb8("primary", 64, 64, pixels(64, 1))
        .rgb8("wrist", 32, 32, pixels(32, 2))
        .instruction("pick up the fork")
        .history_frame(earlier)
}

/// The same request in domain types, run in process.
fn in_process(policy: &octo::OctoPolicy, num_steps: Option<usize>) -> Vec<f32> {
    let img = |side: usize, seed: u8| Image { height: side, width: side, pixels: Pixels::Rgb8(pixels(side, seed)) };
    let mut r = Request::default();
    r.observation.images = vec![("primary".into(), img(64, 1)), ("wrist".into(), img(32, 2))];
    r.observation.instruction = Instruction::Text("pick up the fork".into());
    r.observation.history =
        vec![Frame { images: vec![("primary".into(), img(64, 9)), ("wrist".into(), img(32, 8))], state: None }];
    r.sampling.seed = Some(SEED);
    r.sampling.num_steps = num_steps;
    let prepared = policy.prepare(&r).expect("prepares");
    let out = candle_core::Device::Cpu
        .with_context(|| policy.forward(&[&prepared], &mut a4a_models::NoEvents))
        .expect("runs");
    match &out[0] {
        Output::Actions(a) => a.values.clone(),
        Output::Tracks(_) => panic!("not actions"),
    }
}

#[tokio::test]
async fn octo_reports_its_sampler_and_window_and_honours_num_steps() {
    let (server, client) = serve(vec![model(MODEL, Arc::new(load()), limits(4, 0, 8))]).await;
    wait_serving(server.local_addr(), MODEL).await;
    let info = client.model_info(MODEL).await.unwrap();
    assert_eq!((info.num_steps, info.history_frames, info.chunk_size, info.action_dim), (20, 1, 4, 7));
    assert_eq!(info.noise_shape, [21, 4, 7]);
    assert_eq!(info.default_unnorm_key, "bridge_dataset");
    let cameras: Vec<&str> = info.cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(cameras, ["primary", "wrist", "goal_primary", "goal_wrist"]);

    let local = load();
    let default = client.predict_with(MODEL, observation(), &PredictOptions::seeded(SEED)).await.unwrap();
    assert_eq!((default.chunk.steps, default.chunk.dim), (4, 7));
    assert_eq!(default.chunk.values, in_process(&local, None));

    let ten = PredictOptions { seed: Some(SEED), num_steps: Some(10), ..Default::default() };
    let got = client.predict_with(MODEL, observation(), &ten).await.unwrap();
    assert_eq!(got.chunk.values, in_process(&local, Some(10)), "num_steps reaches the sampler");
    assert_ne!(got.chunk.values, default.chunk.values);

    let no_history = Observation::new()
        .rgb8("primary", 64, 64, pixels(64, 1))
        .rgb8("wrist", 32, 32, pixels(32, 2))
        .instruction("pick up the fork");
    let alone = client.predict_with(MODEL, no_history, &PredictOptions::seeded(SEED)).await.unwrap();
    assert_ne!(alone.chunk.values, default.chunk.values, "the history frame is used");

    let wrong =
        PredictOptions { num_steps: Some(10), noise: Some((vec![21, 4, 7], vec![0.0; 21 * 28])), ..Default::default() };
    let err = client.predict_with(MODEL, observation(), &wrong).await.unwrap_err();
    assert_eq!(err.code(), Some(Code::InvalidArgument));
    assert!(err.to_string().contains("sampling.noise.shape"), "{err}");
    server.shutdown().await.unwrap();
}
