//! Real-time chunking against lerobot 0.6.1: `fixtures/rtc/` was produced by
//! `tests/parity/rtc/run.sh`, which runs lerobot's `predict_action_chunk(batch, noise=…,
//! inference_delay=d, prev_chunk_left_over=Y)` on the tiny π0 / π0.5 checkpoints and the
//! inputs of their `*_batch2` cases, for a grid of delays, prefix lengths (some shorter than the
//! delay), guided horizons and every prefix schedule.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use a4a_models::batch_io::{self, BatchOptions};
use a4a_models::policies::pi0::Pi0Policy;
use a4a_models::{ActionSpace, Guidance, Output, Policy, PrefixSchedule, Prepared, Request};
use anyhow::{Context, Result, bail, ensure};
use candle_core::{DType, Device, IndexOp, Tensor};

/// Final actions, model space and robot units, F32.
const ACTION_TOL: f32 = 1e-4;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures")
}

fn load(path: &Path) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(path, &Device::Cpu).with_context(|| path.display().to_string())
}

fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    ensure!(a.dims() == b.dims(), "shapes differ: {:?} vs {:?}", a.dims(), b.dims());
    let d = (a.to_dtype(DType::F32)? - b.to_dtype(DType::F32)?)?;
    Ok(d.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?)
}

fn schedule(name: &str) -> Result<PrefixSchedule> {
    Ok(match name {
        "ZEROS" => PrefixSchedule::Zeros,
        "ONES" => PrefixSchedule::Ones,
        "LINEAR" => PrefixSchedule::Linear,
        "EXP" => PrefixSchedule::Exp,
        other => bail!("unknown schedule {other}"),
    })
}

struct Fixture {
    policy: Pi0Policy,
    requests: Vec<Request>,
    expected: HashMap<String, Tensor>,
    grid: serde_json::Value,
}

fn fixture(kind: &str) -> Result<Fixture> {
    let grid: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(root().join("rtc/cases.json"))?)?;
    let model = grid["models"][kind]["model"].as_str().context("model")?;
    let inputs = grid["models"][kind]["inputs"].as_str().context("inputs")?;
    let policy = Pi0Policy::load(&root().join("pi0").join(model), None, &Device::Cpu)?;
    let requests = batch_io::read_requests(&root().join("pi0/cases").join(inputs), &policy, &BatchOptions::default())?;
    let expected = load(&root().join(format!("rtc/{kind}.safetensors")))?;
    Ok(Fixture { policy, requests, expected, grid })
}

/// Guidance of batch row `b` for a case of the grid: a slice of the previous chunk.
fn guidance(f: &Fixture, case: &serde_json::Value, b: usize, space: ActionSpace) -> Result<Guidance> {
    let num = |k: &str| case[k].as_u64().map(|v| v as usize).with_context(|| format!("case field {k}"));
    let (offset, rows) = (num("offset")?, num("rows")?);
    let previous = f.expected["previous"].i((b, offset..offset + rows))?;
    let mut prefix: Vec<f32> = previous.flatten_all()?.to_vec1()?;
    if space == ActionSpace::Robot {
        prefix = robot_units(&f.policy, &prefix)?;
    }
    Ok(Guidance {
        prefix,
        rows,
        space,
        delay: num("delay")?,
        horizon: num("horizon")?,
        schedule: schedule(case["schedule"].as_str().context("schedule")?)?,
        max_guidance_weight: f.grid["max_guidance_weight"].as_f64().context("beta")? as f32,
    })
}

/// Normalised actions in robot units, with the checkpoint's MEAN_STD action statistics (what a
/// client holds of an earlier chunk).
fn robot_units(policy: &Pi0Policy, model: &[f32]) -> Result<Vec<f32>> {
    let dim = policy.spec().action_dim;
    let stats = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fixtures/pi0/pi0_tiny/policy_postprocessor_step_0_unnormalizer_processor.safetensors");
    let stats = load(&stats)?;
    let mean: Vec<f32> = stats["action.mean"].to_vec1()?;
    let std: Vec<f32> = stats["action.std"].to_vec1()?;
    ensure!(mean.len() == dim);
    Ok(model.chunks(dim).flat_map(|r| r.iter().zip(&mean).zip(&std).map(|((x, m), s)| x * s + m)).collect())
}

fn run(policy: &Pi0Policy, prepared: &[&Prepared]) -> Result<Tensor> {
    let inputs = policy.batch_inputs(prepared)?;
    let dim = policy.spec().action_dim;
    Ok(policy.run(&inputs)?.narrow(2, 0, dim)?)
}

fn check(kind: &str) -> Result<()> {
    Device::Cpu.with_context(|| check_inner(kind))
}

