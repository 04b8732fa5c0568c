//! Every bad input is refused with the right status code and a message that starts with the
//! offending field, and never reaches the model.

mod common;

use std::io::Cursor;
use std::sync::Arc;

use a4a_client::{Client, Observation, PredictOptions};
use a4a_proto::v1 as pb;
use a4a_server::api::RequestLimits;
use a4a_server::{RunningServer, ServerOptions};
use common::*;
use tonic::Code;

struct Setup {
    server: RunningServer,
    client: Client,
    action: Arc<Double>,
    affordance: Arc<Double>,
}

async fn setup_with(options: ServerOptions, fault: Fault) -> Setup {
    let mut action = Double::action();
    action.fault = fault;
    let action = Arc::new(action);
    let affordance = Arc::new(Double::affordance());
    let models = vec![model("act", action.clone(), limits(4, 0, 8)), model("aff", affordance.clone(), limits(4, 0, 8))];
    let (server, client) = serve_with(models, options).await;
    Setup { server, client, action, affordance }
}

async fn setup() -> Setup {
    setup_with(ServerOptions::default(), Fault::None).await
}

impl Setup {
    /// Asserts `code`, a message starting with `field`, and that no request reached a model.
    async fn expect(self, result: Result<impl std::fmt::Debug, a4a_client::ClientError>, code: Code, field: &str) {
        let err = result.expect_err("the request must fail");
        let a4a_client::ClientError::Status(status) = &err else { panic!("not a status: {err}") };
        assert_eq!(status.code(), code, "{}", status.message());
        assert!(status.message().starts_with(field), "message {:?} should start with {field:?}", status.message());
        assert!(self.action.batches().is_empty(), "reached the model: {:?}", self.action.batches());
        assert!(self.affordance.batches().is_empty());
        self.server.shutdown().await.unwrap();
    }

    async fn predict(&self, obs: Observation) -> Result<a4a_client::ActionChunk, a4a_client::ClientError> {
        self.client.predict("act", obs).await
    }
}

fn valid() -> Observation {
    obs("x", 1, [0.0; 3])
}

fn encoded(format: image::ImageFormat, w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
    let mut out = Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(img).write_to(&mut out, format).unwrap();
    out.into_inner()
}

#[tokio::test]
async fn unknown_camera() {
    let s = setup().await;
    let r = s.predict(valid().rgb8("top", 8, 8, front_pixels(0))).await;
    s.expect(r, Code::InvalidArgument, "observation.images[\"top\"]: unknown camera").await;
}

#[tokio::test]
async fn missing_required_camera() {
    let s = setup().await;
    let r = s.predict(Observation::new().state(vec![0.0; 3]).rgb8(WRIST, 8, 8, front_pixels(0))).await;
    s.expect(r, Code::InvalidArgument, "observation.images[\"front\"]: required camera is missing").await;
}

#[tokio::test]
async fn raw_image_byte_length() {
    let s = setup().await;
    let r = s.predict(valid().rgb8(FRONT, 8, 8, vec![0; 100])).await;
    s.expect(r, Code::InvalidArgument, "observation.images[\"front\"]: raw image has 100 bytes, expected 192").await;
}

#[tokio::test]
async fn undecodable_jpeg() {
    let s = setup().await;
    let mut jpeg = encoded(image::ImageFormat::Jpeg, 8, 8);
    jpeg.truncate(40);
    let r = s.predict(valid().jpeg(FRONT, jpeg)).await;
    s.expect(r, Code::InvalidArgument, "observation.images[\"front\"].data: undecodable JPEG").await;
}

#[tokio::test]
async fn undecodable_png() {
    let s = setup().await;
    let mut png = encoded(image::ImageFormat::Png, 8, 8);
    let n = png.len();
    png[n / 2..].fill(0);
    let r = s.predict(valid().png(FRONT, png)).await;
    s.expect(r, Code::InvalidArgument, "observation.images[\"front\"].data: undecodable PNG").await;
}

#[tokio::test]
async fn bytes_that_are_no_image_file() {
    let s = setup().await;
    let mut obs = valid().into_proto();
    obs.images.insert(FRONT.into(), pb::Image { data: b"not an image".to_vec(), encoding: 0, width: 0, height: 0 });
    let req = pb::PredictRequest { model: "act".into(), observation: Some(obs), ..Default::default() };
    let r = s.client.raw().predict(req).await.map_err(a4a_client::ClientError::from);
    s.expect(r, Code::InvalidArgument, "observation.images[\"front\"].data: neither a JPEG nor a PNG").await;
}

