//! Rigid motions of 3D point sets, and what they mean for an end effector.
//!
//! - [`fit_rigid`]: the weighted least-squares rigid fit of Kabsch / Umeyama (without scale),
//!   `argmin_{R,t} Σ w_i |R p_i + t − q_i|²`, with the reflection guard of Umeyama (1991).
//! - [`fit_rigid_robust`]: RANSAC over minimal 3-point samples with MSAC scoring and adaptive
//!   iterations, then a least-squares refit on the inliers; deterministic given a seed.
//! - [`fit_step_motions`]: one motion per predicted step of [`PointTracks`] (motion `h` takes the
//!   points at step `h − 1`, step −1 being the current query frame, to step `h`).
//! - [`end_effector_poses`], [`end_effector_deltas`]: the premise of A4A is that points attached
//!   to the gripper or the grasped object move by the end-effector displacement
//!   `A_t = G_{t+1} G_t⁻¹` (`q(t+1) = A_t q(t)`), so fitted motions chain into poses
//!   `G_{t+1} = A_t G_t` and delta actions.
//!
//! Degenerate input (fewer than [`MIN_POINTS`] usable points, or collinear / coincident points)
//! never yields NaN: the result is flagged, with the identity rotation and the mean displacement.
//! Computation is in f64; point tracks arrive as f32.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::policy::PointTracks;

/// Points needed to determine a rigid motion.
pub const MIN_POINTS: usize = 3;
/// Point sets whose second principal spread is below this fraction of the first are treated as
/// collinear: the rotation about their line is then set by noise, not by the data.
pub const COLLINEAR_RATIO: f64 = 1e-4;
/// Point sets whose largest RMS spread is below this many metres are treated as one point.
pub const MIN_SPREAD: f64 = 1e-9;
/// Default inlier distance of the robust fit, metres (the API's default of 1 cm).
pub const DEFAULT_INLIER_THRESHOLD: f64 = 0.01;
/// Default probability that at least one RANSAC sample is outlier-free.
pub const DEFAULT_CONFIDENCE: f64 = 0.999;
/// Default cap on RANSAC iterations: at 99.9% confidence the adaptive count stays below it
/// down to 26% inliers, and it bounds the time spent on tracks with no rigid structure.
pub const DEFAULT_MAX_ITERATIONS: usize = 250;
/// Refits on the inlier set until it stops changing, at most this often (local optimisation).
const MAX_REFITS: usize = 8;

/// A fitted rigid motion `q' = R q + t` and how well it explains the points.
#[derive(Debug, Clone, PartialEq)]
pub struct RigidMotion {
    /// Rotation `R`, canonicalised to `w ≥ 0`.
    pub rotation: UnitQuaternion<f64>,
    /// Translation `t`, in the points' unit (metres).
    pub translation: Vector3<f64>,
    /// Root-mean-square distance between the moved and the target points the fit used
    /// (weighted by the fit weights).
    pub rms_residual: f64,
    /// Number of points the fit used (the inliers of a robust fit).
    pub inliers: usize,
    /// True when the motion is not determined by the points: fewer than [`MIN_POINTS`] usable
    /// points, or collinear / coincident points. The rotation is then the identity and the
    /// translation the (weighted) mean displacement.
    pub degenerate: bool,
}

impl RigidMotion {
    /// The identity motion, fitted to nothing.
    pub fn identity() -> Self {
        RigidMotion {
            rotation: UnitQuaternion::identity(),
            translation: Vector3::zeros(),
            rms_residual: 0.0,
            inliers: 0,
            degenerate: true,
        }
    }

    /// The motion as an isometry.
    pub fn isometry(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.translation), self.rotation)
    }

    /// Applies the motion to a point.
    pub fn apply(&self, p: &Point3<f64>) -> Point3<f64> {
        self.rotation * p + self.translation
    }
}

/// Controls of [`fit_rigid_robust`].
#[derive(Debug, Clone, PartialEq)]
pub struct RobustOptions {
    /// A point is an inlier when its residual is below this distance (metres).
    pub inlier_threshold: f64,
    /// Stop sampling once an outlier-free sample has been drawn with this probability, given
    /// the best inlier ratio seen so far.
    pub confidence: f64,
    /// Upper bound on samples.
    pub max_iterations: usize,
    /// Seed of the sampler; equal seeds give equal results.
    pub seed: u64,
}

