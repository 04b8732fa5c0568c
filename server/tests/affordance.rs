//! `PredictAffordance` through the API: rigid-motion fitting on predictions that are known
//! rigid motions, a real stage-one checkpoint matching its reference tracks over gRPC, `GetModel`
//! and the stage errors.

mod common;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use a4a_client::{AffordanceOptions, Observation, PointQuery};
use a4a_models::geometry;
use a4a_models::{
    AffordanceSpec, BatchKey, CameraSpec, EventSink, Family, Output, PointTracks, Policy, PolicySpec, Prepared,
    Request, Stage,
};
use a4a_proto::v1 as pb;
use common::{limits, model, serve};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use tonic::Code;

const N: usize = 12;
const C: usize = 2;
const H: usize = 4;
const CAMERA: &str = "front";
const SIDE: usize = 4;
/// Point 0 is an outlier of every predicted step; point 1 is invalid.
const OUTLIER: usize = 0;
const INVALID: usize = 1;

/// The per-step motion the double predicts.
fn step_motion(h: usize) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.01 * (h + 1) as f64, -0.005, 0.002),
        UnitQuaternion::from_euler_angles(0.02, -0.01 * h as f64, 0.03),
    )
}

/// A stage-one model whose tracks move the query's current points by `step_motion(h)` each
/// step, except the outlier (thrown about 10 cm off, differently each step) and the invalid
/// point (left at garbage).
struct RigidDouble {
    spec: PolicySpec,
}

struct Job {
    current: Vec<Point3<f64>>,
    valid: Vec<bool>,
    horizon: usize,
}

impl RigidDouble {
    fn new() -> Self {
        RigidDouble {
            spec: PolicySpec {
                family: Family::Pi0,
                stage: Stage::Affordance,
                cameras: vec![CameraSpec { name: CAMERA.into(), height: SIDE, width: SIDE, required: true }],
                state_dim: None,
                action_dim: 0,
                action_names: vec![],
                chunk_size: 0,
                history_frames: 0,
                num_steps: None,
                noise_shape: None,
                affordance: Some(AffordanceSpec {
                    num_points: N,
                    context_frames: C,
                    horizon: H,
                    frame: "camera".into(),
                }),
                needs_instruction: false,
                normalized: false,
                unnorm_keys: vec![],
                default_unnorm_key: None,
                dtype: "f32".into(),
            },
        }
    }
}

impl Policy for RigidDouble {
    fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    fn prepare(&self, request: &Request) -> a4a_models::Result<Prepared> {
        self.spec.validate(request)?;
        let q = request.points.as_ref().ok_or_else(|| a4a_models::PolicyError::invalid("query", "missing"))?;
        let current = (0..q.num_points)
            .map(|n| {
                let i = (n * q.frames + q.frames - 1) * 3;
                Point3::new(f64::from(q.xyz[i]), f64::from(q.xyz[i + 1]), f64::from(q.xyz[i + 2]))
            })
            .collect();
        Ok(Prepared::new(BatchKey(vec![q.horizon as u64]), Job { current, valid: q.valid.clone(), horizon: q.horizon }))
    }

    fn forward(&self, batch: &[&Prepared], _events: &mut dyn EventSink) -> a4a_models::Result<Vec<Output>> {
        batch
            .iter()
            .map(|p| {
                let job = p.get::<Job>()?;
                let mut xyz = vec![0f32; N * job.horizon * 3];
                let mut points = job.current.clone();
                for h in 0..job.horizon {
                    points = points.iter().map(|q| step_motion(h) * q).collect();
                    for (n, q) in points.iter().enumerate() {
                        let q = match n {
                            // Thrown elsewhere at every step, so no step pair explains it.
                            OUTLIER if h % 2 == 0 => q + Vector3::new(0.1, 0.0, -0.05),
                            OUTLIER => q + Vector3::new(-0.1, 0.08, 0.05),
                            INVALID => Point3::new(9.0, -9.0, 9.0),
                            _ => *q,
                        };
                        for k in 0..3 {
                            xyz[(n * job.horizon + h) * 3 + k] = q[k] as f32;
                        }
                    }
                }
                Ok(Output::Tracks(PointTracks { num_points: N, horizon: job.horizon, xyz, valid: job.valid.clone() }))
            })
            .collect()
    }
}

