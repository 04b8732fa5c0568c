//! `a4a-server predict` on the π0 / π0.5 parity cases: the runner's OUT must match lerobot's
//! actions, and `--seed` must make runs without explicit noise reproducible.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result, ensure};
use candle_core::{Device, Tensor};

const ACTION_TOL: f32 = 1e-4;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/pi0")
}

fn predict(model: &Path, inputs: &Path, out: &Path, extra: &[&str]) -> Result<HashMap<String, Tensor>> {
    let status = Command::new(env!("CARGO_BIN_EXE_a4a-server"))
        .arg("predict")
        .arg("--model")
        .arg(model)
        .arg("--inputs")
        .arg(inputs)
        .arg("--out")
        .arg(out)
        .args(extra)
        .env("RUST_LOG", "warn")
        .status()?;
    ensure!(status.success(), "a4a-server predict failed: {status}");
    Ok(candle_core::safetensors::load(out, &Device::Cpu)?)
}

fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    ensure!(a.dims() == b.dims(), "shapes {:?} vs {:?}", a.dims(), b.dims());
    Ok((a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?)
}

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("a4a-predict-{}-{name}", std::process::id()))
}

#[test]
fn runner_matches_lerobot_on_every_case() -> Result<()> {
    let cases: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures().join("cases/cases.json"))?)?;
    for (name, case) in cases.as_object().context("cases.json is not an object")? {
        let model = fixtures().join(case["model"].as_str().context("no model")?);
        let out_path = tmp(name);
        let out = predict(&model, &fixtures().join(format!("cases/{name}.in.safetensors")), &out_path, &[])?;
        std::fs::remove_file(&out_path).ok();
        let want = candle_core::safetensors::load(
            fixtures().join(format!("cases/{name}.expected.safetensors")),
            &Device::Cpu,
        )?;
        let d = max_diff(&out["action"], &want["action"])?;
        ensure!(d <= ACTION_TOL, "{name}: runner actions differ from lerobot by {d}");
    }
    Ok(())
}

#[test]
fn seed_makes_sampled_noise_reproducible() -> Result<()> {
    // The pre-tokenised case carries no metadata, so dropping `noise` loses nothing else.
    let name = "pi05_openpi_layout";
    let mut inputs =
        candle_core::safetensors::load(fixtures().join(format!("cases/{name}.in.safetensors")), &Device::Cpu)?;
    inputs.remove("noise").context("case without noise")?;
    let in_path = tmp("seed-in.safetensors");
    candle_core::safetensors::save(&inputs, &in_path)?;
    let model = fixtures().join(name);
    let run = |seed: &str, tag: &str| -> Result<Tensor> {
        let out = tmp(tag);
        let t = predict(&model, &in_path, &out, &["--seed", seed])?;
        std::fs::remove_file(&out).ok();
        t.get("action").cloned().context("no action in OUT")
    };
    let (a, b, c) = (run("7", "a")?, run("7", "b")?, run("8", "c")?);
    std::fs::remove_file(&in_path).ok();
    ensure!(max_diff(&a, &b)? == 0.0, "same seed, different actions");
    ensure!(max_diff(&a, &c)? > 1e-3, "different seeds, same actions");
    Ok(())
}

/// `--dtype bf16` reaches the model: the runner's OUT matches lerobot run in bfloat16 (the bar
/// of `models/tests/pi0_bf16.rs`, where it is justified).
#[test]
fn runner_in_bf16_matches_lerobot_in_bf16() -> Result<()> {
    let name = "pi0_batch2";
    let out_path = tmp("bf16");
    let inputs = fixtures().join(format!("cases/{name}.in.safetensors"));
    let out = predict(&fixtures().join("pi0_tiny"), &inputs, &out_path, &["--dtype", "bf16", "--device", "cpu"])?;
    std::fs::remove_file(&out_path).ok();
    let want = candle_core::safetensors::load(
        fixtures().join(format!("cases/{name}.bf16.expected.safetensors")),
        &Device::Cpu,
    )?;
    let d = max_diff(&out["action"], &want["action"])?;
    ensure!(d <= 1.2e-3, "{name}: bf16 runner actions differ from lerobot's bf16 by {d}");
    Ok(())
}

/// A dtype or device the runner cannot use is refused before anything runs, naming the value.
#[test]
fn runner_refuses_unknown_dtypes_and_devices() -> Result<()> {
    let inputs = fixtures().join("cases/pi0_batch2.in.safetensors");
    for (flag, value) in [("--dtype", "int8"), ("--device", "tpu")] {
        let out = Command::new(env!("CARGO_BIN_EXE_a4a-server"))
            .args(["predict", "--model"])
            .arg(fixtures().join("pi0_tiny"))
            .arg("--inputs")
            .arg(&inputs)
            .arg("--out")
            .arg(tmp("refused"))
            .args([flag, value])
            .output()?;
        let stderr = String::from_utf8_lossy(&out.stderr);
        ensure!(!out.status.success() && stderr.contains(value), "{flag} {value}: {stderr}");
    }
    Ok(())
}