impl Default for RobustOptions {
    fn default() -> Self {
        RobustOptions {
            inlier_threshold: DEFAULT_INLIER_THRESHOLD,
            confidence: DEFAULT_CONFIDENCE,
            max_iterations: DEFAULT_MAX_ITERATIONS,
            seed: 0,
        }
    }
}

/// Weighted Kabsch / Umeyama fit of `dst ≈ R src + t`.
///
/// `weights` (one per point, finite and ≥ 0) select and weigh the points; `None` weighs all
/// equally. Points with weight 0 (or non-finite coordinates) are ignored.
pub fn fit_rigid(src: &[Point3<f64>], dst: &[Point3<f64>], weights: Option<&[f64]>) -> RigidMotion {
    let n = src.len().min(dst.len());
    let w: Vec<f64> = (0..n)
        .map(|i| {
            let wi = weights.map_or(1.0, |w| w.get(i).copied().unwrap_or(0.0));
            let usable = wi.is_finite() && wi > 0.0 && finite(&src[i]) && finite(&dst[i]);
            if usable { wi } else { 0.0 }
        })
        .collect();
    fit_weighted(src, dst, &w)
}

/// Robust fit of `dst ≈ R src + t` over the points with `valid[i]`: RANSAC over 3-point samples
/// (MSAC cost, iterations adapted to the best inlier ratio), then least-squares refits on the
/// inlier set until it is stable. Falls back to the plain least-squares fit over all valid
/// points when no sample reaches [`MIN_POINTS`] inliers.
pub fn fit_rigid_robust(src: &[Point3<f64>], dst: &[Point3<f64>], valid: &[bool], opts: &RobustOptions) -> RigidMotion {
    let n = src.len().min(dst.len());
    let idx: Vec<usize> =
        (0..n).filter(|&i| valid.get(i).copied().unwrap_or(false) && finite(&src[i]) && finite(&dst[i])).collect();
    let mask = |set: &[usize]| -> Vec<f64> {
        let mut w = vec![0.0; n];
        for &i in set {
            w[i] = 1.0;
        }
        w
    };
    let all = fit_weighted(src, dst, &mask(&idx));
    if all.degenerate || idx.len() == MIN_POINTS {
        return all;
    }
    let tau = opts.inlier_threshold.max(f64::MIN_POSITIVE);
    let tau2 = tau * tau;
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut best: Option<(f64, usize, Matrix3<f64>, Vector3<f64>)> = None;
    let mut needed = opts.max_iterations;
    let mut iter = 0;
    while iter < needed.min(opts.max_iterations) {
        iter += 1;
        let sample = sample_three(&mut rng, idx.len()).map(|k| idx[k]);
        let Some((r, t)) = minimal_fit(src, dst, sample) else { continue };
        let bound = best.as_ref().map_or(f64::INFINITY, |(c, ..)| *c);
        let (mut cost, mut count) = (0.0, 0usize);
        for &i in &idx {
            let r2 = (r * src[i].coords + t - dst[i].coords).norm_squared();
            if r2 < tau2 {
                cost += r2;
                count += 1;
            } else {
                cost += tau2;
            }
            // MSAC costs only grow: a hypothesis already worse than the best cannot win.
            if cost >= bound {
                break;
            }
        }
        if cost < bound {
            best = Some((cost, count, r, t));
            let ratio = count as f64 / idx.len() as f64;
            needed = adaptive_iterations(ratio, opts.confidence).min(opts.max_iterations);
        }
    }
    let Some((_, count, r, t)) = best else { return all };
    if count < MIN_POINTS {
        return all;
    }
    let inliers_of = |r: &Matrix3<f64>, t: &Vector3<f64>| -> Vec<usize> {
        idx.iter().copied().filter(|&i| (r * src[i].coords + t - dst[i].coords).norm_squared() < tau2).collect()
    };
    let mut set = inliers_of(&r, &t);
    let mut fit = fit_weighted(src, dst, &mask(&set));
    for _ in 0..MAX_REFITS {
        let next = inliers_of(&fit.rotation.to_rotation_matrix().into_inner(), &fit.translation);
        if next == set || next.len() < MIN_POINTS {
            break;
        }
        let refit = fit_weighted(src, dst, &mask(&next));
        if refit.degenerate {
            break;
        }
        set = next;
        fit = refit;
    }
    fit
}

