//! Typed `PredictAffordance`: query points in, predicted point tracks and (on request) one
//! fitted rigid motion per step out.
//!
//! ```no_run
//! # async fn run() -> Result<(), a4a_client::ClientError> {
//! use a4a_client::{AffordanceOptions, Client, Observation, PointQuery};
//! let client = Client::connect("http://127.0.0.1:50051").await?;
//! let obs = Observation::new().rgb8("image", 224, 224, vec![0u8; 224 * 224 * 3]).instruction("open the drawer");
//! // 2 points, 2 context frames each (oldest first), metres in the model's frame.
//! let query = PointQuery::new(2, 2, vec![0.0, 0.0, 0.5, 0.0, 0.0, 0.5, 0.1, 0.0, 0.5, 0.1, 0.0, 0.5])?;
//! let out = client.predict_affordance("pi0_stage1", obs, query, &AffordanceOptions::fitted(true)).await?;
//! for (h, m) in out.motions.iter().enumerate() {
//!     println!("step {h}: t = {:?}, {} inliers", m.translation, m.inliers);
//! }
//! # Ok(()) }
//! ```

use std::time::Duration;

use a4a_proto::v1 as pb;

use crate::{Client, ClientError, Observation, Result, Timing};

/// Query points: `num_points` × `frames` × 3 coordinates (metres, the model's frame), the last
/// frame the current time, with a validity flag per point.
#[derive(Debug, Clone, PartialEq)]
pub struct PointQuery {
    num_points: usize,
    frames: usize,
    xyz: Vec<f32>,
    valid: Vec<bool>,
}

impl PointQuery {
    /// All points valid; fails unless `xyz` has `num_points * frames * 3` values.
    pub fn new(num_points: usize, frames: usize, xyz: Vec<f32>) -> Result<Self> {
        if xyz.len() != num_points * frames * 3 {
            return Err(ClientError::InvalidRequest(format!(
                "{} coordinates for {num_points} points x {frames} frames x 3",
                xyz.len()
            )));
        }
        Ok(PointQuery { num_points, frames, xyz, valid: vec![true; num_points] })
    }

    /// Marks points invalid (occluded, off-object, padding); `valid` has one flag per point.
    pub fn with_valid(mut self, valid: Vec<bool>) -> Result<Self> {
        if valid.len() != self.num_points {
            return Err(ClientError::InvalidRequest(format!(
                "{} validity flags for {} points",
                valid.len(),
                self.num_points
            )));
        }
        self.valid = valid;
        Ok(self)
    }

    /// Coordinates of point `n` at context frame `f`.
    pub fn at(&self, n: usize, f: usize) -> [f32; 3] {
        let i = (n * self.frames + f) * 3;
        [self.xyz[i], self.xyz[i + 1], self.xyz[i + 2]]
    }

    fn into_proto(self) -> pb::PointTracks {
        pb::PointTracks {
            num_points: self.num_points as u32,
            frames: self.frames as u32,
            xyz: self.xyz,
            valid: self.valid,
        }
    }
}

/// Per-request options of `predict_affordance`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AffordanceOptions {
    /// Future steps; `None` means the model's horizon.
    pub horizon: Option<u32>,
    /// Fit one rigid motion per step: `Some(robust)` (RANSAC when true), `None` for no fit.
    pub fit: Option<bool>,
    /// Inlier distance of the robust fit in metres; `None` means the server default (1 cm).
    pub inlier_threshold: Option<f32>,
    /// Seed of the server's noise generator.
    pub seed: Option<u64>,
    /// Explicit noise `(shape, values)`; overrides `seed`.
    pub noise: Option<(Vec<u32>, Vec<f32>)>,
    /// Denoising steps; `None` uses the model default.
    pub num_steps: Option<u32>,
    /// Deadline of the call (sent as `grpc-timeout`).
    pub timeout: Option<Duration>,
}

impl AffordanceOptions {
    /// Options that ask for the per-step rigid fit (`robust`: reject outlier points).
    pub fn fitted(robust: bool) -> Self {
        AffordanceOptions { fit: Some(robust), ..Default::default() }
    }