fn query() -> PointQuery {
    let xyz: Vec<f32> = (0..N)
        .flat_map(|n| {
            let p = [0.05 * (n % 4) as f32 - 0.1, 0.04 * (n / 4) as f32 - 0.05, 0.6 + 0.01 * n as f32];
            // Two context frames: the earlier one 1 cm behind on x.
            [p[0] - 0.01, p[1], p[2], p[0], p[1], p[2]]
        })
        .collect();
    let mut valid = vec![true; N];
    valid[INVALID] = false;
    PointQuery::new(N, C, xyz).and_then(|q| q.with_valid(valid)).expect("valid query")
}

fn observation() -> Observation {
    Observation::new().rgb8(CAMERA, SIDE as u32, SIDE as u32, vec![0u8; SIDE * SIDE * 3])
}

fn errors(m: &a4a_client::RigidMotion, truth: &Isometry3<f64>) -> (f64, f64) {
    let [w, x, y, z] = m.rotation.map(f64::from);
    let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
    let t = Vector3::new(f64::from(m.translation[0]), f64::from(m.translation[1]), f64::from(m.translation[2]));
    (q.angle_to(&truth.rotation), (t - truth.translation.vector).norm())
}

#[tokio::test]
async fn fitted_motions_recover_the_predicted_rigid_motion() {
    let (server, client) = serve(vec![model("rigid", Arc::new(RigidDouble::new()), limits(4, 0, 8))]).await;
    // Robust: the outlier is rejected and the invalid point ignored.
    let out =
        client.predict_affordance("rigid", observation(), query(), &AffordanceOptions::fitted(true)).await.unwrap();
    assert_eq!((out.tracks.num_points, out.tracks.horizon, out.motions.len()), (N, H, H));
    assert!(!out.tracks.valid[INVALID]);
    for (h, m) in out.motions.iter().enumerate() {
        let (dr, dt) = errors(m, &step_motion(h));
        // The tracks travel as f32: that bounds the recovery.
        assert!(dr < 1e-4 && dt < 1e-5, "step {h}: rotation error {dr}, translation error {dt}");
        assert_eq!(m.inliers as usize, N - 2, "step {h}");
        assert!(!m.degenerate && m.rms_residual < 1e-5);
    }
    // Plain least squares keeps the outlier: a visibly worse fit over N - 1 points.
    let plain =
        client.predict_affordance("rigid", observation(), query(), &AffordanceOptions::fitted(false)).await.unwrap();
    for m in &plain.motions {
        assert_eq!(m.inliers as usize, N - 1);
        assert!(m.rms_residual > 0.01, "{m:?}");
    }
    // The chained motions are what the gripper would do: G_{t+1} = A_t G_t.
    let g0 = Isometry3::from_parts(Translation3::new(0.0, 0.1, 0.5), UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3));
    let fitted: Vec<Isometry3<f64>> = out
        .motions
        .iter()
        .map(|m| {
            let [w, x, y, z] = m.rotation.map(f64::from);
            let r = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
            let t = m.translation.map(f64::from);
            Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), r)
        })
        .collect();
    let truth: Vec<Isometry3<f64>> = (0..H).map(step_motion).collect();
    for (got, want) in geometry::end_effector_poses(&g0, &fitted).iter().zip(geometry::end_effector_poses(&g0, &truth))
    {
        assert!((got.translation.vector - want.translation.vector).norm() < 1e-4);
    }
    // Without a fit there are no motions; a shorter horizon gives fewer.
    let opts = AffordanceOptions { horizon: Some(2), ..AffordanceOptions::fitted(true) };
    assert_eq!(client.predict_affordance("rigid", observation(), query(), &opts).await.unwrap().motions.len(), 2);
    let none = client.predict_affordance("rigid", observation(), query(), &AffordanceOptions::default()).await.unwrap();
    assert!(none.motions.is_empty());
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn too_few_valid_points_give_flagged_motions() {
    let (server, client) = serve(vec![model("rigid", Arc::new(RigidDouble::new()), limits(4, 0, 8))]).await;
    let valid: Vec<bool> = (0..N).map(|n| n == 2 || n == 3).collect();
    let q = query().with_valid(valid).unwrap();
    let out = client.predict_affordance("rigid", observation(), q, &AffordanceOptions::fitted(true)).await.unwrap();
    for m in &out.motions {
        assert!(m.degenerate && m.inliers == 2, "{m:?}");
        assert_eq!(m.rotation, [1.0, 0.0, 0.0, 0.0]);
        assert!(m.translation.iter().all(|v| v.is_finite()));
    }
    server.shutdown().await.unwrap();
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/affordance")
}

