//! Stage-one (affordance) Octo against octo's Flax modules: the case in `fixtures/affordance/`
//! comes from `tests/parity/affordance/make_octo_fixtures.py` (octo's `OctoModule` with the
//! `points` tokenizer and the `points` diffusion head, `predict_action` with the JAX draws
//! replayed as explicit noise). Inputs go through the offline runner's reader.

use std::path::{Path, PathBuf};

use a4a_models::batch_io::{self, BatchOptions};
use a4a_models::policies::octo;
use a4a_models::{Family, LoadOptions, Output, PointTracks, Policy, Prepared, Stage};
use anyhow::{Context, Result, bail, ensure};
use candle_core::{DType, Device, Tensor};

/// Tracks and normalised residuals (20 reverse steps, the first ×31.6 amplified).
const TOL: f32 = 1e-4;
/// Transformer features.
const FEATURE_TOL: f32 = 1e-4;
const N: usize = 4;
const H: usize = 2;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/affordance")
}

fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    ensure!(a.elem_count() == b.elem_count(), "sizes differ: {:?} vs {:?}", a.dims(), b.dims());
    let (a, b) = (a.to_dtype(DType::F32)?.flatten_all()?, b.to_dtype(DType::F32)?.flatten_all()?);
    Ok((a - b)?.abs()?.max(0)?.to_scalar::<f32>()?)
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

#[test]
fn octo_stage_one_matches_the_flax_reference() -> Result<()> {
    let policy = octo::load(&root().join("octo_stage1"), &LoadOptions::default())?;
    let spec = policy.spec();
    assert_eq!((spec.family, spec.stage), (Family::Octo, Stage::Affordance));
    assert_eq!(spec.noise_shape.as_deref(), Some([21, H, N * 3].as_slice()));
    let aff = spec.affordance.as_ref().context("no affordance spec")?;
    assert_eq!((aff.num_points, aff.horizon), (N, H));

    let requests =
        batch_io::read_requests(&root().join("cases/octo_stage1.in.safetensors"), &policy, &BatchOptions::default())?;
    let expected = candle_core::safetensors::load(root().join("cases/octo_stage1.expected.safetensors"), &Device::Cpu)?;
    let want = |k: &str| expected.get(k).with_context(|| format!("no {k}"));
    let prepared: Vec<Prepared> = requests.iter().map(|r| policy.prepare(r)).collect::<a4a_models::Result<_>>()?;
    let refs: Vec<&Prepared> = prepared.iter().collect();
    let (outputs, diag) = Device::Cpu.with_context(|| policy.forward_detailed(&refs))?;
    let d = max_diff(&diag.readout, want("readout")?)?;
    assert!(d < FEATURE_TOL, "readout embedding differs by {d}");
    let residuals = Tensor::new(diag.normalized.concat(), &Device::Cpu)?;
    let d = max_diff(&residuals, want("residuals")?)?;
    assert!(d < TOL, "normalised residuals differ by {d}");
    let out = tracks(outputs)?;
    let all: Vec<f32> = out.iter().flat_map(|t| t.xyz.iter().copied()).collect();
    let d = max_diff(&Tensor::new(all, &Device::Cpu)?, want("tracks")?)?;
    assert!(d < TOL, "tracks differ by {d}");
    let valid: Vec<u8> = out.iter().flat_map(|t| t.valid.iter().map(|&v| u8::from(v))).collect();
    assert_eq!(valid, want("tracks_valid")?.flatten_all()?.to_vec1::<u8>()?);

    // The point token matters: moving one query point moves the readout.
    let mut moved = requests[0].clone();
    if let Some(q) = moved.points.as_mut() {
        q.xyz[0] += 0.1;
    }
    let moved = policy.prepare(&moved)?;
    let (_, diag_moved) = Device::Cpu.with_context(|| policy.forward_detailed(&[&moved]))?;
    let d = max_diff(&diag_moved.readout, &diag.readout.narrow(0, 0, 1)?)?;
    assert!(d > 1e-3, "the readout ignores the point state (moved by {d})");

    // A batch of two equals two singles.
    for (i, p) in prepared.iter().enumerate() {
        let single = tracks(Device::Cpu.with_context(|| policy.forward(&[p], &mut a4a_models::NoEvents))?)?;
        let d = max_diff(
            &Tensor::new(single[0].xyz.clone(), &Device::Cpu)?,
            &Tensor::new(out[i].xyz.clone(), &Device::Cpu)?,
        )?;
        assert!(d < 1e-5, "item {i} alone differs from its batch by {d}");
    }
    Ok(())
}

#[test]
fn octo_stage_one_rejects_stage_two_noise_and_missing_points() -> Result<()> {
    let policy = octo::load(&root().join("octo_stage1"), &LoadOptions::default())?;
    let requests =
        batch_io::read_requests(&root().join("cases/octo_stage1.in.safetensors"), &policy, &BatchOptions::default())?;
    let mut req = requests[0].clone();
    if let Some(n) = req.sampling.noise.as_mut() {
        n.shape = vec![21, 4, 7];
        n.values = vec![0.0; 21 * 28];
    }
    let err = policy.prepare(&req).err().context("stage-two noise must fail")?.to_string();
    assert!(err.starts_with("sampling.noise.shape:"), "{err}");
    let mut req = requests[0].clone();
    req.points = None;
    let err = policy.prepare(&req).err().context("missing points must fail")?.to_string();
    assert!(err.starts_with("query:"), "{err}");
    Ok(())
}