/// Options of [`fit_step_motions`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FitOptions {
    /// `Some` selects the robust fit; step `h` uses seed `seed + h`.
    pub robust: Option<RobustOptions>,
}

/// One motion per step of `tracks`: motion `h` takes the points at step `h − 1` to step `h`,
/// where step −1 is `current` (the query's last frame, N × 3). Points flagged invalid in
/// `tracks.valid` are ignored.
pub fn fit_step_motions(current: &[f32], tracks: &PointTracks, opts: &FitOptions) -> Vec<RigidMotion> {
    let n = tracks.num_points;
    let at = |h: Option<usize>| -> Vec<Point3<f64>> {
        (0..n)
            .map(|i| {
                let v = match h {
                    None => current.get(i * 3..i * 3 + 3),
                    Some(h) => tracks.xyz.get((i * tracks.horizon + h) * 3..(i * tracks.horizon + h) * 3 + 3),
                };
                v.map_or(Point3::new(f64::NAN, f64::NAN, f64::NAN), |v| {
                    Point3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2]))
                })
            })
            .collect()
    };
    let valid: Vec<bool> = (0..n).map(|i| tracks.valid.get(i).copied().unwrap_or(true)).collect();
    let mut prev = at(None);
    let mut motions = Vec::with_capacity(tracks.horizon);
    for h in 0..tracks.horizon {
        let next = at(Some(h));
        let m = match &opts.robust {
            Some(r) => {
                let r = RobustOptions { seed: r.seed.wrapping_add(h as u64), ..r.clone() };
                fit_rigid_robust(&prev, &next, &valid, &r)
            }
            None => {
                let w: Vec<f64> = valid.iter().map(|&v| if v { 1.0 } else { 0.0 }).collect();
                fit_rigid(&prev, &next, Some(&w))
            }
        };
        motions.push(m);
        prev = next;
    }
    motions
}

/// End-effector poses `G_1 … G_H` from the start pose `G_0` and per-step point motions `A_t`
/// (all in one frame): `G_{t+1} = A_t G_t`.
pub fn end_effector_poses(start: &Isometry3<f64>, motions: &[Isometry3<f64>]) -> Vec<Isometry3<f64>> {
    let mut g = *start;
    motions
        .iter()
        .map(|a| {
            g = a * g;
            g
        })
        .collect()
}

/// In which frame an end-effector delta is expressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeltaFrame {
    /// In the reference frame of the poses: `Δp = p_{t+1} − p_t`, `ΔR = R_{t+1} R_tᵀ`
    /// (the convention of EEF-delta datasets such as Bridge and LIBERO).
    Reference,
    /// In the tool frame of `G_t`: `G_t⁻¹ G_{t+1}`.
    Tool,
}

/// One end-effector delta action.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EndEffectorDelta {
    /// Translation part, metres.
    pub translation: Vector3<f64>,
    /// Rotation part.
    pub rotation: UnitQuaternion<f64>,
}

impl EndEffectorDelta {
    /// The rotation as an axis-angle (rotation) vector, radians.
    pub fn rotation_vector(&self) -> Vector3<f64> {
        self.rotation.scaled_axis()
    }

    /// The rotation as extrinsic roll, pitch, yaw (x, y, z) in radians.
    pub fn roll_pitch_yaw(&self) -> (f64, f64, f64) {
        self.rotation.euler_angles()
    }
}

/// Delta actions between consecutive poses `G_0, G_1, …` (`start` and [`end_effector_poses`]).
pub fn end_effector_deltas(
    start: &Isometry3<f64>,
    poses: &[Isometry3<f64>],
    frame: DeltaFrame,
) -> Vec<EndEffectorDelta> {
    let mut prev = *start;
    poses
        .iter()
        .map(|g| {
            let d = match frame {
                DeltaFrame::Reference => EndEffectorDelta {
                    translation: g.translation.vector - prev.translation.vector,
                    rotation: g.rotation * prev.rotation.inverse(),
                },
                DeltaFrame::Tool => {
                    let rel = prev.inverse() * g;
                    EndEffectorDelta { translation: rel.translation.vector, rotation: rel.rotation }
                }
            };
            prev = *g;
            d
        })
        .collect()
}

/// A motion of points given in frame `a`, expressed in frame `b`: `T A T⁻¹` with
/// `b_from_a = T` (e.g. camera-frame point motions to the robot base frame).
pub fn change_frame(motion: &Isometry3<f64>, b_from_a: &Isometry3<f64>) -> Isometry3<f64> {
    b_from_a * motion * b_from_a.inverse()
}

