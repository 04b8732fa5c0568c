//! The family-independent half of a stage-one (A4A affordance) model: the `a4a` block of
//! `config.json`, the point-state encoding fed to the point-state projector `P_Q`, and the
//! constant-velocity residual parameterisation decoded from the point head `H_Q`.
//!
//! Residual parameterisation, for query point `n` with context frames `p(t−C+1) … p(t)`:
//!
//! ```text
//! p̂(t+h) = p(t) + h·v(t) + r̂(h),   h = 1 … H,   v(t) = p(t) − p(t−1)
//! ```
//!
//! With one context frame (C = 1) there is no velocity: `v = 0` and the residual is the whole
//! displacement. The network predicts `r̂` normalised per coordinate (optionally per step) with
//! the checkpoint's [`ResidualStats`]; in every family its output is laid out step-major,
//! `[H, N, 3]` (one flow-matching / diffusion "action" of `N·3` values per step, or `N·3`
//! tokens per step). [`PointTracks`] are point-major, `[N, H, 3]`.
//!
//! The format of the `a4a` block and of each family's point interfaces is specified in
//! `docs/model-formats.md` ("Stage one (A4A affordance) checkpoints").

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{PolicyError, Result};
use crate::policy::{AffordanceSpec, PointQuery, PointTracks, Stage};

/// Key of the stage-one block in `config.json`.
pub const A4A_KEY: &str = "a4a";
/// The version of the block this crate reads and writes.
pub const FORMAT_VERSION: u32 = 1;
/// Reference frame meaning OpenCV camera coordinates (x right, y down, z forward), metres.
pub const CAMERA_FRAME: &str = "camera";

/// The `a4a` block of a stage-one checkpoint's `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct A4aConfig {
    /// Must be [`FORMAT_VERSION`].
    pub format_version: u32,
    /// Must be `"affordance"` (the block only exists in stage-one checkpoints).
    pub stage: String,
    /// Query points per request (N).
    pub num_points: usize,
    /// Context frames per point (C); the last is the current time t.
    pub context_frames: usize,
    /// Future steps predicted (H).
    pub horizon: usize,
    /// Reference frame of the coordinates; [`CAMERA_FRAME`] or the name of a frame the
    /// training data was expressed in.
    pub frame: String,
    /// Normalisation of the point state fed to `P_Q`.
    pub point_stats: PointStats,
    /// Normalisation of the residuals predicted by `H_Q`.
    pub residual_stats: ResidualStats,
    /// OpenVLA-OFT only: placeholder tokens per predicted step (the L1 head reads
    /// `tokens_per_step` hidden states per step).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tokens_per_step: Option<usize>,
}

/// Per-coordinate mean and standard deviation of point positions (metres).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointStats {
    /// Mean of x, y, z.
    pub mean: [f32; 3],
    /// Standard deviation of x, y, z (> 0).
    pub std: [f32; 3],
}

/// Statistics of one residual quantity: either one value per coordinate (shared by all steps)
/// or one per step and coordinate (`H` rows).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum StepStats {
    /// `[x, y, z]`, used for every step.
    PerCoordinate([f32; 3]),
    /// `[[x, y, z]; H]`, row `h − 1` for step `h`.
    PerStep(Vec<[f32; 3]>),
}

impl StepStats {
    /// The value for 0-based step `s` and coordinate `k`.
    pub fn get(&self, s: usize, k: usize) -> f32 {
        match self {
            StepStats::PerCoordinate(v) => v[k],
            StepStats::PerStep(rows) => rows[s][k],
        }
    }

    fn rows(&self) -> Option<usize> {
        match self {
            StepStats::PerCoordinate(_) => None,
            StepStats::PerStep(rows) => Some(rows.len()),
        }
    }

    fn values(&self) -> Vec<f32> {
        match self {
            StepStats::PerCoordinate(v) => v.to_vec(),
            StepStats::PerStep(rows) => rows.iter().flatten().copied().collect(),
        }
    }
}

/// How residuals are normalised for the network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "normalization", rename_all = "snake_case", deny_unknown_fields)]
pub enum ResidualStats {
    /// `x = (r − mean) / std`, so `r = x·std + mean`.
    MeanStd {
        /// Mean residual.
        mean: StepStats,
        /// Standard deviation (> 0).
        std: StepStats,
    },
    /// `x = 2 (r − low) / (high − low) − 1`, so `r = (x + 1)/2 · (high − low) + low`; the
    /// interval is usually the 1st–99th percentile. Required by token heads (OpenVLA), whose
    /// bins cover [−1, 1].
    Bounds {
        /// Lower bound.
        low: StepStats,
        /// Upper bound (> low).
        high: StepStats,
    },
}