#[tokio::test]
async fn unknown_image_encoding() {
    let s = setup().await;
    let mut obs = valid().into_proto();
    obs.images.insert(FRONT.into(), pb::Image { data: front_pixels(0), encoding: 42, width: 8, height: 8 });
    let req = pb::PredictRequest { model: "act".into(), observation: Some(obs), ..Default::default() };
    let r = s.client.raw().predict(req).await.map_err(a4a_client::ClientError::from);
    s.expect(r, Code::InvalidArgument, "observation.images[\"front\"].encoding").await;
}

#[tokio::test]
async fn image_above_the_pixel_limit() {
    let options = ServerOptions {
        limits: RequestLimits { max_image_pixels: 32 * 32, ..Default::default() },
        ..Default::default()
    };
    let s = setup_with(options, Fault::None).await;
    let r = s.predict(valid().png(FRONT, encoded(image::ImageFormat::Png, 33, 32))).await;
    s.expect(r, Code::InvalidArgument, "observation.images[\"front\"]: 33x32 = 1056 pixels exceeds").await;
}

#[tokio::test]
async fn raw_image_above_the_pixel_limit() {
    let options = ServerOptions {
        limits: RequestLimits { max_image_pixels: 32 * 32, ..Default::default() },
        ..Default::default()
    };
    let s = setup_with(options, Fault::None).await;
    let r = s.predict(valid().rgb8(FRONT, 64, 64, vec![0; 64 * 64 * 3])).await;
    s.expect(r, Code::InvalidArgument, "observation.images[\"front\"]: 64x64 = 4096 pixels exceeds").await;
}

#[tokio::test]
async fn state_of_the_wrong_length() {
    let s = setup().await;
    let r = s.predict(valid().state(vec![0.0; 5])).await;
    s.expect(r, Code::InvalidArgument, "observation.state: 5 values, expected 3").await;
}

#[tokio::test]
async fn missing_state() {
    let s = setup().await;
    let r = s.predict(valid().state(Vec::<f32>::new())).await;
    s.expect(r, Code::InvalidArgument, "observation.state: missing").await;
}

#[tokio::test]
async fn nan_in_the_state() {
    let s = setup().await;
    let r = s.predict(valid().state(vec![0.0, f32::NAN, 1.0])).await;
    s.expect(r, Code::InvalidArgument, "observation.state[1]: NaN is not finite").await;
}

#[tokio::test]
async fn infinity_in_the_noise() {
    let s = setup().await;
    let mut values = vec![0.0; CHUNK * ACTION_DIM];
    values[3] = f32::INFINITY;
    let opts = PredictOptions { noise: Some((vec![CHUNK as u32, ACTION_DIM as u32], values)), ..Default::default() };
    let r = s.client.predict_with("act", valid(), &opts).await;
    s.expect(r, Code::InvalidArgument, "sampling.noise.values[3]").await;
}

#[tokio::test]
async fn noise_of_the_wrong_shape() {
    let s = setup().await;
    let opts = PredictOptions { noise: Some((vec![2, 2], vec![0.0; 4])), ..Default::default() };
    let r = s.client.predict_with("act", valid(), &opts).await;
    s.expect(r, Code::InvalidArgument, "sampling.noise.shape").await;
}

#[tokio::test]
async fn missing_observation() {
    let s = setup().await;
    let req = pb::PredictRequest { model: "act".into(), ..Default::default() };
    let r = s.client.raw().predict(req).await.map_err(a4a_client::ClientError::from);
    s.expect(r, Code::InvalidArgument, "observation: missing").await;
}

#[tokio::test]
async fn unknown_model() {
    let s = setup().await;
    let r = s.client.predict("nope", valid()).await;
    s.expect(r, Code::NotFound, "model: unknown model \"nope\"").await;
}

#[tokio::test]
async fn unknown_model_in_get_model() {
    let s = setup().await;
    let r = s.client.model_info("nope").await;
    s.expect(r, Code::NotFound, "model: unknown model").await;
}

fn affordance_request(model: &str, xyz: Vec<f32>) -> pb::AffordanceRequest {
    pb::AffordanceRequest {
        model: model.into(),
        observation: Some(Observation::new().rgb8(FRONT, 8, 8, front_pixels(2)).instruction("q").into_proto()),
        query: Some(pb::PointTracks { num_points: 2, frames: 2, xyz, valid: vec![] }),
        ..Default::default()
    }
}

#[tokio::test]
async fn predict_on_an_affordance_model() {
    let s = setup().await;
    let r = s.client.predict("aff", valid()).await;
    s.expect(r, Code::FailedPrecondition, "the model is a").await;
}

#[tokio::test]
async fn predict_affordance_on_an_action_model() {
    let s = setup().await;
    let r = s.client.predict_affordance_raw(affordance_request("act", vec![0.0; 12])).await;
    s.expect(r, Code::FailedPrecondition, "the model is a").await;
}

