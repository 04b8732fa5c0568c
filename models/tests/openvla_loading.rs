//! Loading OpenVLA / OpenVLA-OFT checkpoints: the real 7B key list (shape-only), the released
//! OFT layout, refusals with clear messages, and request validation.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use a4a_models::checkpoint::Weights;
use a4a_models::nn::llama::LlamaDims;
use a4a_models::policies::openvla::{self, L1RegressionActionHead, Prismatic, PrismaticConfig, ProprioProjector};
use a4a_models::{Family, Image, Instruction, LoadOptions, Observation, Policy, PolicyError, Request};
use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/openvla")
}

/// `config.json` of openvla/openvla-7b as released (spec §3.2; `norm_stats` shortened).
const OPENVLA_7B_CONFIG: &str = r#"{
  "arch_specifier": "no-align+fused-gelu-mlp",
  "architectures": ["OpenVLAForActionPrediction"],
  "hf_llm_id": "meta-llama/Llama-2-7b-hf",
  "image_resize_strategy": "resize-naive",
  "image_sizes": [224, 224],
  "llm_backbone_id": "llama2-7b-pure",
  "llm_max_length": 2048,
  "model_type": "openvla",
  "n_action_bins": 256,
  "norm_stats": {},
  "output_projector_states": false,
  "pad_to_multiple_of": 64,
  "pad_token_id": 32000,
  "text_config": {"model_type": "llama", "pad_token_id": 32000, "torch_dtype": "bfloat16", "vocab_size": 32064},
  "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
  "timm_override_act_layers": [null, null],
  "torch_dtype": "bfloat16",
  "transformers_version": "4.40.1",
  "use_fused_vision_backbone": true,
  "vision_backbone_id": "dinosiglip-vit-so-224px"
}"#;

struct KeyList {
    shapes: Vec<(String, Vec<usize>)>,
    unused: BTreeSet<String>,
    oft_unused: BTreeSet<String>,
}

/// The 982 keys of the 7B checkpoints with shapes and the "unused at inference" column.
fn key_list() -> Result<KeyList> {
    let text = std::fs::read_to_string(fixtures().join("openvla_7b_keys.tsv"))?;
    let mut list = KeyList { shapes: Vec::new(), unused: BTreeSet::new(), oft_unused: BTreeSet::new() };
    for line in text.lines().filter(|l| !l.starts_with('#') && !l.starts_with("key\t") && !l.is_empty()) {
        let cols: Vec<&str> = line.split('\t').collect();
        let shape = cols[1].split('x').map(str::parse).collect::<Result<Vec<usize>, _>>()?;
        match cols.last().copied() {
            Some("yes") => {
                list.unused.insert(cols[0].to_string());
            }
            Some("oft-only-unused") => {
                list.oft_unused.insert(cols[0].to_string());
            }
            _ => {}
        }
        list.shapes.push((cols[0].to_string(), shape));
    }
    Ok(list)
}