impl ResidualStats {
    /// De-normalises the network's value `x` for 0-based step `s`, coordinate `k`, into metres.
    pub fn denormalize(&self, s: usize, k: usize, x: f32) -> f32 {
        match self {
            ResidualStats::MeanStd { mean, std } => x * std.get(s, k) + mean.get(s, k),
            ResidualStats::Bounds { low, high } => {
                let (lo, hi) = (low.get(s, k), high.get(s, k));
                (x + 1.0) * 0.5 * (hi - lo) + lo
            }
        }
    }

    /// Normalises a residual `r` (metres): the inverse of [`ResidualStats::denormalize`].
    pub fn normalize(&self, s: usize, k: usize, r: f32) -> f32 {
        match self {
            ResidualStats::MeanStd { mean, std } => (r - mean.get(s, k)) / std.get(s, k),
            ResidualStats::Bounds { low, high } => {
                let (lo, hi) = (low.get(s, k), high.get(s, k));
                2.0 * (r - lo) / (hi - lo) - 1.0
            }
        }
    }

    fn parts(&self) -> [(&'static str, &StepStats); 2] {
        match self {
            ResidualStats::MeanStd { mean, std } => [("mean", mean), ("std", std)],
            ResidualStats::Bounds { low, high } => [("low", low), ("high", high)],
        }
    }
}

impl A4aConfig {
    /// The `a4a` block of the `config.json` at `path`, if it has one (then validated).
    pub fn read(path: &Path) -> Result<Option<Self>> {
        let config: serde_json::Value = crate::checkpoint::read_json(path)?;
        Self::from_config(&config, path)
    }

    /// The `a4a` block of a parsed `config.json`; `path` names it in errors.
    pub fn from_config(config: &serde_json::Value, path: &Path) -> Result<Option<Self>> {
        let Some(block) = config.get(A4A_KEY) else { return Ok(None) };
        let cfg: A4aConfig = serde_json::from_value(block.clone())
            .map_err(|e| PolicyError::checkpoint(path, format!("`{A4A_KEY}` block: {e}")))?;
        cfg.validate().map_err(|reason| PolicyError::checkpoint(path, format!("`{A4A_KEY}` block: {reason}")))?;
        Ok(Some(cfg))
    }

    /// Checks the invariants the decoder relies on.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.format_version != FORMAT_VERSION {
            return Err(format!(
                "format_version {} is not supported (this build reads {FORMAT_VERSION})",
                self.format_version
            ));
        }
        if self.stage != Stage::Affordance.as_str() {
            return Err(format!("stage {:?}, expected \"affordance\"", self.stage));
        }
        for (name, v) in
            [("num_points", self.num_points), ("context_frames", self.context_frames), ("horizon", self.horizon)]
        {
            if v == 0 {
                return Err(format!("{name} must be at least 1"));
            }
        }
        if self.tokens_per_step == Some(0) {
            return Err("tokens_per_step must be at least 1".into());
        }
        if self.frame.is_empty() {
            return Err("frame is empty".into());
        }
        let p = &self.point_stats;
        if p.mean.iter().chain(&p.std).any(|x| !x.is_finite()) || p.std.iter().any(|&s| s <= 0.0) {
            return Err(format!("point_stats must be finite with std > 0, got {p:?}"));
        }
        for (name, stats) in self.residual_stats.parts() {
            if let Some(rows) = stats.rows()
                && rows != self.horizon
            {
                return Err(format!(
                    "residual_stats.{name} has {rows} rows, expected 3 values or {} rows",
                    self.horizon
                ));
            }
            if stats.values().iter().any(|x| !x.is_finite()) {
                return Err(format!("residual_stats.{name} is not finite"));
            }
        }
        for s in 0..self.horizon {
            for k in 0..3 {
                let ok = match &self.residual_stats {
                    ResidualStats::MeanStd { std, .. } => std.get(s, k) > 0.0,
                    ResidualStats::Bounds { low, high } => high.get(s, k) > low.get(s, k),
                };
                if !ok {
                    return Err(format!("residual_stats: empty range at step {} coordinate {k}", s + 1));
                }
            }
        }
        Ok(())
    }

    /// The point-track dimensions the server reports.
    pub fn spec(&self) -> AffordanceSpec {
        AffordanceSpec {
            num_points: self.num_points,
            context_frames: self.context_frames,
            horizon: self.horizon,
            frame: self.frame.clone(),
        }
    }

    /// Values per point of the point state: `3·C` normalised coordinates and a validity flag.
    pub fn point_state_dim(&self) -> usize {
        point_state_dim(self.context_frames)
    }

    /// Inputs of the point-state projector: `N · (3·C + 1)`.
    pub fn point_state_len(&self) -> usize {
        self.num_points * self.point_state_dim()
    }

    /// Values per predicted step: `N · 3`.
    pub fn residual_dim(&self) -> usize {
        self.num_points * 3
    }
}