/// The π0 stage-one fixture served over gRPC gives lerobot's tracks; its stage is enforced.
#[tokio::test]
async fn a_stage_one_checkpoint_serves_its_reference_tracks() {
    let dir = fixtures().join("pi0_stage1");
    let policy: Arc<dyn Policy> = Arc::from(a4a_models::load(&dir, &a4a_models::LoadOptions::default()).unwrap());
    let (server, client) = serve(vec![model("pi0_stage1", policy, limits(4, 0, 8))]).await;

    let info = client.model_info("pi0_stage1").await.unwrap();
    assert_eq!(info.stage, pb::Stage::Affordance as i32);
    let aff = info.affordance.expect("affordance info");
    assert_eq!((aff.num_points, aff.context_frames, aff.horizon, aff.frame.as_str()), (8, 2, 4, "camera"));
    assert_eq!(info.noise_shape, vec![4, 24]);

    let cases = fixtures().join("cases");
    let inputs =
        candle_core::safetensors::load(cases.join("pi0_stage1.in.safetensors"), &candle_core::Device::Cpu).unwrap();
    let expected =
        candle_core::safetensors::load(cases.join("pi0_stage1.expected.safetensors"), &candle_core::Device::Cpu)
            .unwrap();
    let bytes = std::fs::read(cases.join("pi0_stage1.in.safetensors")).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let tasks: Vec<String> = serde_json::from_str(&meta.metadata().as_ref().unwrap()["task"]).unwrap();
    // [B, N, H, 3] row-major.
    let want: Vec<f32> = expected["tracks"].flatten_all().unwrap().to_vec1().unwrap();
    for (b, task) in tasks.iter().enumerate() {
        let mut obs = Observation::new().instruction(task.clone());
        for cam in ["image", "wrist_image"] {
            let img = inputs[&format!("observation.images.{cam}")].get(b).unwrap();
            let (h, w, _) = img.dims3().unwrap();
            obs = obs.rgb8(cam, w as u32, h as u32, img.flatten_all().unwrap().to_vec1::<u8>().unwrap());
        }
        let points = inputs["observation.points"].get(b).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let valid: Vec<bool> = inputs["observation.points_valid"]
            .get(b)
            .unwrap()
            .to_vec1::<u8>()
            .unwrap()
            .iter()
            .map(|&v| v != 0)
            .collect();
        let noise = inputs["noise"].get(b).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let q = PointQuery::new(8, 2, points).unwrap().with_valid(valid.clone()).unwrap();
        let opts = AffordanceOptions { noise: Some((vec![4, 24], noise)), ..AffordanceOptions::fitted(true) };
        let out = client.predict_affordance("pi0_stage1", obs.clone(), q, &opts).await.unwrap();
        assert_eq!(out.tracks.valid, valid);
        let mut d = 0f32;
        for n in 0..8 {
            for h in 0..4 {
                let p = out.tracks.at(n, h);
                for k in 0..3 {
                    d = d.max((p[k] - want[((b * 8 + n) * 4 + h) * 3 + k]).abs());
                }
            }
        }
        assert!(d < 1e-4, "item {b}: served tracks differ from lerobot's by {d}");
        assert_eq!(out.motions.len(), 4);
        assert!(out.motions.iter().all(|m| m.rotation.iter().all(|v| v.is_finite())));

        // An affordance model refuses Predict, naming its stage.
        if b == 0 {
            let err = client.predict("pi0_stage1", obs).await.unwrap_err();
            assert_eq!(err.code(), Some(Code::FailedPrecondition), "{err}");
            assert!(err.to_string().contains("affordance"), "{err}");
        }
    }
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn an_action_model_refuses_predict_affordance_naming_its_stage() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/pi0/pi0_tiny");
    let policy: Arc<dyn Policy> = Arc::from(a4a_models::load(&dir, &a4a_models::LoadOptions::default()).unwrap());
    let (server, client) = serve(vec![model("pi0_tiny", policy, limits(4, 0, 8))]).await;
    let obs = Observation::new().rgb8("image", 8, 8, vec![0u8; 8 * 8 * 3]).instruction("go");
    let q = PointQuery::new(1, 1, vec![0.0, 0.0, 1.0]).unwrap();
    let err = client.predict_affordance("pi0_tiny", obs, q, &AffordanceOptions::default()).await.unwrap_err();
    assert_eq!(err.code(), Some(Code::FailedPrecondition), "{err}");
    assert!(err.to_string().contains("action"), "{err}");
    server.shutdown().await.unwrap();
}
