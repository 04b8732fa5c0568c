//! Stage-one (affordance) π0 / π0.5 against lerobot 0.6.1: the cases in `fixtures/affordance/`
//! come from `tests/parity/affordance/run.sh` (lerobot's own network with the point interfaces,
//! `predict_action_chunk(noise=…)`, constant-velocity decoding). Inputs go through the offline
//! runner's reader, as `a4a-server predict` runs them; intermediates are compared first.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use a4a_models::batch_io::{self, BatchOptions};
use a4a_models::policies::pi0::Pi0Policy;
use a4a_models::{Family, Output, PointTracks, Policy, Prepared, Request, Stage};
use anyhow::{Context, Result, bail, ensure};
use candle_core::{DType, Device, Tensor};

/// Tracks and normalised residuals, F32 on both sides.
const TOL: f32 = 1e-4;
const N: usize = 8;
const C: usize = 2;
const H: usize = 4;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/affordance")
}

fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    ensure!(a.dims() == b.dims(), "shapes differ: {:?} vs {:?}", a.dims(), b.dims());
    let (a, b) = (a.to_dtype(DType::F32)?, b.to_dtype(DType::F32)?);
    Ok((a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?)
}

struct Case {
    policy: Pi0Policy,
    requests: Vec<Request>,
    expected: HashMap<String, Tensor>,
}

fn case(variant: &str) -> Result<Case> {
    let name = format!("{variant}_stage1");
    let policy = Pi0Policy::load(&root().join(&name), None, &Device::Cpu)?;
    let requests = batch_io::read_requests(
        &root().join(format!("cases/{name}.in.safetensors")),
        &policy,
        &BatchOptions::default(),
    )?;
    let expected =
        candle_core::safetensors::load(root().join(format!("cases/{name}.expected.safetensors")), &Device::Cpu)?;
    Ok(Case { policy, requests, expected })
}

impl Case {
    fn prepared(&self) -> Result<Vec<Prepared>> {
        Ok(self.requests.iter().map(|r| self.policy.prepare(r)).collect::<a4a_models::Result<Vec<_>>>()?)
    }

    fn want(&self, key: &str) -> Result<&Tensor> {
        self.expected.get(key).with_context(|| format!("expected file has no {key}"))
    }
}

fn tracks(outputs: Vec<Output>) -> Result<Vec<PointTracks>> {
    outputs
        .into_iter()
        .map(|o| match o {
            Output::Tracks(t) => Ok(t),
            other => bail!("expected tracks, got {other:?}"),
        })
        .collect()
}

fn stacked(tracks: &[PointTracks]) -> Result<Tensor> {
    let values: Vec<f32> = tracks.iter().flat_map(|t| t.xyz.iter().copied()).collect();
    Ok(Tensor::from_vec(values, (tracks.len(), N, tracks[0].horizon, 3), &Device::Cpu)?)
}

fn check_variant(variant: &str, family: Family) -> Result<()> {
    let c = case(variant)?;
    let spec = c.policy.spec();
    assert_eq!((spec.family, spec.stage), (family, Stage::Affordance));
    let aff = spec.affordance.as_ref().context("no affordance spec")?;
    assert_eq!((aff.num_points, aff.context_frames, aff.horizon), (N, C, H));
    assert_eq!(spec.noise_shape.as_deref(), Some([H, N * 3].as_slice()));
    assert_eq!(spec.state_dim, None, "stage one takes no robot state");

    let prepared = c.prepared()?;
    let refs: Vec<&Prepared> = prepared.iter().collect();
    let inputs = c.policy.batch_inputs(&refs)?;
    // The prompt: the Rust tokenizer and template against the reference's tokens.
    let want_tokens = c.want("lang_tokens")?.to_dtype(DType::U32)?;
    let got = inputs.tokens.to_dtype(DType::U32)?;
    let len = got.dim(1)?;
    assert_eq!(got.to_vec2::<u32>()?, want_tokens.narrow(1, 0, len)?.to_vec2::<u32>()?, "{variant}: prompt tokens");
    // The point state where the network reads it: the state slot (π0) or the prefix token (π0.5).
    let state = match family {
        Family::Pi0 => inputs.state.as_ref(),
        _ => inputs.points.as_ref(),
    };
    let d = max_diff(state.context("no point state")?, c.want("point_state")?)?;
    assert!(d < 1e-6, "{variant}: point state differs by {d}");

    let residuals = Device::Cpu.with_context(|| c.policy.run(&inputs))?;
    let d = max_diff(&residuals, c.want("residuals")?)?;
    assert!(d < TOL, "{variant}: normalised residuals differ by {d}");

    let out = tracks(Device::Cpu.with_context(|| c.policy.forward(&refs, &mut a4a_models::NoEvents))?)?;
    let d = max_diff(&stacked(&out)?, c.want("tracks")?)?;
    assert!(d < TOL, "{variant}: tracks differ by {d}");
    let want_valid: Vec<Vec<u8>> = c.want("tracks_valid")?.to_vec2()?;
    for (t, v) in out.iter().zip(&want_valid) {
        assert_eq!(t.valid, v.iter().map(|&b| b != 0).collect::<Vec<_>>());
    }

    // A batch of two equals two singles.
    for (i, p) in prepared.iter().enumerate() {
        let single = tracks(Device::Cpu.with_context(|| c.policy.forward(&[p], &mut a4a_models::NoEvents))?)?;
        let d = max_diff(&stacked(&single)?, &stacked(&out[i..i + 1])?)?;
        assert!(d < 1e-5, "{variant}: item {i} alone differs from its batch by {d}");
    }
    Ok(())
}