fn finite(p: &Point3<f64>) -> bool {
    p.coords.iter().all(|x| x.is_finite())
}

/// The fit over points with weight > 0; the core of every public fit.
fn fit_weighted(src: &[Point3<f64>], dst: &[Point3<f64>], w: &[f64]) -> RigidMotion {
    let used: Vec<usize> = (0..w.len()).filter(|&i| w[i] > 0.0).collect();
    let total: f64 = used.iter().map(|&i| w[i]).sum();
    if used.is_empty() || total <= 0.0 {
        return RigidMotion::identity();
    }
    let mean = |pts: &[Point3<f64>]| used.iter().fold(Vector3::zeros(), |acc, &i| acc + pts[i].coords * w[i]) / total;
    let (ps, qs) = (mean(src), mean(dst));
    let mut scatter = Matrix3::zeros();
    let mut cross = Matrix3::zeros();
    for &i in &used {
        let p = src[i].coords - ps;
        let q = dst[i].coords - qs;
        scatter += p * p.transpose() * w[i];
        cross += p * q.transpose() * w[i];
    }
    let mut spread: Vec<f64> = scatter.symmetric_eigenvalues().iter().map(|&l| (l.max(0.0) / total).sqrt()).collect();
    spread.sort_by(|a, b| b.total_cmp(a));
    let degenerate = used.len() < MIN_POINTS || spread[0] < MIN_SPREAD || spread[1] < COLLINEAR_RATIO * spread[0];
    let rotation = if degenerate { UnitQuaternion::identity() } else { quaternion(&kabsch_rotation(&cross)) };
    let translation = qs - rotation * ps;
    let sq: f64 = used.iter().map(|&i| (rotation * src[i] + translation - dst[i]).norm_squared() * w[i]).sum();
    RigidMotion {
        rotation: canonical(rotation),
        translation,
        rms_residual: (sq / total).sqrt(),
        inliers: used.len(),
        degenerate,
    }
}

/// The rotation maximising `tr(Rᵀ Hᵀ)` for the cross-covariance `H = Σ p qᵀ`, with the sign of
/// the weakest singular direction flipped when needed so that `det R = +1`.
fn kabsch_rotation(cross: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = cross.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else { return Matrix3::identity() };
    let v = v_t.transpose();
    let mut d = Matrix3::identity();
    if (v * u.transpose()).determinant() < 0.0 {
        let weakest = svd.singular_values.imin();
        d[(weakest, weakest)] = -1.0;
    }
    v * d * u.transpose()
}

/// The quaternion of an orthonormal matrix (closed form; the SVD keeps it orthonormal to rounding).
fn quaternion(r: &Matrix3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r))
}

/// The exact rigid motion of a 3-point sample, `None` when the sample is (nearly) collinear.
fn minimal_fit(src: &[Point3<f64>], dst: &[Point3<f64>], s: [usize; 3]) -> Option<(Matrix3<f64>, Vector3<f64>)> {
    let [a, b, c] = s.map(|i| src[i].coords);
    let (u, v) = (b - a, c - a);
    if u.cross(&v).norm() < COLLINEAR_RATIO * u.norm() * v.norm() || u.norm() < MIN_SPREAD {
        return None;
    }
    let ps = (a + b + c) / 3.0;
    let qs = s.iter().fold(Vector3::zeros(), |acc, &i| acc + dst[i].coords) / 3.0;
    let cross =
        s.iter().fold(Matrix3::zeros(), |acc, &i| acc + (src[i].coords - ps) * (dst[i].coords - qs).transpose());
    let r = kabsch_rotation(&cross);
    Some((r, qs - r * ps))
}

fn canonical(q: UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    if q.w < 0.0 { UnitQuaternion::new_unchecked(-q.into_inner()) } else { q }
}

/// Three distinct indices below `n` (n ≥ 3).
fn sample_three(rng: &mut ChaCha8Rng, n: usize) -> [usize; 3] {
    let a = rng.random_range(0..n);
    let mut b = rng.random_range(0..n - 1);
    if b >= a {
        b += 1;
    }
    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
    let mut c = rng.random_range(0..n - 2);
    if c >= lo {
        c += 1;
    }
    if c >= hi {
        c += 1;
    }
    [a, b, c]
}