    /// The wire request.
    pub fn request(&self, model: &str, observation: Observation, query: PointQuery) -> pb::AffordanceRequest {
        let sampling =
            (self.seed.is_some() || self.noise.is_some() || self.num_steps.is_some()).then(|| pb::Sampling {
                seed: self.seed,
                noise: self.noise.clone().map(|(shape, values)| pb::Tensor { shape, values }),
                num_steps: self.num_steps.unwrap_or(0),
            });
        pb::AffordanceRequest {
            model: model.to_string(),
            observation: Some(observation.into_proto()),
            query: Some(query.into_proto()),
            horizon: self.horizon.unwrap_or(0),
            fit_rigid_motion: self.fit.is_some(),
            fit: self
                .fit
                .map(|robust| pb::RigidFitOptions { robust, inlier_threshold: self.inlier_threshold.unwrap_or(0.0) }),
            sampling,
        }
    }
}

/// Predicted points `num_points` × `horizon` × 3, in the query's frame.
#[derive(Debug, Clone, PartialEq)]
pub struct PointTracks {
    /// Number of points N.
    pub num_points: usize,
    /// Future steps H.
    pub horizon: usize,
    /// N × H × 3 values, row-major.
    pub xyz: Vec<f32>,
    /// Per point: false for points the model was told to ignore.
    pub valid: Vec<bool>,
}

impl PointTracks {
    /// Checks the wire tracks' shape.
    pub fn from_proto(t: pb::PointTracks) -> Result<Self> {
        let (n, h) = (t.num_points as usize, t.frames as usize);
        if t.xyz.len() != n * h * 3 {
            return Err(ClientError::InvalidResponse(format!("tracks of {n}x{h} points have {} values", t.xyz.len())));
        }
        let valid = if t.valid.is_empty() { vec![true; n] } else { t.valid };
        if valid.len() != n {
            return Err(ClientError::InvalidResponse(format!("{} validity flags for {n} points", valid.len())));
        }
        Ok(PointTracks { num_points: n, horizon: h, xyz: t.xyz, valid })
    }

    /// Point `n` at future step `h` (0-based: step 0 is one frame after the query's last).
    pub fn at(&self, n: usize, h: usize) -> [f32; 3] {
        let i = (n * self.horizon + h) * 3;
        [self.xyz[i], self.xyz[i + 1], self.xyz[i + 2]]
    }
}

/// One fitted rigid motion `q' = R q + t`: motion `h` takes the points at step `h − 1` (the
/// query's current frame for `h = 0`) to step `h`.
#[derive(Debug, Clone, PartialEq)]
pub struct RigidMotion {
    /// Unit quaternion (w, x, y, z).
    pub rotation: [f32; 4],
    /// Translation, metres.
    pub translation: [f32; 3],
    /// RMS distance between the moved and the predicted points the fit used, metres.
    pub rms_residual: f32,
    /// Points the fit used.
    pub inliers: u32,
    /// The points do not determine a motion (fewer than 3, or collinear): identity rotation and
    /// the mean displacement.
    pub degenerate: bool,
}

impl RigidMotion {
    /// Checks the wire motion's shape.
    pub fn from_proto(m: pb::RigidMotion) -> Result<Self> {
        let (Ok(rotation), Ok(translation)) = (<[f32; 4]>::try_from(m.rotation), <[f32; 3]>::try_from(m.translation))
        else {
            return Err(ClientError::InvalidResponse(
                "a rigid motion needs 4 rotation and 3 translation values".into(),
            ));
        };
        Ok(RigidMotion {
            rotation,
            translation,
            rms_residual: m.rms_residual,
            inliers: m.inliers,
            degenerate: m.degenerate,
        })
    }

    /// The rotation as a row-major 3 × 3 matrix.
    pub fn rotation_matrix(&self) -> [[f32; 3]; 3] {
        let [w, x, y, z] = self.rotation;
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
        ]
    }

    /// Moves a point: `R p + t`.
    pub fn apply(&self, p: [f32; 3]) -> [f32; 3] {
        let r = self.rotation_matrix();
        std::array::from_fn(|i| r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] + self.translation[i])
    }
}

/// The answer of `predict_affordance`.
#[derive(Debug, Clone, PartialEq)]
pub struct Affordance {
    /// Predicted tracks.
    pub tracks: PointTracks,
    /// One motion per step when a fit was requested, else empty.
    pub motions: Vec<RigidMotion>,
    /// Where the time went, measured by the server.
    pub timing: Timing,
}