fn check_inner(kind: &str) -> Result<()> {
    let f = fixture(kind)?;
    let plain: Vec<Prepared> = f.requests.iter().map(|r| f.policy.prepare(r)).collect::<a4a_models::Result<_>>()?;
    let got = run(&f.policy, &plain.iter().collect::<Vec<_>>())?;
    let d = max_diff(&got, &f.expected["plain_normalized"])?;
    ensure!(d < ACTION_TOL, "{kind} plain: max |Δ| {d}");
    let cases = f.grid["cases"].as_array().context("cases")?;
    ensure!(cases.len() >= 6);
    for case in cases {
        let name = case["name"].as_str().context("name")?;
        let mut prepared = Vec::new();
        for (b, req) in f.requests.iter().enumerate() {
            let mut req = req.clone();
            req.guidance = Some(guidance(&f, case, b, ActionSpace::Model)?);
            prepared.push(f.policy.prepare(&req)?);
        }
        let refs: Vec<&Prepared> = prepared.iter().collect();
        let got = run(&f.policy, &refs)?;
        let want = &f.expected[&format!("{name}.actions_normalized")];
        let d = max_diff(&got, want)?;
        ensure!(d < ACTION_TOL, "{kind} {name}: model-space max |Δ| {d}");
        // The chunk the client receives, in robot units.
        let outputs = f.policy.forward(&refs, &mut a4a_models::NoEvents)?;
        let mut rows = Vec::new();
        for o in &outputs {
            let Output::Actions(a) = o else { bail!("not an action chunk") };
            rows.push(Tensor::from_vec(a.values.clone(), (a.steps, a.dim), &Device::Cpu)?);
        }
        let d = max_diff(&Tensor::stack(&rows, 0)?, &f.expected[&format!("{name}.action")])?;
        ensure!(d < ACTION_TOL, "{kind} {name}: robot-unit max |Δ| {d}");
        // Guidance makes a difference the fixture can see.
        let moved = max_diff(want, &f.expected["plain_normalized"])?;
        ensure!(moved > 100.0 * ACTION_TOL, "{kind} {name}: guided equals plain ({moved})");
    }
    Ok(())
}

#[test]
fn pi0_guided_chunks_match_lerobot() -> Result<()> {
    check("pi0")
}

#[test]
fn pi05_guided_chunks_match_lerobot() -> Result<()> {
    check("pi05")
}

/// A batch that mixes a guided row, an unguided row and a differently guided row gives each
/// row what it gets alone; a prefix in robot units is normalised back to the same target.
#[test]
fn mixed_batch_equals_singles() -> Result<()> {
    Device::Cpu.with_context(|| {
        let f = fixture("pi0")?;
        let cases = f.grid["cases"].as_array().context("cases")?;
        let mut a = f.requests[0].clone();
        a.guidance = Some(guidance(&f, &cases[0], 0, ActionSpace::Robot)?);
        let b = f.requests[1].clone();
        let mut c = f.requests[0].clone();
        c.guidance = Some(guidance(&f, &cases[3], 0, ActionSpace::Model)?);
        let reqs = [a, b, c];
        let prepared: Vec<Prepared> = reqs.iter().map(|r| f.policy.prepare(r)).collect::<a4a_models::Result<_>>()?;
        let batch = run(&f.policy, &prepared.iter().collect::<Vec<_>>())?;
        for (i, p) in prepared.iter().enumerate() {
            let single = run(&f.policy, &[p])?;
            let d = max_diff(&batch.i(i..i + 1)?, &single)?;
            ensure!(d < 1e-5, "row {i}: batch vs single {d}");
        }
        let name = cases[0]["name"].as_str().context("name")?;
        let want = f.expected[&format!("{name}.actions_normalized")].i(0..1)?;
        let d = max_diff(&batch.i(0..1)?, &want)?;
        ensure!(d < ACTION_TOL, "robot-unit prefix: max |Δ| {d}");
        Ok(())
    })
}

/// Guidance is refused with the field named when its shape does not fit the model.
#[test]
fn malformed_guidance_is_refused_with_the_field() -> Result<()> {
    let f = fixture("pi0")?;
    let cases = f.grid["cases"].as_array().context("cases")?;
    let mut req = f.requests[0].clone();
    let mut g = guidance(&f, &cases[0], 0, ActionSpace::Model)?;
    g.prefix.pop();
    req.guidance = Some(g.clone());
    let err = f.policy.prepare(&req).expect_err("short prefix refused").to_string();
    ensure!(err.contains("guidance.prefix"), "{err}");
    g.prefix.push(f32::NAN);
    req.guidance = Some(g);
    let err = f.policy.prepare(&req).expect_err("NaN refused").to_string();
    ensure!(err.contains("guidance.prefix["), "{err}");
    Ok(())
}
