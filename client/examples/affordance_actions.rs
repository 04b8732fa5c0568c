//! End-effector delta actions from a stage-one (affordance) model: ask for the future tracks of
//! points on the gripper or the grasped object with one fitted rigid motion per step, then use
//! the A4A premise that such points move with the end effector, `A_t = G_{t+1} G_t⁻¹`, to roll
//! the gripper pose forward from the current one (`G_{t+1} = A_t G_t`) and print the delta
//! actions `[dx, dy, dz, droll, dpitch, dyaw]` between consecutive poses.
//!
//! ```sh
//! cargo run --release -p a4a-server -- serve --model pi0_stage1=fixtures/affordance/pi0_stage1 &
//! cargo run --release -p a4a-client --example affordance_actions -- --model pi0_stage1 \
//!     --pose 0.45,0.0,0.30,0,0,0 --camera-to-base 0.5,0,0.6,3.1416,0,1.5708
//! ```
//!
//! Points come from `--points` (N·C·3 comma-separated metres in the model's frame, oldest frame
//! first) or, for a demonstration, from a small grid around the gripper; cameras get `--image
//! NAME=FILE` (JPEG/PNG) or a grey frame of the model's size. Motions are fitted in the points'
//! frame; `--camera-to-base` (the camera pose in the robot base frame, x,y,z,roll,pitch,yaw)
//! expresses them in the base frame (`T A T⁻¹`), where `--pose` is given.

use a4a_client::{AffordanceOptions, Client, Observation, PointQuery};
use anyhow::{Context, bail, ensure};
use clap::Parser;
use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion};

#[derive(Parser)]
struct Args {
    /// Server endpoint.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    endpoint: String,
    /// A stage-one model (default: the first affordance model the server lists).
    #[arg(long)]
    model: Option<String>,
    /// Current end-effector pose in the base frame: x,y,z (m), roll,pitch,yaw (rad).
    #[arg(long, value_delimiter = ',', default_values_t = [0.45, 0.0, 0.3, 0.0, 0.0, 0.0])]
    pose: Vec<f64>,
    /// Camera pose in the base frame (x,y,z,roll,pitch,yaw); without it base = camera frame.
    #[arg(long, value_delimiter = ',')]
    camera_to_base: Option<Vec<f64>>,
    /// Query points, N·C·3 values in the model's frame (default: a grid around the gripper).
    #[arg(long, value_delimiter = ',')]
    points: Option<Vec<f32>>,
    /// Camera images, NAME=FILE (JPEG or PNG); missing cameras get a grey frame.
    #[arg(long)]
    image: Vec<String>,
    /// Instruction.
    #[arg(long, default_value = "open the drawer")]
    instruction: String,
    /// Plain least squares instead of the robust (RANSAC) fit.
    #[arg(long)]
    least_squares: bool,
    /// Seed of the model's sampler.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn isometry(v: &[f64]) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::new(v[0], v[1], v[2]), UnitQuaternion::from_euler_angles(v[3], v[4], v[5]))
}

fn motion(m: &a4a_client::RigidMotion) -> Isometry3<f64> {
    let [w, x, y, z] = m.rotation.map(f64::from);
    let t = m.translation.map(f64::from);
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    )
}

/// `n` points on a 2 cm grid around the gripper, in the points' frame, static over `c` frames.
fn grid(n: usize, c: usize, gripper_in_points: &Isometry3<f64>) -> Vec<f32> {
    let side = (n as f64).sqrt().ceil() as usize;
    (0..n)
        .flat_map(|i| {
            let local = Point3::new(0.02 * (i % side) as f64 - 0.01 * side as f64, 0.02 * (i / side) as f64, 0.0);
            let p = gripper_in_points * local;
            std::iter::repeat_n([p.x as f32, p.y as f32, p.z as f32], c).flatten()
        })
        .collect()
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    ensure!(args.pose.len() == 6, "--pose takes x,y,z,roll,pitch,yaw");
    ensure!(args.camera_to_base.as_ref().is_none_or(|v| v.len() == 6), "--camera-to-base takes x,y,z,roll,pitch,yaw");
    let client = Client::connect(args.endpoint.clone()).await.context("connecting")?;
    let info = match &args.model {
        Some(name) => client.model_info(name).await?,
        None => client
            .list_models()
            .await?
            .into_iter()
            .find(|m| m.affordance.is_some())
            .context("the server lists no affordance (stage-one) model")?,
    };
    let aff = info.affordance.clone().with_context(|| format!("{} is not a stage-one model", info.name))?;
    let (n, c) = (aff.num_points as usize, aff.context_frames as usize);
    let base_from_points = args.camera_to_base.as_deref().map_or_else(Isometry3::identity, isometry);
    let g0 = isometry(&args.pose);

    let xyz = match args.points {
        Some(p) => p,
        None => grid(n, c, &(base_from_points.inverse() * g0)),
    };
    ensure!(xyz.len() == n * c * 3, "--points: {} values, the model takes {n} x {c} x 3", xyz.len());
    let mut obs = Observation::new().instruction(args.instruction.clone());
    for cam in &info.cameras {
        let file = args.image.iter().find_map(|s| s.strip_prefix(&format!("{}=", cam.name)));
        obs = match file {
            Some(path) => {
                let bytes = std::fs::read(path).with_context(|| format!("reading {path}"))?;
                if path.ends_with(".png") {
                    obs.png(cam.name.clone(), bytes)
                } else {
                    obs.jpeg(cam.name.clone(), bytes)
                }
            }
            None => {
                obs.rgb8(cam.name.clone(), cam.width, cam.height, vec![128u8; (cam.width * cam.height * 3) as usize])
            }
        };
    }
    for s in &args.image {
        if !info.cameras.iter().any(|cam| s.starts_with(&format!("{}=", cam.name))) {
            bail!("--image {s}: the model reads {:?}", info.cameras.iter().map(|c| &c.name).collect::<Vec<_>>());
        }
    }

    let options = AffordanceOptions { seed: Some(args.seed), ..AffordanceOptions::fitted(!args.least_squares) };
    let out = client.predict_affordance(&info.name, obs, PointQuery::new(n, c, xyz)?, &options).await?;
    println!(
        "{}: {} points x {} steps in frame {:?}, inference {} us",
        info.name, out.tracks.num_points, out.tracks.horizon, aff.frame, out.timing.inference_us
    );
    println!("step |      dx       dy       dz |  droll  dpitch    dyaw | inliers  rms (mm) | pose x y z");
    let mut g = g0;
    for (h, m) in out.motions.iter().enumerate() {
        // The points' motion in the base frame is the end-effector displacement.
        let a = base_from_points * motion(m) * base_from_points.inverse();
        let next = a * g;
        let dp = next.translation.vector - g.translation.vector;
        let (r, p, y) = (next.rotation * g.rotation.inverse()).euler_angles();
        let flag = if m.degenerate { "  (degenerate: too few / collinear points)" } else { "" };
        println!(
            "{h:>4} | {:>8.4} {:>8.4} {:>8.4} | {r:>6.3} {p:>7.3} {y:>7.3} | {:>7} {:>9.2} | {:.3} {:.3} {:.3}{flag}",
            dp.x,
            dp.y,
            dp.z,
            m.inliers,
            m.rms_residual * 1000.0,
            next.translation.x,
            next.translation.y,
            next.translation.z
        );
        g = next;
    }
    Ok(())
}
