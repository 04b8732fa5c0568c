//! Every cost a request can cause is bounded before it is paid: each test sends, over gRPC,
//! the request a hostile client sent to take the server down (or stall it), and expects a
//! precise refusal, with the server still serving afterwards.

mod common;

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use a4a_client::{ClientError, Observation, PredictOptions};
use a4a_models::{LoadOptions, Policy};
use a4a_proto::v1 as pb;
use a4a_server::api::RequestLimits;
use a4a_server::{RunningServer, ServerOptions};
use common::*;
use tonic::Code;

fn fixture(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures").join(path)
}

fn load(path: &str) -> Arc<dyn Policy> {
    Arc::from(a4a_models::load(&fixture(path), &LoadOptions::default()).expect("tiny checkpoint loads"))
}

fn status<T: std::fmt::Debug>(r: Result<T, ClientError>) -> tonic::Status {
    match r.expect_err("the request must fail") {
        ClientError::Status(s) => s,
        other => panic!("not a status: {other}"),
    }
}

fn raw_status<T: std::fmt::Debug>(r: Result<T, tonic::Status>) -> tonic::Status {
    r.expect_err("the request must fail")
}

/// Asserts the code and that the message starts with `prefix`.
fn expect(s: &tonic::Status, code: Code, prefix: &str) {
    assert_eq!(s.code(), code, "{}", s.message());
    assert!(s.message().starts_with(prefix), "message {:?} should start with {prefix:?}", s.message());
}

fn png(w: u32, h: u32, value: u8) -> Vec<u8> {
    use image::ImageEncoder;
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let pixels = vec![value; (w * h * 3) as usize];
    let mut out = Cursor::new(Vec::new());
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::NoFilter)
        .write_image(&pixels, w, h, image::ExtendedColorType::Rgb8)
        .expect("encodes");
    out.into_inner()
}

/// A PNG whose header is valid and whose pixel data is not.
fn corrupt_png() -> Vec<u8> {
    let mut data = png(SIDE as u32, SIDE as u32, 9);
    let n = data.len();
    data[n / 2..n - 12].fill(0xAB);
    data
}

async fn double_server(options: ServerOptions) -> (RunningServer, a4a_client::Client, Arc<Double>, Arc<Double>) {
    let action = Arc::new(Double::action());
    let affordance = Arc::new(Double::affordance());
    let models = vec![model("act", action.clone(), limits(4, 0, 8)), model("aff", affordance.clone(), limits(4, 0, 8))];
    let (server, client) = serve_with(models, options).await;
    (server, client, action, affordance)
}

async fn still_serves(client: &a4a_client::Client) {
    client.predict("act", obs("after", 1, [0.0; 3])).await.expect("the server still serves");
}