#[test]
fn real_7b_shape_only_load_consumes_exactly_the_published_keys() -> Result<()> {
    let keys = key_list()?;
    assert_eq!(keys.shapes.len(), 982);
    let cfg: PrismaticConfig = serde_json::from_str(OPENVLA_7B_CONFIG)?;
    let all: BTreeSet<String> = keys.shapes.iter().map(|(k, _)| k.clone()).collect();
    for oft in [false, true] {
        let w = Weights::shape_only("openvla_7b_keys.tsv", keys.shapes.clone());
        let net = Prismatic::new(&cfg, !oft, w.var_builder(DType::F32, &Device::Cpu))?;
        let consumed = w.consumed();
        let mut skipped: BTreeSet<String> = keys.unused.clone();
        if oft {
            skipped.extend(keys.oft_unused.iter().cloned());
        }
        let expected: BTreeSet<String> = all.difference(&skipped).cloned().collect();
        assert_eq!(consumed, expected, "oft={oft}: consumed keys differ from the key list's used ones");
        // Every key is either read or one of the never-run tensors (last blocks, norm, attn_pool).
        assert!(skipped.iter().all(|k| k.contains("blocks.23.")
            || k.contains("blocks.26.")
            || k.contains(".norm.")
            || k.contains("attn_pool")
            || k == "language_model.lm_head.weight"));
        assert_eq!(
            *net.llm().dims(),
            LlamaDims {
                vocab_size: 32064,
                hidden_size: 4096,
                intermediate_size: 11008,
                num_layers: 32,
                num_heads: 32,
                num_kv_heads: 32,
                head_dim: 128
            }
        );
        assert_eq!(net.num_patches(), 256);
    }
    // The OFT heads at LIBERO size (spec §4.6-4.7).
    let head_keys = [
        ("model.layer_norm1.weight", vec![28672]),
        ("model.layer_norm1.bias", vec![28672]),
        ("model.fc1.weight", vec![4096, 28672]),
        ("model.fc1.bias", vec![4096]),
        ("model.mlp_resnet_blocks.0.ffn.0.weight", vec![4096]),
        ("model.mlp_resnet_blocks.0.ffn.0.bias", vec![4096]),
        ("model.mlp_resnet_blocks.0.ffn.1.weight", vec![4096, 4096]),
        ("model.mlp_resnet_blocks.0.ffn.1.bias", vec![4096]),
        ("model.mlp_resnet_blocks.1.ffn.0.weight", vec![4096]),
        ("model.mlp_resnet_blocks.1.ffn.0.bias", vec![4096]),
        ("model.mlp_resnet_blocks.1.ffn.1.weight", vec![4096, 4096]),
        ("model.mlp_resnet_blocks.1.ffn.1.bias", vec![4096]),
        ("model.layer_norm2.weight", vec![4096]),
        ("model.layer_norm2.bias", vec![4096]),
        ("model.fc2.weight", vec![7, 4096]),
        ("model.fc2.bias", vec![7]),
    ];
    let w = Weights::shape_only("action_head.pt", head_keys.iter().map(|(k, s)| (k.to_string(), s.clone())));
    let head = L1RegressionActionHead::new(4096, w.var_builder(DType::F32, &Device::Cpu))?;
    assert_eq!(head.action_dim(), 7);
    assert_eq!(w.consumed().len(), head_keys.len());
    let proprio_keys = [
        ("fc1.weight", vec![4096, 8]),
        ("fc1.bias", vec![4096]),
        ("fc2.weight", vec![4096, 4096]),
        ("fc2.bias", vec![4096]),
    ];
    let w = Weights::shape_only("proprio.pt", proprio_keys.iter().map(|(k, s)| (k.to_string(), s.clone())));
    assert_eq!(ProprioProjector::new(4096, w.var_builder(DType::F32, &Device::Cpu))?.proprio_dim(), 8);
    Ok(())
}