impl Affordance {
    /// Checks the wire answer (a motion per step when there are motions at all).
    pub fn from_proto(r: pb::AffordanceResponse) -> Result<Self> {
        let tracks =
            PointTracks::from_proto(r.tracks.ok_or_else(|| ClientError::InvalidResponse("no tracks".into()))?)?;
        let motions = r.motions.into_iter().map(RigidMotion::from_proto).collect::<Result<Vec<_>>>()?;
        if !motions.is_empty() && motions.len() != tracks.horizon {
            return Err(ClientError::InvalidResponse(format!(
                "{} motions for {} steps",
                motions.len(),
                tracks.horizon
            )));
        }
        let timing = r.timing.ok_or_else(|| ClientError::InvalidResponse("no timing".into()))?;
        Ok(Affordance { tracks, motions, timing })
    }
}

impl Client {
    /// Future trajectories of `query`'s points from a stage-one model, and the per-step rigid
    /// motions when `options.fit` asks for them.
    pub async fn predict_affordance(
        &self,
        model: &str,
        observation: Observation,
        query: PointQuery,
        options: &AffordanceOptions,
    ) -> Result<Affordance> {
        let request = options.request(model, observation, query);
        let call = |mut stub: crate::PolicyServiceClient<crate::Transport>,
                    r: tonic::Request<pb::AffordanceRequest>| async move {
            stub.predict_affordance(r).await
        };
        Affordance::from_proto(self.call_idempotent(request, options.timeout, call).await.result?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn query_and_request_shapes() {
        assert!(PointQuery::new(2, 2, vec![0.0; 11]).is_err());
        let q = PointQuery::new(2, 1, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        assert_eq!(q.at(1, 0), [4.0, 5.0, 6.0]);
        assert!(q.clone().with_valid(vec![true]).is_err());
        let q = q.with_valid(vec![true, false]).unwrap();
        let r = AffordanceOptions { horizon: Some(3), ..AffordanceOptions::fitted(true) }.request(
            "m",
            Observation::new(),
            q,
        );
        assert_eq!((r.horizon, r.fit_rigid_motion, r.fit.map(|f| f.robust)), (3, true, Some(true)));
        assert_eq!(r.query.map(|q| q.valid), Some(vec![true, false]));
        assert!(r.sampling.is_none());
        let r =
            AffordanceOptions::default().request("m", Observation::new(), PointQuery::new(1, 1, vec![0.0; 3]).unwrap());
        assert!(!r.fit_rigid_motion && r.fit.is_none());
    }

    #[test]
    fn response_shapes_are_checked() {
        let tracks = pb::PointTracks { num_points: 1, frames: 2, xyz: vec![0.0; 6], valid: vec![] };
        let motion = pb::RigidMotion {
            rotation: vec![1.0, 0.0, 0.0, 0.0],
            translation: vec![0.1, 0.0, 0.0],
            rms_residual: 0.0,
            inliers: 3,
            degenerate: false,
        };
        let ok = pb::AffordanceResponse {
            model: "m".into(),
            tracks: Some(tracks.clone()),
            motions: vec![motion.clone(), motion.clone()],
            timing: Some(Timing::default()),
        };
        let a = Affordance::from_proto(ok.clone()).unwrap();
        assert_eq!((a.tracks.valid.clone(), a.motions.len()), (vec![true], 2));
        assert_eq!(a.motions[0].apply([1.0, 2.0, 3.0]), [1.1, 2.0, 3.0]);
        assert!(
            Affordance::from_proto(pb::AffordanceResponse { motions: vec![motion.clone()], ..ok.clone() }).is_err()
        );
        let bad = pb::RigidMotion { rotation: vec![1.0], ..motion };
        assert!(Affordance::from_proto(pb::AffordanceResponse { motions: vec![bad.clone(), bad], ..ok }).is_err());
    }

    #[test]
    fn quaternion_rotates_like_its_matrix() {
        // 90° about z: x → y.
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let m = RigidMotion {
            rotation: [h, 0.0, 0.0, h],
            translation: [0.0; 3],
            rms_residual: 0.0,
            inliers: 3,
            degenerate: false,
        };
        let p = m.apply([1.0, 0.0, 0.0]);
        assert!((p[0]).abs() < 1e-6 && (p[1] - 1.0).abs() < 1e-6 && p[2].abs() < 1e-6, "{p:?}");
    }
}