#[tokio::test]
async fn nan_in_the_query_points() {
    let s = setup().await;
    let mut xyz = vec![0.0; 12];
    xyz[7] = f32::NAN;
    let r = s.client.predict_affordance_raw(affordance_request("aff", xyz)).await;
    s.expect(r, Code::InvalidArgument, "query.xyz[7]").await;
}

#[tokio::test]
async fn query_points_of_the_wrong_count() {
    let s = setup().await;
    let r = s.client.predict_affordance_raw(affordance_request("aff", vec![0.0; 9])).await;
    s.expect(r, Code::InvalidArgument, "query.xyz: 9 values, expected 12").await;
}

#[tokio::test]
async fn rigid_fit_inlier_threshold_must_be_a_distance() {
    let s = setup().await;
    let fit = Some(pb::RigidFitOptions { robust: true, inlier_threshold: -1.0 });
    let req = pb::AffordanceRequest { fit_rigid_motion: true, fit, ..affordance_request("aff", vec![0.0; 12]) };
    let r = s.client.predict_affordance_raw(req).await;
    s.expect(r, Code::InvalidArgument, "fit.inlier_threshold").await;
}

#[tokio::test]
async fn a_panic_in_prepare_is_an_internal_error() {
    let s = setup_with(ServerOptions::default(), Fault::PanicInPrepare).await;
    let err = s.client.predict("act", obs("boom", 1, [0.0; 3])).await.unwrap_err();
    assert_eq!(err.code(), Some(Code::Internal), "{err}");
    s.client.predict("act", obs("fine", 1, [0.0; 3])).await.expect("the server still serves");
    s.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_panic_in_forward_is_an_internal_error_and_the_model_thread_survives() {
    let s = setup_with(ServerOptions::default(), Fault::PanicInForward).await;
    let err = s.client.predict("act", obs("boom", 1, [0.0; 3])).await.unwrap_err();
    assert_eq!(err.code(), Some(Code::Internal), "{err}");
    assert!(err.to_string().contains("the model panicked: forward exploded"), "{err}");
    s.client.predict("act", obs("fine", 1, [0.0; 3])).await.expect("the model thread still serves");
    s.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn predict_affordance_end_to_end() {
    let s = setup().await;
    let xyz: Vec<f32> = (0..12).map(|v| v as f32 * 0.1).collect();
    let resp = s
        .client
        .predict_affordance_raw(pb::AffordanceRequest { horizon: 2, ..affordance_request("aff", xyz) })
        .await
        .unwrap();
    let tracks = resp.tracks.unwrap();
    assert_eq!((tracks.num_points, tracks.frames), (2, 2));
    assert_eq!(tracks.xyz.len(), 2 * 2 * 3);
    assert_eq!(tracks.valid, vec![true, true]);
    assert!(resp.motions.is_empty());
    assert_eq!(resp.timing.unwrap().batch_size, 1);
    assert_eq!(s.affordance.batches().len(), 1);

    // The double moves every point by the same offset per step: a pure translation.
    let xyz: Vec<f32> = (0..12).map(|v| v as f32 * 0.1).collect();
    let req = pb::AffordanceRequest { fit_rigid_motion: true, ..affordance_request("aff", xyz) };
    let resp = s.client.predict_affordance_raw(req).await.unwrap();
    let tracks = resp.tracks.unwrap();
    assert_eq!(resp.motions.len(), tracks.frames as usize);
    for m in &resp.motions {
        assert_eq!(m.rotation.len(), 4);
        assert_eq!(m.translation.len(), 3);
        // Two points cannot fix a rotation: the fit says so rather than inventing one.
        assert!(m.degenerate, "{m:?}");
    }
    s.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn list_and_get_models_describe_the_spec() {
    let s = setup().await;
    let models = s.client.list_models().await.unwrap();
    assert_eq!(models.iter().map(|m| m.name.as_str()).collect::<Vec<_>>(), ["act", "aff"]);
    let info = s.client.model_info("act").await.unwrap();
    assert_eq!(info.stage, pb::Stage::Action as i32);
    assert_eq!(info.family, pb::Family::Pi0 as i32);
    assert_eq!(info.source, "test:act");
    assert_eq!((info.state_dim, info.action_dim, info.chunk_size), (3, 2, 4));
    assert_eq!(info.noise_shape, vec![4, 2]);
    assert_eq!(info.cameras.len(), 2);
    assert!(info.cameras[0].required && !info.cameras[1].required);
    assert_eq!(info.batching, Some(pb::BatchingInfo { max_batch: 4, max_delay_ms: 0, queue_capacity: 8 }));
    assert_eq!(info.device, "cpu");
    let aff = s.client.model_info("aff").await.unwrap();
    assert_eq!(aff.affordance.map(|a| (a.num_points, a.context_frames, a.horizon)), Some((2, 2, 3)));
    s.server.shutdown().await.unwrap();
}