#[test]
fn pi0_stage_one_matches_lerobot() -> Result<()> {
    check_variant("pi0", Family::Pi0)
}

#[test]
fn pi05_stage_one_matches_lerobot() -> Result<()> {
    check_variant("pi05", Family::Pi05)
}

#[test]
fn shorter_horizon_is_a_prefix_and_noise_shape_is_checked() -> Result<()> {
    let c = case("pi0")?;
    let mut req = c.requests[0].clone();
    let full = tracks(batch_io::run_requests(&c.policy, std::slice::from_ref(&req))?)?;
    req.points.as_mut().context("points")?.horizon = 2;
    let short = tracks(batch_io::run_requests(&c.policy, std::slice::from_ref(&req))?)?;
    assert_eq!(short[0].horizon, 2);
    for n in 0..N {
        assert_eq!(&short[0].xyz[n * 6..n * 6 + 6], &full[0].xyz[n * H * 3..n * H * 3 + 6]);
    }
    // Noise of the stage-two shape is refused with the field path.
    let mut req = c.requests[0].clone();
    if let Some(noise) = req.sampling.noise.as_mut() {
        noise.shape = vec![50, 32];
        noise.values = vec![0.0; 50 * 32];
    }
    let err = c.policy.prepare(&req).err().context("wrong noise must fail")?.to_string();
    assert!(err.starts_with("sampling.noise.shape:"), "{err}");
    // Without query points the request is not an affordance request.
    let mut req = c.requests[0].clone();
    req.points = None;
    let err = c.policy.prepare(&req).err().context("missing points must fail")?.to_string();
    assert!(err.starts_with("query:"), "{err}");
    Ok(())
}

#[test]
fn stage_one_tensors_must_match_the_a4a_block() -> Result<()> {
    let scratch = std::env::temp_dir().join(format!("a4a-aff-pi0-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&scratch);
    std::fs::create_dir_all(&scratch)?;
    for e in std::fs::read_dir(root().join("pi0_stage1"))? {
        let e = e?;
        std::fs::copy(e.path(), scratch.join(e.file_name()))?;
    }
    let mut config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(scratch.join("config.json"))?)?;
    config["a4a"]["num_points"] = serde_json::Value::from(N + 1);
    std::fs::write(scratch.join("config.json"), config.to_string())?;
    let err = Pi0Policy::load(&scratch, None, &Device::Cpu).err().context("must fail")?.to_string();
    assert!(err.contains("model.safetensors") && err.contains("has shape [8, 24], expected [8, 27]"), "{err}");
    // Without the block, the point interfaces are tensors a stage-two π0 does not know.
    config.as_object_mut().context("object")?.remove("a4a");
    std::fs::write(scratch.join("config.json"), config.to_string())?;
    let err = Pi0Policy::load(&scratch, None, &Device::Cpu).err().context("must fail")?.to_string();
    assert!(err.contains("missing tensor") || err.contains("does not use"), "{err}");
    std::fs::remove_dir_all(&scratch).ok();
    Ok(())
}