/// Samples needed to draw one all-inlier 3-point sample with probability `confidence`.
fn adaptive_iterations(inlier_ratio: f64, confidence: f64) -> usize {
    let good = inlier_ratio.clamp(0.0, 1.0).powi(MIN_POINTS as i32);
    if good >= 1.0 - f64::EPSILON {
        return 1;
    }
    if good <= 0.0 {
        return usize::MAX;
    }
    let n = (1.0 - confidence.clamp(0.0, 1.0 - 1e-12)).ln() / (1.0 - good).ln();
    if n.is_finite() { n.ceil().max(1.0) as usize } else { usize::MAX }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::{Distribution, StandardNormal, UnitSphere};

    const SEEDS: u64 = 200;

    fn random_motion(rng: &mut ChaCha8Rng) -> Isometry3<f64> {
        let axis: [f64; 3] = UnitSphere.sample(rng);
        let angle = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
        let t = Vector3::new(rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5));
        Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_scaled_axis(Vector3::from(axis) * angle))
    }

    fn random_points(rng: &mut ChaCha8Rng, n: usize, scale: f64) -> Vec<Point3<f64>> {
        (0..n)
            .map(|_| {
                Point3::new(
                    rng.random_range(-scale..scale),
                    rng.random_range(-scale..scale),
                    rng.random_range(0.3..0.3 + 2.0 * scale),
                )
            })
            .collect()
    }

    /// Rotation angle between the fit and the truth (radians) and translation error (metres).
    fn errors(m: &RigidMotion, truth: &Isometry3<f64>) -> (f64, f64) {
        (m.rotation.angle_to(&truth.rotation), (m.translation - truth.translation.vector).norm())
    }

    #[test]
    fn kabsch_recovers_random_motions_to_1e_6() {
        for seed in 0..SEEDS {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let truth = random_motion(&mut rng);
            let n = rng.random_range(3..200);
            let src = random_points(&mut rng, n, 0.3);
            let dst: Vec<_> = src.iter().map(|p| truth * p).collect();
            let m = fit_rigid(&src, &dst, None);
            let (dr, dt) = errors(&m, &truth);
            assert!(!m.degenerate, "seed {seed}");
            assert!(dr < 1e-6 && dt < 1e-6, "seed {seed}: rotation error {dr}, translation error {dt}");
            assert!(m.rms_residual < 1e-9, "seed {seed}: rms {}", m.rms_residual);
            assert_eq!(m.inliers, n);
            assert!(m.rotation.w >= 0.0);
        }
    }

    #[test]
    fn weights_select_points_and_weigh_them() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let truth = random_motion(&mut rng);
        let src = random_points(&mut rng, 40, 0.2);
        let mut dst: Vec<_> = src.iter().map(|p| truth * p).collect();
        let mut w = vec![1.0; 40];
        for i in 0..10 {
            dst[i] += Vector3::new(1.0, -2.0, 0.5);
            w[i] = 0.0;
        }
        let m = fit_rigid(&src, &dst, Some(&w));
        let (dr, dt) = errors(&m, &truth);
        assert!(dr < 1e-9 && dt < 1e-9 && m.inliers == 30, "{dr} {dt} {}", m.inliers);
        // Unequal weights on noisy data change the answer (they are not ignored).
        let noisy: Vec<_> = dst.iter().map(|p| p + Vector3::new(rng.random_range(-0.01..0.01), 0.0, 0.0)).collect();
        let w2: Vec<f64> = (0..40).map(|i| if i < 10 { 0.0 } else { 1.0 + i as f64 }).collect();
        let a = fit_rigid(&src, &noisy, Some(&w));
        let b = fit_rigid(&src, &noisy, Some(&w2));
        assert!((a.translation - b.translation).norm() > 1e-6);
    }

    #[test]
    fn reflection_guard_keeps_a_proper_rotation() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // Coplanar points: the classic case where an unguarded SVD can return a reflection.
        for seed in 0..SEEDS {
            let mut rng2 = ChaCha8Rng::seed_from_u64(seed);
            let truth = random_motion(&mut rng2);
            let src: Vec<_> =
                (0..20).map(|_| Point3::new(rng2.random_range(-0.2..0.2), rng2.random_range(-0.2..0.2), 0.5)).collect();
            let dst: Vec<_> = src.iter().map(|p| truth * p).collect();
            let m = fit_rigid(&src, &dst, None);
            let (dr, dt) = errors(&m, &truth);
            assert!(dr < 1e-6 && dt < 1e-6, "seed {seed}: {dr} {dt}");
        }
        // A mirrored target has no rigid explanation; the answer must still be a rotation.
        let src = random_points(&mut rng, 30, 0.3);
        let dst: Vec<_> = src.iter().map(|p| Point3::new(-p.x, p.y, p.z)).collect();
        let m = fit_rigid(&src, &dst, None);
        let r = m.rotation.to_rotation_matrix();
        assert!((r.matrix().determinant() - 1.0).abs() < 1e-9);
        assert!(m.rms_residual > 0.01 && m.rms_residual.is_finite());
    }

    fn with_outliers(
        seed: u64,
        n: usize,
        fraction: f64,
        noise: f64,
    ) -> (Isometry3<f64>, Vec<Point3<f64>>, Vec<Point3<f64>>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let truth = random_motion(&mut rng);
        let src = random_points(&mut rng, n, 0.2);
        let bad = (n as f64 * fraction).round() as usize;
        let dst = src
            .iter()
            .enumerate()
            .map(|(i, p)| {
                if i < bad {
                    // Outliers: moved somewhere else entirely (5–50 cm off).
                    let dir: [f64; 3] = UnitSphere.sample(&mut rng);
                    truth * p + Vector3::from(dir) * rng.random_range(0.05..0.5)
                } else {
                    let e: [f64; 3] = std::array::from_fn(|_| StandardNormal.sample(&mut rng));
                    truth * p + Vector3::from(e) * noise
                }
            })
            .collect();
        (truth, src, dst)
    }

    #[test]
    fn robust_fit_rejects_30_percent_outliers() {
        for seed in 0..SEEDS {
            let (truth, src, dst) = with_outliers(seed, 100, 0.3, 0.0);
            let valid = vec![true; 100];
            let m = fit_rigid_robust(&src, &dst, &valid, &RobustOptions { seed, ..Default::default() });
            let (dr, dt) = errors(&m, &truth);
            assert!(dr < 1e-3 && dt < 1e-3, "seed {seed}: rotation error {dr}, translation error {dt}");
            assert_eq!(m.inliers, 70, "seed {seed}");
            assert!(!m.degenerate && m.rms_residual < 1e-9);
            // The plain fit is visibly pulled off by the same outliers.
            let plain = fit_rigid(&src, &dst, None);
            let (pr, pt) = errors(&plain, &truth);
            assert!(pr > 1e-3 || pt > 1e-3, "seed {seed}: outliers too weak to test anything");
        }
    }

    #[test]
    fn robust_fit_with_noisy_inliers() {
        for seed in 0..SEEDS {
            let (truth, src, dst) = with_outliers(seed, 256, 0.3, 5e-4);
            let m = fit_rigid_robust(&src, &dst, &[true; 256], &RobustOptions { seed, ..Default::default() });
            let (dr, dt) = errors(&m, &truth);
            // Measured over these seeds: at most 9.5e-4 rad and 3.5e-4 m.
            assert!(dr < 2e-3 && dt < 1e-3, "seed {seed}: {dr} {dt}");
            assert!((175..=185).contains(&m.inliers), "seed {seed}: {} inliers", m.inliers);
            assert!(m.rms_residual < 2e-3);
        }
    }

    #[test]
    fn robust_fit_is_deterministic_per_seed() {
        let (_, src, dst) = with_outliers(5, 80, 0.4, 1e-3);
        let valid = vec![true; 80];
        let a = fit_rigid_robust(&src, &dst, &valid, &RobustOptions { seed: 9, ..Default::default() });
        let b = fit_rigid_robust(&src, &dst, &valid, &RobustOptions { seed: 9, ..Default::default() });
        assert_eq!(a, b);
    }

    fn assert_degenerate(m: &RigidMotion, mean_shift: Vector3<f64>, used: usize) {
        assert!(m.degenerate);
        assert_eq!(m.rotation, UnitQuaternion::identity());
        assert!((m.translation - mean_shift).norm() < 1e-12, "{} vs {mean_shift}", m.translation);
        assert!(m.rms_residual.is_finite() && m.translation.iter().all(|x| x.is_finite()));
        assert_eq!(m.inliers, used);
    }

    #[test]
    fn degenerate_input_is_flagged_never_nan() {
        let robust = RobustOptions::default();
        let shift = Vector3::new(0.1, -0.2, 0.05);
        // No point, one point, two points.
        for n in 0..3 {
            let src: Vec<_> = (0..n).map(|i| Point3::new(i as f64, 0.5, 1.0)).collect();
            let dst: Vec<_> = src.iter().map(|p| p + shift).collect();
            let expect = if n == 0 { Vector3::zeros() } else { shift };
            assert_degenerate(&fit_rigid(&src, &dst, None), expect, n);
            assert_degenerate(&fit_rigid_robust(&src, &dst, &vec![true; n], &robust), expect, n);
        }
        // Many points, fewer than three valid.
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let src = random_points(&mut rng, 10, 0.3);
        let dst: Vec<_> = src.iter().map(|p| p + shift).collect();
        let valid: Vec<bool> = (0..10).map(|i| i < 2).collect();
        let w: Vec<f64> = valid.iter().map(|&v| f64::from(u8::from(v))).collect();
        assert_degenerate(&fit_rigid(&src, &dst, Some(&w)), shift, 2);
        assert_degenerate(&fit_rigid_robust(&src, &dst, &valid, &robust), shift, 2);
        // Collinear points, exactly and within f32 rounding, rotated about their line.
        let line: Vec<_> = (0..12).map(|i| Point3::new(0.3 + 0.01 * i as f64, 0.2 + 0.02 * i as f64, 1.0)).collect();
        let f32_line: Vec<_> = line.iter().map(|p| p.map(|x| f64::from(x as f32))).collect();
        let turn = UnitQuaternion::from_scaled_axis(Vector3::new(0.01, 0.02, 0.0).normalize() * 0.7);
        for pts in [&line, &f32_line] {
            let dst: Vec<_> = pts.iter().map(|p| turn * p + shift).collect();
            let m = fit_rigid(pts, &dst, None);
            let mean_shift = dst.iter().zip(pts.iter()).map(|(q, p)| q - p).sum::<Vector3<f64>>() / 12.0;
            assert_degenerate(&m, mean_shift, 12);
            assert_degenerate(&fit_rigid_robust(pts, &dst, &[true; 12], &robust), mean_shift, 12);
        }
        // Coincident points.
        let same = vec![Point3::new(0.1, 0.1, 0.8); 6];
        let dst: Vec<_> = same.iter().map(|p| p + shift).collect();
        assert_degenerate(&fit_rigid(&same, &dst, None), shift, 6);
        // Non-finite coordinates are ignored, not propagated.
        let mut src = random_points(&mut rng, 5, 0.3);
        src[0].x = f64::NAN;
        src[1].y = f64::INFINITY;
        let dst: Vec<_> = src.iter().map(|p| p + shift).collect();
        let m = fit_rigid(&src, &dst, None);
        assert!(m.translation.iter().all(|x| x.is_finite()) && m.inliers == 3 && !m.degenerate);
    }

    fn tracks_from(points: &[Vec<Point3<f64>>], valid: Vec<bool>) -> PointTracks {
        let n = points[0].len();
        let h = points.len();
        let mut xyz = vec![0f32; n * h * 3];
        for (s, pts) in points.iter().enumerate() {
            for (i, p) in pts.iter().enumerate() {
                for k in 0..3 {
                    xyz[(i * h + s) * 3 + k] = p[k] as f32;
                }
            }
        }
        PointTracks { num_points: n, horizon: h, xyz, valid }
    }

    #[test]
    fn step_motions_follow_the_tracks() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let cur = random_points(&mut rng, 32, 0.2);
        let small = |rng: &mut ChaCha8Rng| {
            let axis: [f64; 3] = UnitSphere.sample(rng);
            Isometry3::from_parts(
                Translation3::new(rng.random_range(-0.02..0.02), rng.random_range(-0.02..0.02), 0.01),
                UnitQuaternion::from_scaled_axis(Vector3::from(axis) * 0.05),
            )
        };
        let truths: Vec<_> = (0..6).map(|_| small(&mut rng)).collect();
        let mut steps = Vec::new();
        let mut p = cur.clone();
        for a in &truths {
            p = p.iter().map(|q| a * q).collect();
            steps.push(p.clone());
        }
        let mut valid = vec![true; 32];
        valid[3] = false;
        let mut tracks = tracks_from(&steps, valid);
        // An invalid point may carry anything; it must not disturb the fit.
        tracks.xyz[3 * 6 * 3] = 50.0;
        let current: Vec<f32> =
            cur.iter().flat_map(|p| p.coords.iter().map(|&x| x as f32).collect::<Vec<_>>()).collect();
        for opts in [FitOptions::default(), FitOptions { robust: Some(RobustOptions::default()) }] {
            let motions = fit_step_motions(&current, &tracks, &opts);
            assert_eq!(motions.len(), 6);
            for (m, a) in motions.iter().zip(&truths) {
                let (dr, dt) = errors(m, a);
                // f32 storage of the tracks bounds the accuracy here.
                assert!(dr < 2e-5 && dt < 2e-6, "{dr} {dt}");
                assert_eq!(m.inliers, 31);
            }
        }
    }

    #[test]
    fn fitted_motions_chain_into_end_effector_poses() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        // Points rigidly attached to the gripper: q_t = G_t g.
        let local = random_points(&mut rng, 24, 0.05);
        let g0 = random_motion(&mut rng);
        let mut poses = vec![g0];
        for _ in 0..5 {
            let step = Isometry3::from_parts(
                Translation3::new(0.01, -0.02, 0.005),
                UnitQuaternion::from_euler_angles(0.02, -0.05, 0.1),
            );
            let last = *poses.last().unwrap_or(&g0);
            poses.push(last * step);
        }
        let attached: Vec<Vec<Point3<f64>>> = poses.iter().map(|g| local.iter().map(|p| g * p).collect()).collect();
        let motions: Vec<Isometry3<f64>> =
            attached.windows(2).map(|w| fit_rigid(&w[0], &w[1], None).isometry()).collect();
        let chained = end_effector_poses(&g0, &motions);
        for (got, want) in chained.iter().zip(&poses[1..]) {
            assert!((got.translation.vector - want.translation.vector).norm() < 1e-9);
            assert!(got.rotation.angle_to(&want.rotation) < 1e-9);
        }
        // Tool-frame deltas recover the per-step motion in the gripper frame.
        for d in end_effector_deltas(&g0, &chained, DeltaFrame::Tool) {
            assert!((d.translation - Vector3::new(0.01, -0.02, 0.005)).norm() < 1e-9);
            let (r, p, y) = d.roll_pitch_yaw();
            assert!((r - 0.02).abs() < 1e-9 && (p + 0.05).abs() < 1e-9 && (y - 0.1).abs() < 1e-9);
        }
        // Reference-frame deltas compose back to the poses.
        let mut g = g0;
        for (d, want) in end_effector_deltas(&g0, &chained, DeltaFrame::Reference).iter().zip(&poses[1..]) {
            g = Isometry3::from_parts(
                Translation3::from(g.translation.vector + d.translation),
                d.rotation * g.rotation,
            );
            assert!((g.translation.vector - want.translation.vector).norm() < 1e-9);
            assert!(g.rotation.angle_to(&want.rotation) < 1e-9);
            assert!((d.rotation_vector().norm() - d.rotation.angle()).abs() < 1e-12);
        }
    }

    #[test]
    fn change_frame_conjugates() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let a_cam = random_motion(&mut rng);
        let base_from_cam = random_motion(&mut rng);
        let p_cam = Point3::new(0.1, 0.2, 0.9);
        let a_base = change_frame(&a_cam, &base_from_cam);
        let lhs = a_base * (base_from_cam * p_cam);
        let rhs = base_from_cam * (a_cam * p_cam);
        assert!((lhs - rhs).norm() < 1e-12);
    }

    #[test]
    fn adaptive_iteration_count() {
        assert_eq!(adaptive_iterations(1.0, 0.999), 1);
        assert_eq!(adaptive_iterations(0.0, 0.999), usize::MAX);
        // 70% inliers, 99.9%: log(0.001) / log(1 − 0.343) = 16.4.
        assert_eq!(adaptive_iterations(0.7, 0.999), 17);
    }

    #[test]
    fn three_distinct_samples() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut seen = [0usize; 4];
        for _ in 0..4000 {
            let [a, b, c] = sample_three(&mut rng, 4);
            assert!(a != b && b != c && a != c && a < 4 && b < 4 && c < 4);
            for i in [a, b, c] {
                seen[i] += 1;
            }
        }
        // Uniform: each index in 3/4 of the samples.
        assert!(seen.iter().all(|&s| (2800..3200).contains(&s)), "{seen:?}");
    }
}