/// Values per point of the point state for `context_frames` frames.
pub fn point_state_dim(context_frames: usize) -> usize {
    3 * context_frames + 1
}

/// The point state of a (validated) query, `[N, 3·C + 1]` row-major: per point the C frames
/// oldest first, each `(p − mean) / std` per coordinate, then 1 for a valid point; an invalid
/// point is all zeros (coordinates and flag), so its values cannot leak into the model.
pub fn encode_point_state(query: &PointQuery, stats: &PointStats) -> Vec<f32> {
    let c = query.frames;
    let dim = point_state_dim(c);
    let mut out = vec![0f32; query.num_points * dim];
    for n in 0..query.num_points {
        if !query.valid[n] {
            continue;
        }
        let row = &mut out[n * dim..(n + 1) * dim];
        for f in 0..c {
            for k in 0..3 {
                row[f * 3 + k] = (query.xyz[(n * c + f) * 3 + k] - stats.mean[k]) / stats.std[k];
            }
        }
        row[3 * c] = 1.0;
    }
    out
}

/// `p(t)` and `v(t)` of point `n` (`v = 0` when C = 1).
fn current_and_velocity(query: &PointQuery, n: usize) -> ([f32; 3], [f32; 3]) {
    let c = query.frames;
    let at = |f: usize| -> [f32; 3] { std::array::from_fn(|k| query.xyz[(n * c + f) * 3 + k]) };
    let p = at(c - 1);
    let v = if c >= 2 {
        let q = at(c - 2);
        std::array::from_fn(|k| p[k] - q[k])
    } else {
        [0.0; 3]
    };
    (p, v)
}

/// Decodes the network's normalised residuals (`[H_model, N, 3]`, step-major, `H_model ≥
/// query.horizon`) into point tracks `[N, query.horizon, 3]`. Valid points follow
/// `p(t) + h·v(t) + r̂(h)`; invalid points keep `p(t)` at every step and stay flagged invalid.
pub fn decode_tracks(query: &PointQuery, residuals: &[f32], stats: &ResidualStats) -> Result<PointTracks> {
    let (n_pts, horizon) = (query.num_points, query.horizon);
    let stride = n_pts * 3;
    if stride == 0 || !residuals.len().is_multiple_of(stride) || residuals.len() / stride < horizon {
        return Err(PolicyError::Internal(format!(
            "{} residual values for {n_pts} points and {horizon} steps",
            residuals.len()
        )));
    }
    let mut xyz = vec![0f32; n_pts * horizon * 3];
    for n in 0..n_pts {
        let (p, v) = current_and_velocity(query, n);
        for s in 0..horizon {
            let h = (s + 1) as f32;
            for k in 0..3 {
                let value = if query.valid[n] {
                    let x = residuals[s * stride + n * 3 + k];
                    p[k] + h * v[k] + stats.denormalize(s, k, x)
                } else {
                    p[k]
                };
                if !value.is_finite() {
                    return Err(PolicyError::Internal(format!(
                        "non-finite track value for point {n} at step {}",
                        s + 1
                    )));
                }
                xyz[(n * horizon + s) * 3 + k] = value;
            }
        }
    }
    Ok(PointTracks { num_points: n_pts, horizon, xyz, valid: query.valid.clone() })
}

