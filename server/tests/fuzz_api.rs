//! Fuzz target for the request path before the model thread: protobuf → domain conversion
//! (`api::action_request`, `api::affordance_request`), `PolicySpec::validate` and
//! `Policy::prepare` of the tiny π0 (stage two) and π0 stage-one checkpoints. Requests come
//! from strategies over every field (edge-case sizes, NaN/Inf, unknown enums, made-up camera
//! names) and from random and mutated protobuf bytes decoded with prost. Every outcome must be
//! `Ok` or a documented error: INVALID_ARGUMENT with a field path, or FAILED_PRECONDITION for a
//! request of the other stage; never a panic, never an allocation past [`MAX_ALLOC`].
//! Cases per run: `PROPTEST_CASES` (docs/fuzzing.md).

#[path = "../../models/tests/fuzzing/mod.rs"]
mod fuzzing;

use std::collections::HashMap;
use std::io::Cursor;
use std::sync::OnceLock;

use a4a_models::{LoadOptions, Policy, PolicyError};
use a4a_proto::v1 as pb;
use a4a_server::ServeError;
use a4a_server::api::{self, ModelLimits, RequestLimits};
use fuzzing::{CappedAlloc, config, fixtures, mutate};
use image::{DynamicImage, ImageFormat};
use proptest::prelude::*;
use prost::Message;
use tonic::Code;

/// Largest single allocation of one request's conversion and preparation (a 256 × 256 image
/// and the tiny model's buffers are a few MB).
const MAX_ALLOC: usize = 64 << 20;

/// Where proptest records failing cases (committed; replayed first).
const REGRESSIONS: &str = "proptest-regressions/fuzz_api.txt";

#[global_allocator]
static ALLOC: CappedAlloc = CappedAlloc { max: MAX_ALLOC };

/// Field paths an INVALID_ARGUMENT may start with: the request's own fields.
const FIELD_ROOTS: &[&str] = &["observation", "sampling", "query", "horizon", "unnorm_key"];

// Written with `..` so that limits added later keep their defaults here.
#[allow(clippy::needless_update)]
fn limits() -> RequestLimits {
    RequestLimits { max_image_pixels: 256 * 256, ..RequestLimits::default() }
}

fn policy(dir: &str) -> &'static dyn Policy {
    static PI0: OnceLock<Box<dyn Policy>> = OnceLock::new();
    static STAGE_ONE: OnceLock<Box<dyn Policy>> = OnceLock::new();
    let cell = if dir.contains("stage1") { &STAGE_ONE } else { &PI0 };
    cell.get_or_init(|| a4a_models::load(&fixtures().join(dir), &LoadOptions::default()).expect("fixture loads"))
        .as_ref()
}

fn pi0() -> &'static dyn Policy {
    policy("pi0/pi0_tiny")
}

fn stage_one() -> &'static dyn Policy {
    policy("affordance/pi0_stage1")
}

/// Checks one outcome of conversion, validation and preparation.
fn check(outcome: Result<(), ServeError>) {
    let Err(e) = outcome else { return };
    match (&e, e.code()) {
        (ServeError::Policy(PolicyError::InvalidInput { field, .. }), Code::InvalidArgument) => {
            assert!(FIELD_ROOTS.iter().any(|r| field.starts_with(r)), "field path {field:?} of: {e}");
            assert!(e.to_string().starts_with(field.as_str()), "message does not start with the field: {e}");
        }
        (ServeError::Policy(PolicyError::WrongStage { .. }), Code::FailedPrecondition) => {}
        _ => panic!("undocumented error ({:?}): {e}", e.code()),
    }
}

fn run_action(policy: &dyn Policy, req: pb::PredictRequest) {
    check((|| {
        let req = api::action_request(req, policy.spec(), &ModelLimits::new(policy, &limits()))?;
        policy.spec().validate(&req)?;
        policy.prepare(&req)?;
        Ok(())
    })());
}

fn run_affordance(policy: &dyn Policy, req: pb::AffordanceRequest) {
    check((|| {
        let req = api::affordance_request(req, policy.spec(), &ModelLimits::new(policy, &limits()))?;
        policy.spec().validate(&req)?;
        policy.prepare(&req)?;
        Ok(())
    })());
}

// ---------------------------------------------------------------- strategies