fn copy_dir(src: &Path, name: &str) -> Result<PathBuf> {
    let dst = std::env::temp_dir().join(format!("a4a-openvla-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dst);
    std::fs::create_dir_all(&dst)?;
    for e in std::fs::read_dir(src)? {
        let e = e?;
        std::fs::copy(e.path(), dst.join(e.file_name()))?;
    }
    Ok(dst)
}

fn load_err(dir: &Path, oft: bool) -> String {
    match openvla::load(dir, &LoadOptions::default(), oft) {
        Ok(_) => panic!("{} loaded", dir.display()),
        Err(e) => e.to_string(),
    }
}

/// Rewrites one tensor of a safetensors file (`None` removes it).
fn edit_safetensors(path: &Path, key: &str, replacement: Option<Tensor>) -> Result<()> {
    let mut tensors = candle_core::safetensors::load(path, &Device::Cpu)?;
    tensors.remove(key).with_context(|| format!("{key} not in {}", path.display()))?;
    if let Some(t) = replacement {
        tensors.insert(key.to_string(), t);
    }
    candle_core::safetensors::save(&tensors, path)?;
    Ok(())
}

#[test]
fn detects_both_families_through_the_generic_loader() -> Result<()> {
    for (name, family, chunk) in [("openvla_tiny", Family::OpenVla, 1), ("oft_tiny", Family::OpenVlaOft, 8)] {
        let dir = fixtures().join(name);
        assert_eq!(a4a_models::policies::detect(&dir)?, family);
        let policy = a4a_models::load(&dir, &LoadOptions::default())?;
        let spec = policy.spec();
        assert_eq!((spec.family, spec.chunk_size, spec.action_dim), (family, chunk, 7));
        assert_eq!(spec.action_names, ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]);
    }
    Ok(())
}

#[test]
fn film_and_diffusion_checkpoints_are_refused_by_name() -> Result<()> {
    let dir = copy_dir(&fixtures().join("oft_tiny"), "film")?;
    std::fs::write(dir.join("vision_backbone--5_checkpoint.pt"), b"")?;
    let err = load_err(&dir, true);
    assert!(err.contains("FiLM") && err.contains("vision_backbone--5_checkpoint.pt"), "{err}");
    std::fs::remove_file(dir.join("vision_backbone--5_checkpoint.pt"))?;
    std::fs::write(dir.join("noisy_action_projector--5_checkpoint.pt"), b"")?;
    let err = load_err(&dir, true);
    assert!(err.contains("diffusion"), "{err}");
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}

#[test]
fn missing_and_misshaped_tensors_name_file_key_and_shapes() -> Result<()> {
    let dir = copy_dir(&fixtures().join("openvla_tiny"), "keys")?;
    let shard = dir.join("model-00002-of-00002.safetensors");
    let key = "language_model.model.layers.1.mlp.up_proj.weight";
    edit_safetensors(&shard, key, None)?;
    let err = load_err(&dir, false);
    assert!(err.contains("missing tensor") && err.contains(key), "{err}");

    let bad = Tensor::zeros((7, 3), DType::F32, &Device::Cpu)?;
    edit_safetensors(&shard, "language_model.model.norm.weight", Some(bad.clone()))?;
    let up = Tensor::zeros((160, 128), DType::F32, &Device::Cpu)?;
    candle_core::safetensors::save(
        &{
            let mut t = candle_core::safetensors::load(&shard, &Device::Cpu)?;
            t.insert(key.into(), up);
            t
        },
        &shard,
    )?;
    let err = load_err(&dir, false);
    assert!(
        err.contains("model-00002-of-00002.safetensors")
            && err.contains("language_model.model.norm.weight")
            && err.contains("[7, 3]")
            && err.contains("[128]"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir)?;

    // The OFT heads come from pickles: the errors name the .pt file.
    let dir = copy_dir(&fixtures().join("oft_tiny"), "pt")?;
    let pt = dir.join("proprio_projector--5_checkpoint.pt");
    std::fs::write(&pt, b"not a pickle")?;
    let err = load_err(&dir, true);
    assert!(err.contains("proprio_projector--5_checkpoint.pt"), "{err}");
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}

#[test]
fn released_pickles_carry_the_ddp_prefix() -> Result<()> {
    let pt = fixtures().join("oft_tiny/action_head--5_checkpoint.pt");
    let tensors: HashMap<String, Tensor> = candle_core::pickle::read_all_with_key(&pt, None)?.into_iter().collect();
    assert!(tensors.keys().all(|k| k.starts_with("module.model.")), "{:?}", tensors.keys());
    assert_eq!(tensors["module.model.fc2.weight"].dtype(), DType::BF16);
    let pt = fixtures().join("oft_tiny/proprio_projector--5_checkpoint.pt");
    let tensors: HashMap<String, Tensor> = candle_core::pickle::read_all_with_key(&pt, None)?.into_iter().collect();
    assert_eq!(tensors["module.fc1.weight"].dtype(), DType::F32);
    Ok(())
}

fn image() -> Result<Image> {
    Ok(Image::rgb8(224, 224, vec![128; 224 * 224 * 3])?)
}

fn invalid_field(err: PolicyError) -> String {
    match err {
        PolicyError::InvalidInput { field, .. } => field,
        other => panic!("expected InvalidInput, got {other}"),
    }
}

#[test]
fn requests_are_validated_with_field_paths() -> Result<()> {
    let policy = openvla::load(&fixtures().join("openvla_tiny"), &LoadOptions::default(), false)?;
    let spec = policy.spec();
    assert_eq!(spec.unnorm_keys, ["bridge_tiny", "fractal_tiny"]);
    assert_eq!(spec.default_unnorm_key, None);
    let obs = Observation {
        images: vec![(openvla::PRIMARY_CAMERA.into(), image()?)],
        instruction: Instruction::Text("close the microwave".into()),
        ..Default::default()
    };
    // Two datasets and no default: the request must pick one, and only a known one.
    let req = Request { observation: obs.clone(), ..Default::default() };
    assert_eq!(invalid_field(policy.prepare(&req).unwrap_err()), "unnorm_key");
    let req = Request { observation: obs.clone(), unnorm_key: Some("nope".into()), ..Default::default() };
    assert_eq!(invalid_field(policy.prepare(&req).unwrap_err()), "unnorm_key");
    let req = Request { observation: obs.clone(), unnorm_key: Some("bridge_tiny".into()), ..Default::default() };
    policy.prepare(&req)?;

    // The load-time default must exist too.
    let opts = LoadOptions { unnorm_key: Some("nope".into()), ..Default::default() };
    let err = openvla::load(&fixtures().join("openvla_tiny"), &opts, false).err().context("loaded")?;
    assert!(err.to_string().contains("nope"), "{err}");

    // Pre-tokenised prompts give the same ids as text.
    let opts = LoadOptions { unnorm_key: Some("fractal_tiny".into()), ..Default::default() };
    let policy = openvla::load(&fixtures().join("openvla_tiny"), &opts, false)?;
    let text_ids = policy.prompt_ids(&obs.instruction)?;
    let ids: Vec<i64> = text_ids[..text_ids.len() - 1].iter().map(|&i| i64::from(i)).collect();
    let tokens = Instruction::Tokens { mask: vec![true; ids.len()], ids };
    assert_eq!(policy.prompt_ids(&tokens)?, text_ids);
    let bad = Instruction::Tokens { ids: vec![1, 100_000], mask: vec![true, true] };
    assert_eq!(invalid_field(policy.prompt_ids(&bad).unwrap_err()), "observation.instruction.tokens[1]");

    // OFT needs both cameras and the state.
    let oft = openvla::load(&fixtures().join("oft_tiny"), &LoadOptions::default(), true)?;
    assert_eq!(oft.spec().default_unnorm_key.as_deref(), Some("libero_tiny_no_noops"));
    let mut obs = Observation {
        images: vec![(openvla::PRIMARY_CAMERA.into(), image()?)],
        state: Some(vec![0.0; 8]),
        instruction: Instruction::Text("stack the cups".into()),
        ..Default::default()
    };
    let req = Request { observation: obs.clone(), ..Default::default() };
    assert_eq!(invalid_field(oft.prepare(&req).unwrap_err()), "observation.images[\"wrist_image\"]");
    obs.images.push((openvla::WRIST_CAMERA.into(), image()?));
    obs.state = Some(vec![0.0; 7]);
    let req = Request { observation: obs.clone(), ..Default::default() };
    assert_eq!(invalid_field(oft.prepare(&req).unwrap_err()), "observation.state");
    obs.state = None;
    let req = Request { observation: obs, ..Default::default() };
    assert_eq!(invalid_field(oft.prepare(&req).unwrap_err()), "observation.state");
    Ok(())
}

#[test]
fn heads_converted_to_safetensors_load_like_the_pickles() -> Result<()> {
    let dir = copy_dir(&fixtures().join("oft_tiny"), "st")?;
    for stem in ["action_head--5_checkpoint", "proprio_projector--5_checkpoint"] {
        let pt = dir.join(format!("{stem}.pt"));
        let tensors: HashMap<String, Tensor> = candle_core::pickle::read_all_with_key(&pt, None)?
            .into_iter()
            .map(|(k, t)| (k.trim_start_matches("module.").to_string(), t))
            .collect();
        candle_core::safetensors::save(&tensors, dir.join(format!("{stem}.safetensors")))?;
    }
    // Both forms present: ambiguous, refused.
    assert!(load_err(&dir, true).contains("several"));
    for stem in ["action_head--5_checkpoint", "proprio_projector--5_checkpoint"] {
        std::fs::remove_file(dir.join(format!("{stem}.pt")))?;
    }
    let converted = openvla::load(&dir, &LoadOptions::default(), true)?;
    let released = openvla::load(&fixtures().join("oft_tiny"), &LoadOptions::default(), true)?;
    let obs = Observation {
        images: vec![(openvla::PRIMARY_CAMERA.into(), image()?), (openvla::WRIST_CAMERA.into(), image()?)],
        state: Some(vec![0.1; 8]),
        instruction: Instruction::Text("stack the cups".into()),
        ..Default::default()
    };
    let req = Request { observation: obs, ..Default::default() };
    let run = |p: &openvla::OpenVla| -> Result<Vec<a4a_models::Output>> {
        let prepared = p.prepare(&req)?;
        Ok(Device::Cpu.with_context(|| p.forward(&[&prepared], &mut a4a_models::NoEvents))?)
    };
    assert_eq!(run(&converted)?, run(&released)?);
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}
