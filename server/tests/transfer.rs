//! `a4a-server transfer` on the stage-one fixtures: the stage-two directory it writes loads in
//! a4a as a native stage-two model and runs, matching the reference's outputs on the same
//! directory (recorded by `tests/parity/affordance/run.sh`, which also loads it in the reference:
//! lerobot's `from_pretrained`, the OpenVLA reference networks). Also `predict` on stage one.

use std::path::{Path, PathBuf};
use std::process::Command;

use a4a_models::batch_io::{self, BatchOptions};
use a4a_models::{Family, Image, Instruction, LoadOptions, Observation, Output, Request, Stage};
use anyhow::{Context, Result, bail, ensure};
use candle_core::Device;
use serde_json::Value;

/// Actions must match the reference this closely (float32 on both sides).
const TOL: f32 = 1e-4;
/// Octo after transfer runs a freshly initialised, untrained diffusion head: its eps is far
/// from the noise and the first reverse step scales it by 1/sqrt(1 - 0.999) = 31.6 before the
/// clip, so 20 float32 steps drift further (measured 1.1e-4, robot units with std up to 2).
const UNTRAINED_OCTO_TOL: f32 = 5e-4;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/affordance").join(name)
}

/// A scratch path under the temp dir, removed when dropped (also when a test fails).
struct Scratch(PathBuf);