fn float() -> impl Strategy<Value = f32> {
    prop_oneof![
        4 => -2.0f32..2.0,
        1 => prop::sample::select(&[0.0f32, -0.0, f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 3e38, -3e38, f32::MIN_POSITIVE, 1e-45][..]),
    ]
}

fn floats(max: usize) -> impl Strategy<Value = Vec<f32>> {
    prop::collection::vec(float(), 0..max)
}

fn size() -> impl Strategy<Value = u32> {
    prop_oneof![4 => 0u32..40, 1 => prop::sample::select(&[224u32, 256, 257, 65_535, 1 << 31, u32::MAX][..])]
}

fn encoded(format: ImageFormat, w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 3) as u8, (y * 5) as u8, 90]));
    let mut out = Cursor::new(Vec::new());
    DynamicImage::ImageRgb8(img).write_to(&mut out, format).expect("encodable");
    out.into_inner()
}

fn pb_image() -> impl Strategy<Value = pb::Image> {
    let raw = (1u32..24, 1u32..24, -1i64..=1).prop_map(|(w, h, off)| {
        let len = ((w * h * 3) as i64 + off).max(0) as usize;
        pb::Image { data: vec![128; len], encoding: pb::ImageEncoding::Rgb8 as i32, width: w, height: h }
    });
    let file =
        (prop::sample::select(&[ImageFormat::Png, ImageFormat::Jpeg][..]), 1u32..24, 1u32..24, 0i32..5, size(), size())
            .prop_map(|(f, w, h, enc, dw, dh)| {
                let (dw, dh) = if enc % 2 == 0 { (0, 0) } else { (dw, dh) };
                pb::Image { data: encoded(f, w, h), encoding: enc, width: dw, height: dh }
            });
    let junk = (prop::collection::vec(any::<u8>(), 0..64), -2i32..6, size(), size())
        .prop_map(|(data, encoding, width, height)| pb::Image { data, encoding, width, height });
    prop_oneof![2 => raw, 2 => file, 1 => junk]
}

fn camera_name() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => prop::sample::select(&["observation.images.image", "observation.images.wrist_image", "image", "wrist_image"][..]).prop_map(str::to_string),
        1 => "[a-z_.\"\\[\\]]{0,16}",
    ]
}

fn images() -> impl Strategy<Value = HashMap<String, pb::Image>> {
    prop::collection::hash_map(camera_name(), pb_image(), 0..3)
}

fn instruction() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => "[a-z ]{0,40}",
        1 => any::<String>(),
        1 => (1usize..4096).prop_map(|n| "pick ".repeat(n)),
    ]
}

fn observation() -> impl Strategy<Value = Option<pb::Observation>> {
    let frame = (images(), floats(12)).prop_map(|(images, state)| pb::Frame { images, state });
    let obs = (
        images(),
        prop_oneof![3 => prop::collection::vec(-1.0f32..1.0, 8), 1 => floats(12)],
        instruction(),
        prop::collection::vec(frame, 0..2),
    )
        .prop_map(|(images, state, instruction, history)| pb::Observation { images, state, instruction, history });
    prop_oneof![9 => obs.prop_map(Some), 1 => Just(None)]
}

fn sampling() -> impl Strategy<Value = Option<pb::Sampling>> {
    let shape =
        prop::collection::vec(prop_oneof![3 => prop::sample::select(&[0u32, 1, 32, 50][..]), 1 => size()], 0..4);
    let noise = prop_oneof![
        2 => Just(None),
        2 => (shape, floats(64)).prop_map(|(shape, values)| Some(pb::Tensor { shape, values })),
        1 => prop::collection::vec(-1.0f32..1.0, 50 * 32).prop_map(|values| Some(pb::Tensor { shape: vec![50, 32], values })),
    ];
    let s = (any::<Option<u64>>(), noise, prop_oneof![3 => 0u32..12, 1 => size()])
        .prop_map(|(seed, noise, num_steps)| pb::Sampling { seed, noise, num_steps });
    prop_oneof![1 => Just(None), 2 => s.prop_map(Some)]
}

fn predict_request() -> impl Strategy<Value = pb::PredictRequest> {
    (observation(), sampling(), prop_oneof![3 => Just(String::new()), 1 => "[a-z_]{0,8}"]).prop_map(
        |(observation, sampling, unnorm_key)| pb::PredictRequest {
            model: "pi0_tiny".into(),
            observation,
            sampling,
            unnorm_key,
        },
    )
}