/// The training target of the point head: normalised residuals `[H, N, 3]` (step-major) of
/// future positions `future` (`[N, H, 3]`, `H = query.horizon`) against the constant-velocity
/// prediction from `query`. Invalid points get 0. Inverse of [`decode_tracks`] on valid points.
pub fn encode_residuals(query: &PointQuery, future: &[f32], stats: &ResidualStats) -> Vec<f32> {
    let (n_pts, horizon) = (query.num_points, query.horizon);
    let stride = n_pts * 3;
    let mut out = vec![0f32; horizon * stride];
    for n in 0..n_pts {
        if !query.valid[n] {
            continue;
        }
        let (p, v) = current_and_velocity(query, n);
        for s in 0..horizon {
            let h = (s + 1) as f32;
            for k in 0..3 {
                let r = future[(n * horizon + s) * 3 + k] - p[k] - h * v[k];
                out[s * stride + n * 3 + k] = stats.normalize(s, k, r);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn query(rng: &mut ChaCha8Rng, n: usize, c: usize, h: usize) -> PointQuery {
        let xyz = (0..n * c * 3).map(|_| rng.random_range(-0.5f32..0.5)).collect();
        let valid = (0..n).map(|i| i % 4 != 1).collect();
        PointQuery { num_points: n, frames: c, xyz, valid, horizon: h }
    }

    fn mean_std(h: usize) -> ResidualStats {
        ResidualStats::MeanStd {
            mean: StepStats::PerStep((0..h).map(|s| [0.001 * s as f32, -0.002, 0.0]).collect()),
            std: StepStats::PerStep((0..h).map(|s| [0.01 * (s + 1) as f32, 0.02, 0.005]).collect()),
        }
    }

    fn bounds() -> ResidualStats {
        ResidualStats::Bounds {
            low: StepStats::PerCoordinate([-0.1, -0.2, -0.05]),
            high: StepStats::PerCoordinate([0.1, 0.3, 0.05]),
        }
    }

    #[test]
    fn decoding_follows_constant_velocity_plus_residual() {
        let q = PointQuery {
            num_points: 2,
            frames: 2,
            xyz: vec![0.0, 0.0, 1.0, 0.1, 0.0, 1.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5],
            valid: vec![true, true],
            horizon: 3,
        };
        let stats = ResidualStats::MeanStd {
            mean: StepStats::PerCoordinate([0.0; 3]),
            std: StepStats::PerCoordinate([0.5; 3]),
        };
        // Normalised residual 0.2 on z of point 0 at step 2 only.
        let mut r = vec![0f32; 3 * 2 * 3];
        r[3 * 2 + 2] = 0.2;
        let t = decode_tracks(&q, &r, &stats).unwrap();
        assert_eq!((t.num_points, t.horizon), (2, 3));
        let p0: Vec<f32> = t.xyz[..9].to_vec();
        let want = [0.2, 0.0, 1.0, 0.3, 0.0, 1.1, 0.4, 0.0, 1.0];
        for (a, b) in p0.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{p0:?}");
        }
        // A point at rest stays at rest.
        assert!(t.xyz[9..].iter().all(|&x| (x - 0.5).abs() < 1e-7));
    }

    #[test]
    fn one_context_frame_means_zero_velocity() {
        let q = PointQuery { num_points: 1, frames: 1, xyz: vec![0.1, 0.2, 0.3], valid: vec![true], horizon: 2 };
        let t = decode_tracks(&q, &[0.0; 6], &bounds()).unwrap();
        // Bounds mid-point is the residual of x = 0.
        let mid = [0.0, 0.05, 0.0];
        for s in 0..2 {
            for (k, m) in mid.iter().enumerate() {
                assert!((t.xyz[s * 3 + k] - (q.xyz[k] + m)).abs() < 1e-7);
            }
        }
    }

    #[test]
    fn residuals_round_trip_per_step_and_per_coordinate() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for (c, stats) in [(1, bounds()), (2, mean_std(5)), (3, mean_std(5))] {
            let q = query(&mut rng, 7, c, 5);
            let future: Vec<f32> = (0..7 * 5 * 3).map(|_| rng.random_range(-0.5f32..0.5)).collect();
            let r = encode_residuals(&q, &future, &stats);
            let t = decode_tracks(&q, &r, &stats).unwrap();
            for n in 0..7 {
                for i in 0..15 {
                    let (got, want) = (t.xyz[n * 15 + i], future[n * 15 + i]);
                    if q.valid[n] {
                        assert!((got - want).abs() < 1e-5, "c={c} n={n}: {got} vs {want}");
                    }
                }
            }
            assert_eq!(t.valid, q.valid);
        }
    }

    #[test]
    fn invalid_points_are_held_and_flagged() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let q = query(&mut rng, 4, 2, 3);
        let r: Vec<f32> = (0..3 * 4 * 3).map(|_| rng.random_range(-1f32..1.0)).collect();
        let t = decode_tracks(&q, &r, &mean_std(3)).unwrap();
        assert!(!t.valid[1]);
        let p_now = &q.xyz[(2 + 1) * 3..(2 + 1) * 3 + 3];
        for s in 0..3 {
            assert_eq!(&t.xyz[(3 + s) * 3..(3 + s) * 3 + 3], p_now);
        }
    }

    #[test]
    fn shorter_requested_horizon_truncates() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut q = query(&mut rng, 3, 2, 4);
        let r: Vec<f32> = (0..4 * 3 * 3).map(|_| rng.random_range(-1f32..1.0)).collect();
        let full = decode_tracks(&q, &r, &mean_std(4)).unwrap();
        q.horizon = 2;
        let short = decode_tracks(&q, &r, &mean_std(4)).unwrap();
        assert_eq!(short.horizon, 2);
        for n in 0..3 {
            assert_eq!(&short.xyz[n * 6..n * 6 + 6], &full.xyz[n * 12..n * 12 + 6]);
        }
        q.horizon = 5;
        assert!(decode_tracks(&q, &r, &mean_std(4)).is_err());
    }

    #[test]
    fn point_state_is_normalised_with_invalid_points_zeroed() {
        let q = PointQuery {
            num_points: 2,
            frames: 2,
            xyz: vec![1.0, 2.0, 3.0, 1.5, 2.5, 3.5, 9.0, 9.0, 9.0, 9.0, 9.0, 9.0],
            valid: vec![true, false],
            horizon: 1,
        };
        let stats = PointStats { mean: [1.0, 2.0, 2.0], std: [0.5, 0.5, 2.0] };
        let s = encode_point_state(&q, &stats);
        assert_eq!(s, vec![0.0, 0.0, 0.5, 1.0, 1.0, 0.75, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    }

    fn block() -> serde_json::Value {
        serde_json::json!({
            "format_version": 1, "stage": "affordance", "num_points": 8, "context_frames": 2, "horizon": 4,
            "frame": "camera",
            "point_stats": {"mean": [0.0, 0.0, 0.8], "std": [0.2, 0.2, 0.3]},
            "residual_stats": {"normalization": "mean_std", "mean": [0.0, 0.0, 0.0], "std": [[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [0.03, 0.03, 0.03], [0.04, 0.04, 0.04]]}
        })
    }

    fn parse(block: serde_json::Value) -> Result<Option<A4aConfig>> {
        A4aConfig::from_config(&serde_json::json!({"type": "pi0", "a4a": block}), Path::new("config.json"))
    }

    #[test]
    fn config_block_parses_and_round_trips() {
        let cfg = parse(block()).unwrap().unwrap();
        assert_eq!(cfg.spec(), AffordanceSpec { num_points: 8, context_frames: 2, horizon: 4, frame: "camera".into() });
        assert_eq!((cfg.point_state_dim(), cfg.point_state_len(), cfg.residual_dim()), (7, 56, 24));
        assert!(
            matches!(&cfg.residual_stats, ResidualStats::MeanStd { mean: StepStats::PerCoordinate(_), std: StepStats::PerStep(r) } if r.len() == 4)
        );
        // Values are f32 (what the model computes with), so compare after a round trip.
        let again = parse(serde_json::to_value(&cfg).unwrap()).unwrap().unwrap();
        assert_eq!(again, cfg);
        let mut b = block();
        b["residual_stats"] =
            serde_json::json!({"normalization": "bounds", "low": [-0.1, -0.1, -0.1], "high": [0.1, 0.1, 0.1]});
        b["tokens_per_step"] = serde_json::json!(7);
        let cfg = parse(b).unwrap().unwrap();
        assert_eq!(cfg.tokens_per_step, Some(7));
        assert!(parse(serde_json::Value::Null).is_err());
        assert!(A4aConfig::from_config(&serde_json::json!({"type": "pi0"}), Path::new("c")).unwrap().is_none());
    }

    #[test]
    fn config_block_errors_name_the_problem() {
        let cases: Vec<(&str, serde_json::Value, &str)> = vec![
            ("format_version", serde_json::json!(2), "format_version 2"),
            ("stage", serde_json::json!("action"), "expected \"affordance\""),
            ("horizon", serde_json::json!(0), "horizon must be at least 1"),
            ("frame", serde_json::json!(""), "frame is empty"),
            ("point_stats", serde_json::json!({"mean": [0, 0, 0], "std": [1, 0, 1]}), "point_stats"),
            (
                "residual_stats",
                serde_json::json!({"normalization": "mean_std", "mean": [0, 0, 0], "std": [[1, 1, 1]]}),
                "1 rows",
            ),
            (
                "residual_stats",
                serde_json::json!({"normalization": "bounds", "low": [0, 0, 0], "high": [1, 0, 1]}),
                "empty range at step 1 coordinate 1",
            ),
            ("residual_stats", serde_json::json!({"normalization": "quantiles", "low": [0, 0, 0]}), "quantiles"),
            ("extra", serde_json::json!(1), "unknown field `extra`"),
        ];
        for (key, value, needle) in cases {
            let mut b = block();
            b[key] = value;
            let err = parse(b).unwrap_err().to_string();
            assert!(err.contains("config.json") && err.contains("`a4a` block") && err.contains(needle), "{key}: {err}");
        }
    }
}
