//! Per-step rigid-motion fits for `PredictAffordance { fit_rigid_motion: true }`.
//!
//! The fit itself (Kabsch/Umeyama and its robust variant) belongs to `a4a_models::geometry`,
//! which this build does not contain yet. Until it does, [`check_available`] refuses such
//! requests before they are queued, and [`rigid_motions`] is the one place to wire it in:
//! for each future step h, fit the motion taking the valid points of step h-1 (h = 0: the
//! query's current frame) to step h, and convert it to `pb::RigidMotion`.

use a4a_models::{PointQuery, PointTracks};
use a4a_proto::v1 as pb;

use crate::error::ServeError;

/// Whether this build can fit rigid motions.
pub const AVAILABLE: bool = false;

const UNAVAILABLE: &str =
    "fit_rigid_motion: rigid-motion fitting is not available in this build; request the tracks alone";

/// Fails with FAILED_PRECONDITION when fitting is not available.
pub fn check_available() -> Result<(), ServeError> {
    if AVAILABLE { Ok(()) } else { Err(ServeError::Unsupported(UNAVAILABLE.into())) }
}

/// One motion per predicted step; see the module docs.
pub fn rigid_motions(
    _query: &PointQuery,
    _tracks: &PointTracks,
    _options: &pb::RigidFitOptions,
) -> Result<Vec<pb::RigidMotion>, ServeError> {
    check_available()?;
    Err(ServeError::Unsupported(UNAVAILABLE.into()))
}
