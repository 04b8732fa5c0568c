//! Loading LeRobot π0 / π0.5 directories: the real-size key lists (shape-only, no weights),
//! key vintages, shards, and the errors for broken checkpoints and bad requests.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use a4a_models::checkpoint::{Weights, read_json};
use a4a_models::policies::pi0::{Config, Pi0Model, Pi0Policy};
use a4a_models::{Image, Instruction, Noise, Output, Policy, PolicyError, Prepared, Request};
use anyhow::{Context, Result, ensure};
use candle_core::{DType, Device, Tensor};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/pi0")
}

/// Keys inference never reads (both lm_heads, the prefix LM's final norm) — the only ones the
/// loader may leave unconsumed.
const UNUSED: [&str; 3] = [
    "model.paligemma_with_expert.paligemma.lm_head.weight",
    "model.paligemma_with_expert.gemma_expert.lm_head.weight",
    "model.paligemma_with_expert.paligemma.model.language_model.norm.weight",
];
const EMBED: &str = "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";

fn key_list(kind: &str) -> Result<Vec<(String, Vec<usize>)>> {
    let text = std::fs::read_to_string(root().join(format!("keys_{kind}.tsv")))?;
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
        .map(|l| {
            let (key, shape) = l.split_once('\t').context("no tab")?;
            Ok((key.to_string(), serde_json::from_str(shape)?))
        })
        .collect()
}

fn tiny_config(kind: &str) -> Result<Config> {
    Ok(read_json(&root().join(format!("{kind}_tiny/config.json")))?)
}

#[test]
fn real_size_key_lists_are_exactly_what_the_loader_consumes() -> Result<()> {
    for kind in ["pi0", "pi05"] {
        let keys = key_list(kind)?;
        let weights = Weights::shape_only(format!("keys_{kind}.tsv"), keys.clone());
        let model = Pi0Model::load(&tiny_config(kind)?, &weights, &Device::Cpu)?;
        let want: BTreeSet<String> =
            keys.iter().map(|(k, _)| k.clone()).filter(|k| !UNUSED.contains(&k.as_str())).collect();
        let got = weights.consumed();
        ensure!(
            got == want,
            "{kind}: consumed but not listed {:?}; listed but not consumed {:?}",
            got.difference(&want).collect::<Vec<_>>(),
            want.difference(&got).collect::<Vec<_>>()
        );
        let (v, l, e) = (model.vision_config(), model.vlm_config(), model.expert_config());
        ensure!(
            (v.hidden_size, v.num_hidden_layers, v.num_attention_heads, v.intermediate_size) == (1152, 27, 16, 4304)
        );
        ensure!(v.num_patches() == 256);
        ensure!((l.hidden_size, l.num_hidden_layers, l.num_attention_heads, l.num_key_value_heads) == (2048, 18, 8, 1));
        ensure!((e.hidden_size, e.num_hidden_layers, e.intermediate_size) == (1024, 18, 4096));
        ensure!(e.adarms_cond_dim == (kind == "pi05").then_some(1024), "{kind}: adaRMS");
        ensure!(model.vocab_size() == 257_152);
    }
    Ok(())
}

#[test]
fn openpi_key_vintage_fills_embed_tokens_from_lm_head() -> Result<()> {
    for kind in ["pi0", "pi05"] {
        let keys: Vec<(String, Vec<usize>)> = key_list(kind)?
            .into_iter()
            .filter(|(k, _)| k != EMBED)
            .map(|(k, s)| (k.strip_prefix("model.").unwrap_or(&k).to_string(), s))
            .collect();
        let weights = Weights::shape_only("openpi.safetensors", keys);
        Pi0Model::load(&tiny_config(kind)?, &weights, &Device::Cpu)?;
        ensure!(
            weights.consumed().contains("paligemma_with_expert.paligemma.lm_head.weight"),
            "{kind}: lm_head unused"
        );
    }
    Ok(())
}

