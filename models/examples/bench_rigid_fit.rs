//! Benchmark of the per-step rigid fit of predicted tracks (`geometry::fit_step_motions`):
//! 256 points × 16 steps, plain and robust, with 0% and 30% outlier points.
//!
//! `cargo run --release -p a4a-models --example bench_rigid_fit [REPEATS]`

use std::time::Instant;

use a4a_models::PointTracks;
use a4a_models::geometry::{FitOptions, RobustOptions, fit_step_motions};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const POINTS: usize = 256;
const STEPS: usize = 16;
const DEFAULT_REPEATS: usize = 500;
/// Inlier noise of the synthetic predictions, metres.
const NOISE: f64 = 5e-4;

fn tracks(seed: u64, outliers: f64) -> (Vec<f32>, PointTracks) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut p: Vec<Point3<f64>> = (0..POINTS)
        .map(|_| Point3::new(rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1), rng.random_range(0.5..0.7)))
        .collect();
    let current: Vec<f32> = p.iter().flat_map(|q| [q.x as f32, q.y as f32, q.z as f32]).collect();
    let mut xyz = vec![0f32; POINTS * STEPS * 3];
    for s in 0..STEPS {
        let a = Isometry3::from_parts(
            Translation3::new(0.005, -0.003, 0.002),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.01, 0.02, -0.015)),
        );
        for (i, q) in p.iter_mut().enumerate() {
            *q = a * *q;
            let mut out = *q + Vector3::from_fn(|_, _| rng.random_range(-NOISE..NOISE));
            if (i as f64) < outliers * POINTS as f64 {
                out += Vector3::from_fn(|_, _| rng.random_range(-0.2..0.2));
            }
            for k in 0..3 {
                xyz[(i * STEPS + s) * 3 + k] = out[k] as f32;
            }
        }
    }
    (current, PointTracks { num_points: POINTS, horizon: STEPS, xyz, valid: vec![true; POINTS] })
}

fn main() {
    let repeats: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(DEFAULT_REPEATS);
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!("rigid fit, {POINTS} points x {STEPS} steps, {repeats} repeats, loadavg {}", load.trim());
    println!("| fit | outliers | median (us) | p90 (us) | mean inliers/step |");
    println!("|---|---|---|---|---|");
    for outliers in [0.0, 0.3] {
        let (current, t) = tracks(7, outliers);
        for (name, opts) in [
            ("least squares", FitOptions::default()),
            ("robust (RANSAC)", FitOptions { robust: Some(RobustOptions::default()) }),
        ] {
            let mut times = Vec::with_capacity(repeats);
            let mut inliers = 0usize;
            for _ in 0..repeats {
                let t0 = Instant::now();
                let m = fit_step_motions(&current, &t, &opts);
                times.push(t0.elapsed().as_secs_f64() * 1e6);
                inliers = m.iter().map(|m| m.inliers).sum::<usize>();
            }
            times.sort_by(f64::total_cmp);
            let (median, p90) = (times[repeats / 2], times[repeats * 9 / 10]);
            println!(
                "| {name} | {:.0}% | {median:.0} | {p90:.0} | {:.1} |",
                outliers * 100.0,
                inliers as f64 / STEPS as f64
            );
        }
    }
}