#[tokio::test]
async fn a_megabyte_instruction_to_openvla_models_is_refused_before_tokenising() {
    let (server, client) = serve(vec![
        model("openvla", load("openvla/openvla_tiny"), limits(4, 0, 8)),
        model("oft", load("openvla/oft_tiny"), limits(4, 0, 8)),
        model("openvla_stage1", load("affordance/openvla_stage1"), limits(4, 0, 8)),
    ])
    .await;
    let huge = "pick up the bowl ".repeat((1 << 20) / 17 + 1);
    for name in ["openvla", "oft"] {
        let info = client.raw().get_model(pb::GetModelRequest { name: name.into() }).await.unwrap().into_inner();
        let mut obs = Observation::new().instruction(huge.clone());
        for cam in &info.cameras {
            obs = obs.rgb8(cam.name.clone(), cam.width, cam.height, vec![7; (cam.width * cam.height * 3) as usize]);
        }
        if info.state_dim > 0 {
            obs = obs.state(vec![0.0; info.state_dim as usize]);
        }
        let s = status(client.predict(name, obs).await);
        expect(&s, Code::InvalidArgument, "observation.instruction: ");
        assert!(s.message().contains("limit of 8192 bytes"), "{}", s.message());
    }
    let info = client.raw().get_model(pb::GetModelRequest { name: "openvla_stage1".into() }).await.unwrap();
    let info = info.into_inner();
    let aff = info.affordance.expect("stage one");
    let mut obs = Observation::new().instruction(huge);
    for cam in &info.cameras {
        obs = obs.rgb8(cam.name.clone(), cam.width, cam.height, vec![7; (cam.width * cam.height * 3) as usize]);
    }
    let n = (aff.num_points * aff.context_frames * 3) as usize;
    let req = pb::AffordanceRequest {
        model: "openvla_stage1".into(),
        observation: Some(obs.into_proto()),
        query: Some(pb::PointTracks {
            num_points: aff.num_points,
            frames: aff.context_frames,
            xyz: vec![0.1; n],
            valid: vec![],
        }),
        ..Default::default()
    };
    let s = raw_status(client.raw().predict_affordance(req).await);
    expect(&s, Code::InvalidArgument, "observation.instruction: ");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn prompts_beyond_llm_max_length_are_refused_and_the_server_stays_up() {
    // With the byte limit raised, the model's own token bound (llm_max_length = 2048) holds.
    let limits_ = RequestLimits { max_instruction_bytes: 64 << 10, ..Default::default() };
    let options = ServerOptions { limits: limits_, ..Default::default() };
    let (server, client) =
        serve_with(vec![model("openvla", load("openvla/openvla_tiny"), limits(4, 0, 8))], options).await;
    let side = 224u32;
    let image = vec![7u8; (side * side * 3) as usize];
    let bridge = PredictOptions { unnorm_key: Some("bridge_tiny".into()), ..Default::default() };
    let long = Observation::new().instruction("a ".repeat(16_000)).rgb8("image", side, side, image.clone());
    let s = status(client.predict_with("openvla", long, &bridge).await);
    expect(&s, Code::InvalidArgument, "observation.instruction: ");
    assert!(s.message().contains("exceeds the model's limit of 2048"), "{}", s.message());
    let ok = Observation::new().instruction("close the drawer").rgb8("image", side, side, image);
    client.predict_with("openvla", ok, &bridge).await.expect("a normal prompt is served");
    let info = client.raw().get_model(pb::GetModelRequest { name: "openvla".into() }).await.unwrap().into_inner();
    let limits = info.limits.expect("limits reported");
    assert_eq!((limits.max_prompt_tokens, limits.prompt_truncated), (2048, false));
    assert_eq!(limits.max_instruction_bytes, 64 << 10);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_sixteen_megabyte_pi0_instruction_is_refused_before_tokenising() {
    let (server, client) = serve(vec![model("pi0", load("pi0/pi0_tiny"), limits(4, 0, 8))]).await;
    let info = client.raw().get_model(pb::GetModelRequest { name: "pi0".into() }).await.unwrap().into_inner();
    let cam = &info.cameras[0];
    let obs = || {
        Observation::new()
            .rgb8(cam.name.clone(), cam.width, cam.height, vec![3; (cam.width * cam.height * 3) as usize])
            .state(vec![0.0; info.state_dim as usize])
    };
    let s = status(client.predict("pi0", obs().instruction("x".repeat(16 << 20))).await);
    expect(&s, Code::InvalidArgument, "observation.instruction: ");
    client.predict("pi0", obs().instruction("pick up the cube")).await.expect("served");
    let limits = info.limits.expect("limits reported");
    assert_eq!((limits.max_prompt_tokens, limits.prompt_truncated), (48, true));
    assert_eq!(limits.max_num_steps, 40, "4 × the configured 10 steps");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn points_of_u32_max_without_valid_are_refused_before_any_allocation() {
    let (server, client, _, affordance) = double_server(ServerOptions::default()).await;
    let query = |num_points: u32, frames: u32| pb::AffordanceRequest {
        model: "aff".into(),
        observation: Some(Observation::new().rgb8(FRONT, SIDE as u32, SIDE as u32, front_pixels(1)).into_proto()),
        query: Some(pb::PointTracks { num_points, frames, xyz: vec![], valid: vec![] }),
        ..Default::default()
    };
    let s = raw_status(client.raw().predict_affordance(query(u32::MAX, 2)).await);
    expect(&s, Code::InvalidArgument, "query.num_points: 4294967295, the model takes 2");
    let s = raw_status(client.raw().predict_affordance(query(2, u32::MAX)).await);
    expect(&s, Code::InvalidArgument, "query.frames: ");
    assert!(affordance.batches().is_empty());
    still_serves(&client).await;
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn points_of_3e38_are_invalid_not_internal() {
    let (server, client, _, affordance) = double_server(ServerOptions::default()).await;
    let mut xyz = vec![0.5; 2 * 2 * 3];
    xyz[4] = 3e38;
    let req = pb::AffordanceRequest {
        model: "aff".into(),
        observation: Some(Observation::new().rgb8(FRONT, SIDE as u32, SIDE as u32, front_pixels(1)).into_proto()),
        query: Some(pb::PointTracks { num_points: 2, frames: 2, xyz, valid: vec![] }),
        ..Default::default()
    };
    let s = raw_status(client.raw().predict_affordance(req).await);
    expect(&s, Code::InvalidArgument, "query.xyz[4]: ");
    assert!(affordance.batches().is_empty());
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn sixty_four_big_pngs_under_made_up_cameras_are_refused_before_decoding() {
    let (server, client, action, _) = double_server(ServerOptions::default()).await;
    let big = png(4096, 4096, 0);
    let mut obs = obs("x", 1, [0.0; 3]);
    for i in 0..64 {
        obs = obs.png(format!("cam{i:02}"), big.clone());
    }
    let s = status(client.predict("act", obs).await);
    expect(&s, Code::InvalidArgument, "observation.images: 65 images (history included) exceeds");
    // Within the image count, a made-up camera is refused before a broken image is decoded.
    let obs = Observation::new().state(vec![0.0; 3]).png(FRONT, corrupt_png()).png("zzz", big.clone());
    let s = status(client.predict("act", obs).await);
    expect(&s, Code::InvalidArgument, "observation.images[\"zzz\"]: unknown camera");
    assert!(action.batches().is_empty());
    still_serves(&client).await;
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn the_summed_pixels_of_a_request_are_bounded_from_the_headers() {
    let limits_ = RequestLimits { max_request_pixels: SIDE as u64 * SIDE as u64 + 10, ..Default::default() };
    let (server, client, action, _) = double_server(ServerOptions { limits: limits_, ..Default::default() }).await;
    // The second image is what crosses the limit; its data is broken, so a decode would say so.
    let obs =
        Observation::new().state(vec![0.0; 3]).png(FRONT, png(SIDE as u32, SIDE as u32, 1)).png(WRIST, corrupt_png());
    let s = status(client.predict("act", obs).await);
    expect(&s, Code::InvalidArgument, "observation.images[\"wrist\"]: the request's images add up to more than");
    assert!(s.message().contains(&format!("{} pixels per request", SIDE * SIDE + 10)), "{}", s.message());
    assert!(action.batches().is_empty());
    still_serves(&client).await;
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn decoded_pixels_per_model_and_second_are_bounded_before_decoding() {
    // A bucket of one request's pixels per second: the first frame passes, the second (sent at
    // once, with broken pixel data that a decode would report) is refused from its header, and
    // another model's budget is its own.
    let area = SIDE as u64 * SIDE as u64;
    let limits_ = RequestLimits { max_request_pixels: area, max_pixels_per_second: area, ..Default::default() };
    let (server, client, action, _) = double_server(ServerOptions { limits: limits_, ..Default::default() }).await;
    client.predict("act", obs("first", 1, [0.0; 3])).await.expect("within the budget");
    let flood = Observation::new().state(vec![0.0; 3]).png(FRONT, corrupt_png());
    let s = status(client.predict("act", flood).await);
    expect(&s, Code::ResourceExhausted, "observation.images[\"front\"]: model \"act\" decodes at most");
    assert!(s.message().contains("retry in"), "{}", s.message());
    assert_eq!(action.batches(), vec![vec!["first".to_string()]]);
    let info = client.raw().get_model(pb::GetModelRequest { name: "act".into() }).await.unwrap().into_inner();
    assert_eq!(info.limits.expect("limits").max_pixels_per_second, area);
    // The bucket refills at its rate: a second later the model admits a frame again.
    tokio::time::sleep(std::time::Duration::from_millis(1100)).await;
    client.predict("act", obs("later", 1, [0.0; 3])).await.expect("refilled");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn history_beyond_the_model_window_is_refused_before_decoding() {
    let (server, client, action, _) = double_server(ServerOptions::default()).await;
    let mut obs = obs("x", 1, [0.0; 3]);
    for _ in 0..100 {
        obs = obs.history_frame(Observation::new().png(FRONT, corrupt_png()));
    }
    let s = status(client.predict("act", obs).await);
    expect(&s, Code::InvalidArgument, "observation.history: 100 frames, the model uses at most 0");
    assert!(action.batches().is_empty());
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn num_steps_are_bounded_per_model_and_configurable() {
    let (server, client, action, _) = double_server(ServerOptions::default()).await;
    let s = status(client.predict_with("act", obs("x", 1, [0.0; 3]), &steps(1000)).await);
    expect(&s, Code::InvalidArgument, "sampling.num_steps: 1000 exceeds the server's limit of 40");
    client.predict_with("act", obs("ok", 1, [0.0; 3]), &steps(40)).await.expect("within the bound");
    assert_eq!(action.batches(), vec![vec!["ok".to_string()]]);
    server.shutdown().await.unwrap();

    let limits_ = RequestLimits { max_num_steps: Some(5), ..Default::default() };
    let (server, client, _, _) = double_server(ServerOptions { limits: limits_, ..Default::default() }).await;
    let s = status(client.predict_with("act", obs("x", 1, [0.0; 3]), &steps(6)).await);
    expect(&s, Code::InvalidArgument, "sampling.num_steps: 6 exceeds the server's limit of 5");
    let info = client.raw().get_model(pb::GetModelRequest { name: "act".into() }).await.unwrap().into_inner();
    assert_eq!(info.limits.expect("limits").max_num_steps, 5);
    server.shutdown().await.unwrap();
}

fn steps(n: u32) -> PredictOptions {
    PredictOptions { num_steps: Some(n), ..Default::default() }
}

#[tokio::test]
async fn get_and_list_models_report_every_limit() {
    let (server, client, _, _) = double_server(ServerOptions::default()).await;
    let info = client.raw().get_model(pb::GetModelRequest { name: "aff".into() }).await.unwrap().into_inner();
    let d = RequestLimits::default();
    let expected = pb::RequestLimitsInfo {
        max_message_bytes: d.max_message_bytes as u64,
        max_image_pixels: d.max_image_pixels,
        max_request_pixels: d.max_request_pixels,
        max_pixels_per_second: d.max_pixels_per_second,
        max_images: d.max_images as u32,
        max_history_frames: 0,
        max_instruction_bytes: d.max_instruction_bytes as u64,
        max_prompt_tokens: 0,
        prompt_truncated: false,
        max_num_steps: 40,
        max_points: 2,
    };
    assert_eq!(info.limits, Some(expected));
    let list = client.raw().list_models(pb::ListModelsRequest {}).await.unwrap().into_inner();
    assert!(list.models.iter().all(|m| m.limits.is_some()));
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_100_kb_model_name_is_not_found_with_a_short_message() {
    let (server, client, _, _) = double_server(ServerOptions::default()).await;
    let name = "m".repeat(100 << 10);
    let s = raw_status(client.raw().get_model(pb::GetModelRequest { name: name.clone() }).await);
    expect(&s, Code::NotFound, "model: unknown model");
    assert!(s.message().len() < 300, "{} bytes echoed", s.message().len());
    let s = status(client.predict(&name, obs("x", 1, [0.0; 3])).await);
    assert_eq!(s.code(), Code::NotFound);
    let s =
        status(client.predict("act", obs("x", 1, [0.0; 3]).rgb8("c".repeat(100 << 10), 8, 8, front_pixels(0))).await);
    expect(&s, Code::InvalidArgument, &format!("observation.images[\"{}…\"]: unknown camera", "c".repeat(64)));
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn over_size_messages_are_out_of_range_as_documented() {
    let limits_ = RequestLimits { max_message_bytes: 4096, ..Default::default() };
    let (server, client, action, _) = double_server(ServerOptions { limits: limits_, ..Default::default() }).await;
    let s = status(client.predict("act", obs(&"x".repeat(8192), 1, [0.0; 3])).await);
    assert_eq!(s.code(), Code::OutOfRange, "{}", s.message());
    assert!(action.batches().is_empty());
    still_serves(&client).await;
    server.shutdown().await.unwrap();
}

/// Sends bytes as they are, for requests that are not valid protobuf.
#[derive(Default)]
struct RawCodec;

struct RawEncoder;
struct RawDecoder;

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawEncoder;
    type Decoder = RawDecoder;
    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }
    fn decoder(&mut self) -> RawDecoder {
        RawDecoder
    }
}

impl tonic::codec::Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(&mut self, item: Vec<u8>, buf: &mut tonic::codec::EncodeBuf<'_>) -> Result<(), tonic::Status> {
        prost::bytes::BufMut::put_slice(buf, &item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawDecoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn decode(&mut self, buf: &mut tonic::codec::DecodeBuf<'_>) -> Result<Option<Vec<u8>>, tonic::Status> {
        use prost::bytes::Buf;
        let mut out = vec![0; buf.remaining()];
        buf.copy_to_slice(&mut out);
        Ok(Some(out))
    }
}

#[tokio::test]
async fn malformed_protobuf_and_invalid_utf8_are_invalid_argument() {
    let (server, client, action, _) = double_server(ServerOptions::default()).await;
    let mut grpc = tonic::client::Grpc::new(channel(server.local_addr()).await);
    // Field 1 (the model name) as two bytes that are not UTF-8; then a truncated varint.
    for (rpc, body) in [
        ("GetModel", vec![0x0a, 0x02, 0xff, 0xfe]),
        ("Predict", vec![0x0a, 0x02, 0xc3, 0x28]),
        ("Predict", vec![0x12, 0xff, 0xff, 0xff]),
    ] {
        grpc.ready().await.unwrap();
        let path: tonic::codegen::http::uri::PathAndQuery = format!("/a4a.v1.PolicyService/{rpc}").parse().unwrap();
        let r = grpc.unary(tonic::Request::new(body), path, RawCodec).await;
        let s = raw_status(r);
        assert_eq!(s.code(), Code::InvalidArgument, "{rpc}: {}", s.message());
        assert!(s.message().starts_with("malformed protobuf message"), "{}", s.message());
    }
    assert!(action.batches().is_empty());
    still_serves(&client).await;
    server.shutdown().await.unwrap();
}

/// A copy of a tiny checkpoint with `edit` applied to its config.json.
fn edited_copy(src: &str, tag: &str, edit: impl Fn(&mut serde_json::Value)) -> PathBuf {
    let from = fixture(src);
    let dir = std::env::temp_dir().join(format!("a4a-bounds-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for entry in std::fs::read_dir(&from).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dir.join(entry.file_name())).unwrap();
    }
    let path = dir.join("config.json");
    let mut cfg: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut cfg);
    std::fs::write(&path, serde_json::to_string_pretty(&cfg).unwrap()).unwrap();
    dir
}

#[test]
fn config_values_that_would_serve_noise_or_never_warm_up_are_refused_at_load() {
    for (tag, key, value) in [
        ("steps0", "num_inference_steps", serde_json::json!(0)),
        ("steps1e9", "num_inference_steps", serde_json::json!(1_000_000_000u64)),
        ("chunk", "chunk_size", serde_json::json!(200_000)),
    ] {
        let dir = edited_copy("pi0/pi0_tiny", tag, |cfg| cfg[key] = value.clone());
        let err = match a4a_models::load(&dir, &LoadOptions::default()) {
            Ok(_) => panic!("{key} = {value} loaded"),
            Err(e) => e.to_string(),
        };
        assert!(err.contains("config.json") && err.contains(key), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }
    let dir = edited_copy("openvla/openvla_tiny", "llm", |cfg| cfg["llm_max_length"] = serde_json::json!(0));
    let err = a4a_models::load(&dir, &LoadOptions::default()).err().expect("refused").to_string();
    assert!(err.contains("config.json") && err.contains("llm_max_length"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
