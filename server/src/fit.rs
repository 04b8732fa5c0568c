//! Per-step rigid-motion fits for `PredictAffordance { fit_rigid_motion: true }`, on top of
//! `a4a_models::geometry`: motion h takes the valid points of step h-1 (h = 0: the query's
//! current frame) to step h.

use a4a_models::geometry::{self, FitOptions, RobustOptions};
use a4a_models::{PointQuery, PointTracks};
use a4a_proto::v1 as pb;

use crate::error::ServeError;

/// The current frame (the last context frame) of each query point, N × 3.
fn current_frame(query: &PointQuery) -> Result<Vec<f32>, ServeError> {
    let c = query.frames;
    (0..query.num_points)
        .map(|n| {
            let at = (n * c + c.saturating_sub(1)) * 3;
            query.xyz.get(at..at + 3).ok_or_else(|| ServeError::Internal("query points shorter than N x C x 3".into()))
        })
        .try_fold(Vec::with_capacity(query.num_points * 3), |mut out, p| {
            out.extend_from_slice(p?);
            Ok(out)
        })
}

/// One motion per predicted step.
pub fn rigid_motions(
    query: &PointQuery,
    tracks: &PointTracks,
    options: &pb::RigidFitOptions,
) -> Result<Vec<pb::RigidMotion>, ServeError> {
    check_options(options)?;
    let robust = options.robust.then(|| RobustOptions {
        inlier_threshold: if options.inlier_threshold > 0.0 {
            f64::from(options.inlier_threshold)
        } else {
            geometry::DEFAULT_INLIER_THRESHOLD
        },
        ..Default::default()
    });
    let motions = geometry::fit_step_motions(&current_frame(query)?, tracks, &FitOptions { robust });
    Ok(motions
        .into_iter()
        .map(|m| {
            let q = m.rotation.quaternion();
            pb::RigidMotion {
                rotation: [q.w, q.i, q.j, q.k].iter().map(|&v| v as f32).collect(),
                translation: m.translation.iter().map(|&v| v as f32).collect(),
                rms_residual: m.rms_residual as f32,
                inliers: m.inliers as u32,
                degenerate: m.degenerate,
            }
        })
        .collect())
}

/// Checks the fit options before the request is queued.
pub fn check_options(options: &pb::RigidFitOptions) -> Result<(), ServeError> {
    if options.inlier_threshold.is_finite() && options.inlier_threshold >= 0.0 {
        Ok(())
    } else {
        Err(ServeError::invalid("fit.inlier_threshold", format!("{} is not a distance", options.inlier_threshold)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_translated_point_set_gives_its_translation_per_step() {
        // Four points, two context frames; the predicted steps move them by +1 cm in x each.
        let pts = [[0.0f32, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]];
        let mut xyz = Vec::new();
        for p in &pts {
            xyz.extend_from_slice(&[9.0, 9.0, 9.0]);
            xyz.extend_from_slice(p);
        }
        let query = PointQuery { num_points: 4, frames: 2, xyz, valid: vec![true; 4], horizon: 2 };
        let mut out = Vec::new();
        for p in &pts {
            for h in 1..=2 {
                out.extend_from_slice(&[p[0] + 0.01 * h as f32, p[1], p[2]]);
            }
        }
        let tracks = PointTracks { num_points: 4, horizon: 2, xyz: out, valid: vec![true; 4] };
        for robust in [false, true] {
            let m = rigid_motions(&query, &tracks, &pb::RigidFitOptions { robust, inlier_threshold: 0.0 }).unwrap();
            assert_eq!(m.len(), 2);
            for step in &m {
                assert!((step.translation[0] - 0.01).abs() < 1e-5, "{:?}", step.translation);
                assert!((step.rotation[0] - 1.0).abs() < 1e-5, "{:?}", step.rotation);
                assert_eq!(step.inliers, 4);
                assert!(!step.degenerate);
            }
        }
        let bad = pb::RigidFitOptions { robust: true, inlier_threshold: f32::NAN };
        assert!(check_options(&bad).is_err());
    }
}