impl Scratch {
    fn new(tag: &str) -> Scratch {
        let path = std::env::temp_dir().join(format!("a4a-transfer-it-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&path);
        Scratch(path)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0).or_else(|_| std::fs::remove_file(&self.0));
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

fn transfer(name: &str, tag: &str) -> Result<Scratch> {
    let out = Scratch::new(tag);
    let status = Command::new(env!("CARGO_BIN_EXE_a4a-server"))
        .args(["transfer", "--from"])
        .arg(fixture(name))
        .arg("--to")
        .arg(&*out)
        .env("RUST_LOG", "warn")
        .status()?;
    ensure!(status.success(), "transfer failed: {status}");
    Ok(out)
}

fn image(name: &str, case: &str) -> Result<Image> {
    let tensors = candle_core::safetensors::load(fixture("cases").join(format!("{case}.safetensors")), &Device::Cpu)?;
    let t = tensors.get(name).with_context(|| format!("no image {name}"))?;
    let (h, w, _) = t.dims3()?;
    Ok(Image::rgb8(h, w, t.flatten_all()?.to_vec1::<u8>()?)?)
}

/// Runs the recorded stage-two case of `name` on the transferred directory `out`.
fn check_stage_two(name: &str, out: &Path) -> Result<()> {
    let cases: Value = serde_json::from_str(&std::fs::read_to_string(fixture("cases").join(format!("{name}.json")))?)?;
    let case = &cases["stage2"];
    let policy = a4a_models::load(out, &LoadOptions::default())?;
    let spec = policy.spec();
    assert_eq!((spec.family, spec.stage), (Family::OpenVla, Stage::Action));
    assert!(spec.affordance.is_none());
    let req = Request {
        observation: Observation {
            images: vec![("image".into(), image(case["image"].as_str().context("image")?, name)?)],
            instruction: Instruction::Text(case["instruction"].as_str().context("instruction")?.into()),
            ..Default::default()
        },
        unnorm_key: case["unnorm_key"].as_str().map(str::to_string),
        ..Default::default()
    };
    let prepared = policy.prepare(&req)?;
    let out = Device::Cpu.with_context(|| policy.forward(&[&prepared], &mut a4a_models::NoEvents))?;
    let Some(Output::Actions(a)) = out.first() else { bail!("expected an action chunk, got {out:?}") };
    let want_tokens: Vec<i64> =
        case["action_tokens"].as_array().context("tokens")?.iter().filter_map(Value::as_i64).collect();
    assert_eq!(a.tokens.as_deref(), Some(want_tokens.as_slice()), "{name}: stage-two action tokens");
    let want: Vec<f32> =
        case["action"].as_array().context("action")?.iter().filter_map(Value::as_f64).map(|v| v as f32).collect();
    let d = a.values.iter().zip(&want).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
    assert!(d < TOL, "{name}: stage-two actions differ by {d}");
    Ok(())
}

#[test]
fn transferred_openvla_serves_as_stage_two() -> Result<()> {
    let out = transfer("openvla_stage1", "openvla")?;
    let config: Value = serde_json::from_str(&std::fs::read_to_string(out.join("config.json"))?)?;
    assert!(config.get("a4a").is_none());
    check_stage_two("openvla_stage1", &out)?;
    Ok(())
}

#[test]
fn transferred_oft_is_the_backbone_without_point_interfaces() -> Result<()> {
    let out = transfer("oft_stage1", "oft")?;
    let mut names: Vec<String> =
        std::fs::read_dir(&out)?.filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    assert!(!names.iter().any(|n| n.starts_with("point_projector--") || n.starts_with("residual_head--")), "{names:?}");
    assert!(names.contains(&"dataset_statistics.json".to_string()) && names.contains(&"tokenizer.json".to_string()));
    // OFT's finetuning adds the proprio projector and action head; until then it is an OpenVLA.
    check_stage_two("oft_stage1", &out)?;
    Ok(())
}

/// Loads the transferred directory `out` as a `family` action model, runs the recorded
/// `<name>.stage2` batch and returns the largest |Δaction| against the reference's.
fn stage_two_action_diff(out: &Path, name: &str, family: Family, opts: &BatchOptions) -> Result<f32> {
    let policy = a4a_models::load(out, &LoadOptions::default())?;
    assert_eq!((policy.spec().family, policy.spec().stage), (family, Stage::Action));
    let cases = fixture("cases");
    let requests =
        batch_io::read_requests(&cases.join(format!("{name}.stage2.in.safetensors")), policy.as_ref(), opts)?;
    let outputs = Device::Cpu.with_context(|| batch_io::run_requests(policy.as_ref(), &requests))?;
    let expected =
        candle_core::safetensors::load(cases.join(format!("{name}.stage2.expected.safetensors")), &Device::Cpu)?;
    let want: Vec<f32> = expected.get("action").context("action")?.flatten_all()?.to_vec1()?;
    let got: Vec<f32> = outputs
        .iter()
        .map(|o| match o {
            Output::Actions(a) => Ok(a.values.clone()),
            other => bail!("expected actions, got {other:?}"),
        })
        .collect::<Result<Vec<_>>>()?
        .concat();
    assert_eq!(got.len(), want.len());
    Ok(got.iter().zip(&want).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max))
}

/// π0 / π0.5: lerobot's pipeline on the transferred directory (fresh interfaces from seed 0).
fn check_lerobot(variant: &str, family: Family) -> Result<()> {
    let name = format!("{variant}_stage1");
    let out = transfer(&name, variant)?;
    let d = stage_two_action_diff(&out, &name, family, &BatchOptions::default())?;
    assert!(d < TOL, "{name}: stage-two actions differ from lerobot's by {d}");
    Ok(())
}

#[test]
fn transferred_pi0_serves_as_stage_two() -> Result<()> {
    check_lerobot("pi0", Family::Pi0)
}

#[test]
fn transferred_pi05_serves_as_stage_two() -> Result<()> {
    check_lerobot("pi05", Family::Pi05)
}

/// Octo: the transferred Flax tree (fresh `heads_action` from seed 0) serves as stage two and
/// matches octo's sampling on the same checkpoint.
#[test]
fn transferred_octo_serves_as_stage_two() -> Result<()> {
    let out = transfer("octo_stage1", "octo")?;
    let opts = BatchOptions { unnorm_key: Some("bridge_dataset".into()), ..Default::default() };
    let d = stage_two_action_diff(&out, "octo_stage1", Family::Octo, &opts)?;
    assert!(d < UNTRAINED_OCTO_TOL, "octo stage-two actions differ from octo's by {d}");
    Ok(())
}

/// The offline runner on a stage-one case writes the reference's tracks.
#[test]
fn predict_writes_tracks_for_stage_one() -> Result<()> {
    let out = Scratch::new("predict.safetensors");
    let cases = fixture("cases");
    let status = Command::new(env!("CARGO_BIN_EXE_a4a-server"))
        .args(["predict", "--model"])
        .arg(fixture("pi0_stage1"))
        .arg("--inputs")
        .arg(cases.join("pi0_stage1.in.safetensors"))
        .arg("--out")
        .arg(&*out)
        .env("RUST_LOG", "warn")
        .status()?;
    ensure!(status.success(), "predict failed: {status}");
    let got = candle_core::safetensors::load(&*out, &Device::Cpu)?;
    let want = candle_core::safetensors::load(cases.join("pi0_stage1.expected.safetensors"), &Device::Cpu)?;
    for key in ["tracks", "tracks_valid"] {
        let (g, w) = (got.get(key).context("output")?, want.get(key).context("expected")?);
        assert_eq!(g.dims(), w.dims(), "{key}");
        let d = (g.to_dtype(candle_core::DType::F32)? - w.to_dtype(candle_core::DType::F32)?)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f32>()?;
        assert!(d < TOL, "{key} differs by {d}");
    }
    Ok(())
}

#[test]
fn transfer_refuses_stage_two_directories() -> Result<()> {
    let out = Scratch::new("refuse");
    let from = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/openvla/openvla_tiny");
    let output = Command::new(env!("CARGO_BIN_EXE_a4a-server"))
        .args(["transfer", "--from"])
        .arg(&from)
        .arg("--to")
        .arg(&*out)
        .output()?;
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("no `a4a` block"), "{stderr}");
    assert!(!out.exists(), "nothing is written for a refused transfer");
    Ok(())
}
