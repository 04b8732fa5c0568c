//! Octo against the reference implementation: fixtures/octo/cases/*, made by
//! tests/parity/octo/make_fixtures.sh from octo's Flax modules on the tiny random checkpoint
//! fixtures/octo/octo_tiny (published directory layout, read as it is).
//!
//! Tolerance: 1e-4 absolute on the T5 hidden states, the readout embedding, the score network's
//! first eps, and the final actions both normalised and un-normalised; the attention mask must
//! match exactly.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use a4a_models::batch_io::{self, BatchOptions};
use a4a_models::policies::octo::{self, OctoPolicy};
use a4a_models::{Instruction, LoadOptions, Output, Policy, Prepared};
use anyhow::{Context, Result};
use candle_core::{Device, Tensor};

const TOL: f32 = 1e-4;
const CASES: [&str; 6] = ["lang_single", "lang_batch", "primary_only", "goal_only", "steps10", "wrist_masked_history"];

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/octo")
}

fn policy() -> Result<OctoPolicy> {
    Ok(octo::load(&fixtures().join("octo_tiny"), &LoadOptions::default())?)
}

struct Case {
    expected: HashMap<String, Tensor>,
    opts: BatchOptions,
    inputs: PathBuf,
}

fn case(name: &str) -> Result<Case> {
    let dir = fixtures().join("cases");
    let exp_path = dir.join(format!("{name}.expected.safetensors"));
    let bytes = std::fs::read(&exp_path)?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)?;
    let meta = meta.metadata().clone().unwrap_or_default();
    let info: serde_json::Value = serde_json::from_str(meta.get("case").context("no `case` metadata")?)?;
    let opts = BatchOptions {
        unnorm_key: info["unnorm_key"].as_str().map(str::to_string),
        num_steps: info["num_steps"].as_u64().map(|n| n as usize),
        ..Default::default()
    };
    let expected = candle_core::safetensors::load(&exp_path, &Device::Cpu)?;
    Ok(Case { expected, opts, inputs: dir.join(format!("{name}.inputs.safetensors")) })
}

fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    anyhow::ensure!(a.dims() == b.dims(), "shapes {:?} vs {:?}", a.dims(), b.dims());
    Ok((a.to_dtype(candle_core::DType::F32)? - b.to_dtype(candle_core::DType::F32)?)?
        .abs()?
        .flatten_all()?
        .max(0)?
        .to_scalar::<f32>()?)
}

fn actions(outputs: &[Output]) -> Result<Tensor> {
    let mut rows = Vec::new();
    for o in outputs {
        let Output::Actions(a) = o else { anyhow::bail!("not an action chunk") };
        rows.push(Tensor::from_vec(a.values.clone(), (a.steps, a.dim), &Device::Cpu)?);
    }
    Ok(Tensor::stack(&rows, 0)?)
}

#[test]
fn matches_the_reference_on_every_case() -> Result<()> {
    let policy = policy()?;
    for name in CASES {
        let c = case(name)?;
        let requests = batch_io::read_requests(&c.inputs, &policy, &c.opts)?;
        let prepared: Vec<Prepared> = requests.iter().map(|r| policy.prepare(r)).collect::<a4a_models::Result<_>>()?;
        let batch: Vec<&Prepared> = prepared.iter().collect();
        let (outputs, diag) = Device::Cpu.with_context(|| policy.forward_detailed(&batch))?;
        let e = &c.expected;

        // Tokenisation of the text instructions.
        for (i, r) in requests.iter().enumerate() {
            if let Instruction::Text(t) = &r.observation.instruction
                && !t.is_empty()
            {
                let (ids, mask) = policy.tokenize(t)?;
                let want_ids: Vec<i64> = e["input_ids"].get(i)?.to_vec1()?;
                let want_mask: Vec<u8> = e["input_mask"].get(i)?.to_vec1()?;
                assert_eq!(ids.iter().map(|&v| i64::from(v)).collect::<Vec<_>>(), want_ids, "{name}[{i}] ids");
                assert_eq!(mask, want_mask, "{name}[{i}] mask");
            }
        }
        assert_eq!(
            diag.attention_mask.to_vec3::<u8>()?,
            e["attention_mask"].to_vec3::<u8>()?,
            "{name}: attention mask"
        );
        let normalized: Vec<f32> = diag.normalized.concat();
        let normalized = Tensor::from_vec(normalized, e["action_normalized"].dims(), &Device::Cpu)?;
        let got = [
            ("t5_hidden", max_diff(&diag.text_hidden, &e["t5_hidden"])?),
            ("readout", max_diff(&diag.readout, &e["readout"])?),
            ("eps_first_step", max_diff(&diag.eps_first_step, &e["eps_first_step"])?),
            ("action_normalized", max_diff(&normalized, &e["action_normalized"])?),
            ("action", max_diff(&actions(&outputs)?, &e["action"])?),
        ];
        println!("{name}: {got:?}");
        for (what, d) in got {
            assert!(d <= TOL, "{name}: {what} differs by {d}");
        }
        // The offline runner's path (prepare + batching by key) gives the same actions.
        let runner = Device::Cpu.with_context(|| batch_io::run_requests(&policy, &requests))?;
        let d = max_diff(&actions(&runner)?, &e["action"]).context(name)?;
        assert!(d <= TOL, "{name}: runner actions differ by {d}");
    }
    Ok(())
}

#[test]
fn a_batch_of_n_equals_n_singles() -> Result<()> {
    let policy = policy()?;
    let c = case("lang_batch")?;
    let requests = batch_io::read_requests(&c.inputs, &policy, &c.opts)?;
    let prepared: Vec<Prepared> = requests.iter().map(|r| policy.prepare(r)).collect::<a4a_models::Result<_>>()?;
    let all =
        Device::Cpu.with_context(|| policy.forward(&prepared.iter().collect::<Vec<_>>(), &mut a4a_models::NoEvents))?;
    for (i, p) in prepared.iter().enumerate() {
        let one = Device::Cpu.with_context(|| policy.forward(&[p], &mut a4a_models::NoEvents))?;
        let d = max_diff(&actions(&one)?, &actions(&all[i..=i])?)?;
        assert!(d <= 1e-5, "item {i}: single vs batch differ by {d}");
    }
    Ok(())
}