/// A copy of `pi0_tiny` whose weights `edit` rewrites; returns the directory.
fn edited_copy(tag: &str, edit: impl FnOnce(&mut HashMap<String, Tensor>) -> Result<()>) -> Result<PathBuf> {
    let src = root().join("pi0_tiny");
    let dir = std::env::temp_dir().join(format!("a4a-pi0-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    for entry in std::fs::read_dir(&src)? {
        let entry = entry?;
        std::fs::copy(entry.path(), dir.join(entry.file_name()))?;
    }
    let mut tensors = candle_core::safetensors::load(src.join("model.safetensors"), &Device::Cpu)?;
    edit(&mut tensors)?;
    candle_core::safetensors::save(&tensors, dir.join("model.safetensors"))?;
    Ok(dir)
}

fn load_err(dir: &Path) -> String {
    match Pi0Policy::load(dir, None, &Device::Cpu) {
        Ok(_) => "loaded".into(),
        Err(e) => e.to_string(),
    }
}

#[test]
fn broken_checkpoints_are_errors_that_name_file_key_and_shapes() -> Result<()> {
    let key = "model.action_out_proj.bias";
    let dir = edited_copy("missing", |t| {
        t.remove(key);
        Ok(())
    })?;
    let err = load_err(&dir);
    ensure!(err.contains("model.safetensors") && err.contains(key) && err.contains("missing"), "{err}");
    std::fs::remove_dir_all(&dir)?;

    let key = "model.state_proj.weight";
    let dir = edited_copy("shape", |t| {
        let w = t.remove(key).context("no state_proj")?;
        t.insert(key.into(), w.narrow(1, 0, 16)?.contiguous()?);
        Ok(())
    })?;
    let err = load_err(&dir);
    ensure!(err.contains("model.safetensors") && err.contains(key), "{err}");
    ensure!(err.contains("[8, 16]") && err.contains("[8, 32]"), "{err}");
    std::fs::remove_dir_all(&dir)?;

    let dir = edited_copy("extra", |t| {
        t.insert("model.extra_head.weight".into(), Tensor::zeros(3, DType::F32, &Device::Cpu)?);
        Ok(())
    })?;
    let err = load_err(&dir);
    ensure!(err.contains("model.extra_head.weight") && err.contains("does not use"), "{err}");
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}

fn request(policy: &Pi0Policy) -> Request {
    let mut req = Request::default();
    let img = Image::rgb8(224, 224, vec![128; 224 * 224 * 3]).expect("valid image");
    req.observation.images.push((policy.spec().cameras[0].name.clone(), img));
    req.observation.state = Some(vec![0.1; policy.spec().state_dim.unwrap_or(0)]);
    req.observation.instruction = Instruction::Text("pick up the red block".into());
    req.sampling.seed = Some(3);
    req
}

fn field_of(r: a4a_models::Result<Prepared>) -> String {
    match r {
        Err(PolicyError::InvalidInput { field, .. }) => field,
        Err(e) => format!("other error: {e}"),
        Ok(_) => "accepted".into(),
    }
}

#[test]
fn bad_requests_name_the_field() -> Result<()> {
    let policy = Pi0Policy::load(&root().join("pi0_tiny"), None, &Device::Cpu)?;
    ensure!(field_of(policy.prepare(&request(&policy))) == "accepted");

    let mut r = request(&policy);
    r.observation.state = Some(vec![0.0; 3]);
    ensure!(field_of(policy.prepare(&r)) == "observation.state");

    let mut r = request(&policy);
    r.observation.images.clear();
    ensure!(field_of(policy.prepare(&r)) == "observation.images");

    let mut r = request(&policy);
    r.observation.images[0].0 = "front".into();
    ensure!(field_of(policy.prepare(&r)) == "observation.images[\"front\"]");

    let mut r = request(&policy);
    r.sampling.noise = Some(Noise { shape: vec![50, 7], values: vec![0.0; 350] });
    ensure!(field_of(policy.prepare(&r)) == "sampling.noise.shape");

    let mut r = request(&policy);
    r.observation.instruction = Instruction::Tokens { ids: vec![2, 100_000], mask: vec![true, true] };
    ensure!(field_of(policy.prepare(&r)) == "observation.instruction.tokens[1]");

    let mut r = request(&policy);
    r.sampling.num_steps = Some(0);
    ensure!(field_of(policy.prepare(&r)) == "sampling.num_steps");
    Ok(())
}

fn run_one(policy: &Pi0Policy, req: &Request) -> Result<Vec<f32>> {
    let p = policy.prepare(req)?;
    let out = Device::Cpu.with_context(|| policy.forward(&[&p], &mut a4a_models::NoEvents))?;
    match out.into_iter().next() {
        Some(Output::Actions(a)) => Ok(a.values),
        _ => anyhow::bail!("no action chunk"),
    }
}

#[test]
fn sharded_checkpoint_equals_single_file_and_seeds_are_reproducible() -> Result<()> {
    let single = Pi0Policy::load(&root().join("pi0_tiny"), None, &Device::Cpu)?;
    let dir = edited_copy("sharded", |_| Ok(()))?;
    let tensors = candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu)?;
    std::fs::remove_file(dir.join("model.safetensors"))?;
    let mut shards: [HashMap<String, Tensor>; 2] = Default::default();
    let mut weight_map = serde_json::Map::new();
    for (i, (k, t)) in tensors.into_iter().enumerate() {
        let file = format!("model-0000{}-of-00002.safetensors", i % 2 + 1);
        weight_map.insert(k.clone(), file.into());
        shards[i % 2].insert(k, t);
    }
    for (i, s) in shards.iter().enumerate() {
        candle_core::safetensors::save(s, dir.join(format!("model-0000{}-of-00002.safetensors", i + 1)))?;
    }
    let index = serde_json::json!({ "metadata": {}, "weight_map": weight_map });
    std::fs::write(dir.join("model.safetensors.index.json"), index.to_string())?;
    let sharded = Pi0Policy::load(&dir, None, &Device::Cpu)?;
    std::fs::remove_dir_all(&dir)?;

    let req = request(&single);
    let a = run_one(&single, &req)?;
    ensure!(a == run_one(&sharded, &req)?, "sharded and single-file checkpoints disagree");
    ensure!(a == run_one(&single, &req)?, "same seed, different actions");
    let mut other = req.clone();
    other.sampling.seed = Some(4);
    ensure!(a != run_one(&single, &other)?, "different seeds, same actions");
    Ok(())
}

#[test]
fn load_dispatches_on_config_type() -> Result<()> {
    for (dir, family) in [("pi0_tiny", a4a_models::Family::Pi0), ("pi05_tiny", a4a_models::Family::Pi05)] {
        let policy = a4a_models::load(&root().join(dir), &a4a_models::LoadOptions::default())?;
        let spec = policy.spec();
        ensure!(spec.family == family && spec.action_dim == 7 && spec.chunk_size == 50);
        ensure!(spec.noise_shape == Some(vec![50, 32]) && spec.num_steps == Some(10) && spec.normalized);
        let names: Vec<&str> = spec.cameras.iter().map(|c| c.name.as_str()).collect();
        ensure!(names == ["image", "wrist_image"], "camera order {names:?}");
    }
    Ok(())
}