fn count() -> impl Strategy<Value = u32> {
    prop_oneof![3 => 0u32..10, 1 => prop::sample::select(&[1u32 << 16, 1 << 31, u32::MAX][..])]
}

fn affordance_request() -> impl Strategy<Value = pb::AffordanceRequest> {
    // The stage-one fixture takes N = 8 points over C = 2 frames and predicts H = 4 steps.
    let query = (count(), count(), any::<bool>(), 0usize..3).prop_flat_map(|(n, c, consistent, valid)| {
        let xyz_len =
            if consistent { (n as usize).saturating_mul(c as usize).saturating_mul(3).min(1 << 12) } else { 7 };
        let valid_len = match valid {
            0 => 0,
            1 => (n as usize).min(1 << 12),
            _ => 3,
        };
        (prop::collection::vec(float(), xyz_len), prop::collection::vec(any::<bool>(), valid_len))
            .prop_map(move |(xyz, valid)| pb::PointTracks { num_points: n, frames: c, xyz, valid })
    });
    (observation(), prop_oneof![9 => query.prop_map(Some), 1 => Just(None)], count(), sampling()).prop_map(
        |(observation, query, horizon, sampling)| pb::AffordanceRequest {
            model: "pi0_stage1".into(),
            observation,
            query,
            horizon,
            fit_rigid_motion: false,
            fit: None,
            sampling,
        },
    )
}

/// A request that passes validation, so that mutations of its bytes reach `prepare` often.
fn valid_predict() -> pb::PredictRequest {
    let image = pb::Image { data: encoded(ImageFormat::Png, 16, 12), encoding: 0, width: 0, height: 0 };
    pb::PredictRequest {
        model: "pi0_tiny".into(),
        observation: Some(pb::Observation {
            images: HashMap::from([("image".to_string(), image)]),
            state: vec![0.1; 8],
            instruction: "pick up the cup".into(),
            history: vec![],
        }),
        sampling: Some(pb::Sampling { seed: Some(7), noise: None, num_steps: 3 }),
        unnorm_key: String::new(),
    }
}

proptest! {
    #![proptest_config(config(fuzzing::DEFAULT_CASES, REGRESSIONS))]

    #[test]
    fn predict_requests(req in predict_request(), other_stage in any::<bool>()) {
        run_action(if other_stage { stage_one() } else { pi0() }, req);
    }

    #[test]
    fn affordance_requests(req in affordance_request(), other_stage in any::<bool>()) {
        run_affordance(if other_stage { pi0() } else { stage_one() }, req);
    }

    #[test]
    fn protobuf_bytes(
        edits in fuzzing::mutations(),
        random in prop::collection::vec(any::<u8>(), 0..256),
        from_valid in any::<bool>(),
        affordance in any::<bool>(),
    ) {
        let bytes = if from_valid {
            let mut b = valid_predict().encode_to_vec();
            mutate(&mut b, &edits);
            b
        } else {
            random
        };
        // A message prost refuses is the transport's answer (tonic's codec), not ours.
        if affordance {
            if let Ok(req) = pb::AffordanceRequest::decode(&bytes[..]) {
                run_affordance(stage_one(), req);
            }
        } else if let Ok(req) = pb::PredictRequest::decode(&bytes[..]) {
            run_action(pi0(), req);
        }
    }
}

/// `query.num_points = 2^32 − 1` without `valid`: the default mask must not be built for a
/// count the model does not take (it was 4 GiB, allocated before validation).
#[test]
fn huge_point_count_without_mask_is_refused_cheaply() {
    let req = pb::AffordanceRequest {
        model: "pi0_stage1".into(),
        observation: valid_predict().observation,
        query: Some(pb::PointTracks { num_points: u32::MAX, frames: 2, xyz: vec![0.0; 48], valid: vec![] }),
        ..Default::default()
    };
    let spec = stage_one().spec();
    let err = api::affordance_request(req, spec, &ModelLimits::new(stage_one(), &limits()))
        .and_then(|r| Ok(spec.validate(&r)?))
        .unwrap_err();
    assert!(err.to_string().starts_with("query.num_points"), "{err}");
}

/// The request every byte-mutation case starts from is itself accepted.
#[test]
fn the_valid_request_is_valid() {
    let req = api::action_request(valid_predict(), pi0().spec(), &ModelLimits::new(pi0(), &limits())).unwrap();
    pi0().spec().validate(&req).unwrap();
    pi0().prepare(&req).unwrap();
}
