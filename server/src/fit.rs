//! Per-step rigid-motion fits for `PredictAffordance { fit_rigid_motion: true }`, on
//! `a4a_models::geometry`: motion h takes the valid points of step h-1 (h = 0: the query's
//! current frame) to step h, by least squares (Kabsch/Umeyama) or, with `fit.robust`, RANSAC
//! plus a least-squares refit on the inliers.

use a4a_models::geometry::{self, FitOptions, RobustOptions};
use a4a_models::{PointQuery, PointTracks};
use a4a_proto::v1 as pb;

use crate::error::ServeError;

/// Seed of the robust fit: fixed, so that equal predictions give equal motions.
const ROBUST_SEED: u64 = 0;

/// The fit settings of a request; `fit.inlier_threshold` 0 means the default (1 cm). Checked
/// before the request is queued.
pub fn options(fit: Option<&pb::RigidFitOptions>) -> Result<FitOptions, ServeError> {
    let Some(fit) = fit else { return Ok(FitOptions::default()) };
    let threshold = f64::from(fit.inlier_threshold);
    if !threshold.is_finite() || threshold < 0.0 {
        return Err(ServeError::invalid(
            "fit.inlier_threshold",
            format!("{} is not a distance in metres (0 means the default)", fit.inlier_threshold),
        ));
    }
    if !fit.robust {
        return Ok(FitOptions::default());
    }
    let inlier_threshold = if threshold == 0.0 { geometry::DEFAULT_INLIER_THRESHOLD } else { threshold };
    Ok(FitOptions { robust: Some(RobustOptions { inlier_threshold, seed: ROBUST_SEED, ..Default::default() }) })
}

/// One motion per predicted step of `tracks`, from the current frame of `query`.
pub fn rigid_motions(
    query: &PointQuery,
    tracks: &PointTracks,
    options: &FitOptions,
) -> Result<Vec<pb::RigidMotion>, ServeError> {
    let (n, c) = (query.num_points, query.frames);
    if tracks.num_points != n || c == 0 || query.xyz.len() != n * c * 3 {
        return Err(ServeError::Internal(format!(
            "tracks of {} points for a query of {n} points x {c} frames",
            tracks.num_points
        )));
    }
    let current: Vec<f32> = (0..n).flat_map(|i| query.xyz[(i * c + c - 1) * 3..(i * c + c) * 3].to_vec()).collect();
    Ok(geometry::fit_step_motions(&current, tracks, options).iter().map(motion_to_pb).collect())
}

/// The wire form: quaternion (w, x, y, z), translation, RMS residual, inliers, degeneracy.
pub fn motion_to_pb(m: &geometry::RigidMotion) -> pb::RigidMotion {
    let q = m.rotation.quaternion();
    pb::RigidMotion {
        rotation: [q.w, q.i, q.j, q.k].iter().map(|&v| v as f32).collect(),
        translation: m.translation.iter().map(|&v| v as f32).collect(),
        rms_residual: m.rms_residual as f32,
        inliers: m.inliers as u32,
        degenerate: m.degenerate,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_default_and_validate_the_threshold() {
        assert_eq!(options(None).unwrap(), FitOptions::default());
        let robust = options(Some(&pb::RigidFitOptions { robust: true, inlier_threshold: 0.0 })).unwrap();
        assert_eq!(robust.robust.map(|r| r.inlier_threshold), Some(geometry::DEFAULT_INLIER_THRESHOLD));
        let custom = options(Some(&pb::RigidFitOptions { robust: true, inlier_threshold: 0.005 })).unwrap();
        assert!((custom.robust.map_or(0.0, |r| r.inlier_threshold) - 0.005).abs() < 1e-9);
        for bad in [-1.0, f32::NAN, f32::INFINITY] {
            let err = options(Some(&pb::RigidFitOptions { robust: true, inlier_threshold: bad })).unwrap_err();
            assert!(err.to_string().starts_with("fit.inlier_threshold:"), "{err}");
        }
    }

    #[test]
    fn translated_points_give_the_translation() {
        // Two context frames; the current one is the second.
        let query = PointQuery {
            num_points: 3,
            frames: 2,
            xyz: vec![9.0, 9.0, 9.0, 0.0, 0.0, 1.0, 9.0, 9.0, 9.0, 1.0, 0.0, 1.0, 9.0, 9.0, 9.0, 0.0, 1.0, 1.0],
            valid: vec![true; 3],
            horizon: 2,
        };
        let current = [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]];
        let mut xyz = Vec::new();
        for p in current {
            for h in 1..=2 {
                xyz.extend([p[0] + 0.1 * h as f32, p[1], p[2]]);
            }
        }
        let tracks = PointTracks { num_points: 3, horizon: 2, xyz, valid: vec![true; 3] };
        let motions = rigid_motions(&query, &tracks, &FitOptions::default()).unwrap();
        assert_eq!(motions.len(), 2);
        for m in &motions {
            assert!((m.translation[0] - 0.1).abs() < 1e-6 && m.translation[1].abs() < 1e-6, "{m:?}");
            assert!((m.rotation[0] - 1.0).abs() < 1e-6 && !m.degenerate && m.inliers == 3);
        }
    }
}
