//! π0 / π0.5 in half precision. BF16 against lerobot 0.6.1 run with `dtype="bfloat16"` on the
//! same cases (`fixtures/pi0/cases/<name>.bf16.expected.safetensors`, written by
//! `tests/parity/pi0/make_bf16_cases.py` from the committed F32 inputs); F16, which lerobot does
//! not offer, against F32.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use a4a_models::batch_io::{self, BatchOptions};
use a4a_models::policies::pi0::Pi0Policy;
use a4a_models::{LoadOptions, Output, Policy, Prepared};
use anyhow::{Context, Result, ensure};
use candle_core::{DType, Device, Tensor};

/// a4a BF16 vs lerobot BF16, final actions in robot units. Both run the same ops in the same
/// dtypes (§1.7 layout); what remains is the summation order inside the BF16 matmuls (candle's
/// gemm and oneDNN block the K axis differently), which now and then flips a BF16 rounding — a
/// relative 2^-8 ≈ 4e-3 step of one activation — and ten Euler steps carry it to the actions.
/// How large that alone is, lerobot shows against itself: the same BF16 run on 2 threads
/// instead of 1 moves its actions by 2.2e-4 (π0.5) / 2.7e-4 (π0). Measured here: 3.5e-5
/// (pi05_openpi_layout), 2.4e-4 and 2.7e-4 (π0 cases), 8.0e-4 (pi05_batch2); lerobot's own BF16
/// vs F32 gap is 8e-4..2.1e-3. The bar is 1.5× the worst case; the second check below (closer
/// to lerobot's BF16 than to half the BF16-vs-F32 gap) catches a part left in F32 or rounded
/// where lerobot does not.
const BF16_ACTION_TOL: f32 = 1.2e-3;
/// F16 vs F32 (no reference): F16 has 11 mantissa bits, 8× finer than BF16.
const F16_ACTION_TOL: f32 = 1e-3;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/pi0")
}

fn load(path: &Path) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(path, &Device::Cpu).with_context(|| path.display().to_string())
}

fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    ensure!(a.dims() == b.dims(), "shapes differ: {:?} vs {:?}", a.dims(), b.dims());
    let d = (a.to_dtype(DType::F32)? - b.to_dtype(DType::F32)?)?.abs()?;
    Ok(d.flatten_all()?.max(0)?.to_scalar::<f32>()?)
}

fn model_of(name: &str) -> Result<String> {
    let cases: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(root().join("cases/cases.json"))?)?;
    Ok(cases[name]["model"].as_str().context("case without a model")?.to_string())
}

/// Actions `[B, chunk, dim]` of case `name` with the model loaded in `dtype`.
fn run(name: &str, dtype: DType) -> Result<(Pi0Policy, Tensor)> {
    let opts = LoadOptions { dtype, ..Default::default() };
    let policy = Pi0Policy::load_with(&root().join(model_of(name)?), &opts)?;
    let requests = batch_io::read_requests(
        &root().join(format!("cases/{name}.in.safetensors")),
        &policy,
        &BatchOptions::default(),
    )?;
    let prepared = requests.iter().map(|r| policy.prepare(r)).collect::<a4a_models::Result<Vec<_>>>()?;
    let refs: Vec<&Prepared> = prepared.iter().collect();
    let outputs = Device::Cpu.with_context(|| policy.forward(&refs, &mut a4a_models::NoEvents))?;
    let mut rows = Vec::new();
    for o in &outputs {
        let Output::Actions(a) = o else { anyhow::bail!("not an action chunk") };
        ensure!(a.values.iter().all(|v| v.is_finite()), "{name}: non-finite action in {dtype:?}");
        rows.push(Tensor::from_vec(a.values.clone(), (a.steps, a.dim), &Device::Cpu)?);
    }
    Ok((policy, Tensor::stack(&rows, 0)?))
}

fn check_bf16(name: &str) -> Result<()> {
    let (policy, got) = run(name, DType::BF16)?;
    ensure!(policy.spec().dtype == "bf16", "GetModel would report {:?}", policy.spec().dtype);
    let precision = policy.model().precision();
    ensure!(precision.gemma == DType::BF16 && precision.vision == DType::F32 && precision.heads == DType::F32);
    let want = &load(&root().join(format!("cases/{name}.bf16.expected.safetensors")))?["action"];
    let f32_ref = &load(&root().join(format!("cases/{name}.expected.safetensors")))?["action"];
    let d = max_diff(&got, want)?;
    let gap = max_diff(want, f32_ref)?;
    eprintln!("{name}: bf16 max |Δaction| vs lerobot bf16 {d:.2e} (lerobot bf16 vs f32: {gap:.2e})");
    ensure!(d <= BF16_ACTION_TOL, "{name}: BF16 actions differ from lerobot's BF16 by {d}");
    // A run that stayed in F32 would sit at the BF16-vs-F32 gap, not near lerobot's BF16.
    ensure!(d < gap / 2.0, "{name}: {d} is not clearly closer to lerobot's BF16 than its F32 ({gap})");
    Ok(())
}

#[test]
fn pi0_batch_of_two_in_bf16() -> Result<()> {
    check_bf16("pi0_batch2")
}

#[test]
fn pi05_batch_of_two_in_bf16() -> Result<()> {
    check_bf16("pi05_batch2")
}

#[test]
fn pi0_missing_camera_in_bf16() -> Result<()> {
    check_bf16("pi0_missing_camera")
}

/// F32-stored, not BF16-exact weights: rounded to BF16 at load as lerobot's `load_state_dict`
/// into BF16 parameters does; a pre-tokenised prompt padded in the middle of the batch (fully
/// masked rows in the prefix mask).
#[test]
fn pi05_openpi_layout_in_bf16() -> Result<()> {
    check_bf16("pi05_openpi_layout")
}

/// F16 runs the same layout with its own mask value: padded prompts in a batch of two stay
/// finite and close to F32.
#[test]
fn f16_is_finite_and_close_to_f32() -> Result<()> {
    for name in ["pi05_openpi_layout", "pi0_batch2"] {
        let (policy, got) = run(name, DType::F16)?;
        ensure!(policy.spec().dtype == "f16");
        let (_, f32_run) = run(name, DType::F32)?;
        let d = max_diff(&got, &f32_run)?;
        eprintln!("{name}: f16 max |Δaction| vs f32 {d:.2e}");
        ensure!(d <= F16_ACTION_TOL, "{name}: F16 differs from F32 by {d}");
    }
    Ok(())
}

#[test]
fn other_dtypes_are_refused() {
    let opts = LoadOptions { dtype: DType::U8, ..Default::default() };
    let err = Pi0Policy::load_with(&root().join("pi0_tiny"), &opts).err().map(|e| e.to_string()).unwrap_or_default();
    assert!(err.contains("u8"), "{err}");
}
