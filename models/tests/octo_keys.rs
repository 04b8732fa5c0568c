//! The loader against octo-small-1.5's real parameter tree (366 leaves, shapes from flax
//! eval_shape of the released config, fixtures/octo/octo_small_1_5_params.tsv) without any
//! weights, and its errors on missing, mis-shaped, unused and corrupt parameters.

use std::path::{Path, PathBuf};

use a4a_models::checkpoint::Weights;
use a4a_models::policies::octo::{self, DirConfig, Settings};
use a4a_models::{LoadOptions, Policy};
use anyhow::{Context, Result};
use candle_core::Device;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/octo")
}

/// Parameter path and shape of every leaf.
type Leaves = Vec<(String, Vec<usize>)>;

fn small() -> Result<(Settings, Leaves)> {
    let cfg = fixtures().join("octo_small_1_5_config.json");
    let settings = DirConfig::read(&cfg)?.settings(&cfg)?;
    let tsv = std::fs::read_to_string(fixtures().join("octo_small_1_5_params.tsv"))?;
    let mut leaves = Vec::new();
    for line in tsv.lines().filter(|l| !l.starts_with('#')) {
        let mut cols = line.split('\t');
        let path = cols.next().context("path")?.replace('/', ".");
        let shape = cols.next().context("shape")?.split(',').map(str::parse).collect::<Result<Vec<usize>, _>>()?;
        leaves.push((path, shape));
    }
    Ok((settings, leaves))
}

fn build(settings: &Settings, leaves: Leaves) -> a4a_models::Result<()> {
    let w = Weights::shape_only("octo_small_1_5_params.tsv", leaves);
    octo::build_model(settings, &w, Path::new("octo_small_1_5_params.tsv"), &Device::Cpu).map(|_| ())
}

#[test]
fn loads_the_real_octo_small_tree() -> Result<()> {
    let (settings, leaves) = small()?;
    assert_eq!(leaves.len(), 366);
    let params: usize = leaves.iter().map(|(_, s)| s.iter().product::<usize>()).sum();
    assert_eq!(params, 136_670_604);
    let w = Weights::shape_only("octo_small_1_5_params.tsv", leaves);
    let model = octo::build_model(&settings, &w, Path::new("tsv"), &Device::Cpu)?;
    assert_eq!(w.consumed().len(), 366, "every leaf is used");
    assert_eq!((model.image_tokens(0), model.image_tokens(1), model.text_tokens()), (256, 64, 16));
    assert_eq!(model.t5_vocab(), 32128);
    assert_eq!(settings.window, 2);
    Ok(())
}

#[test]
fn errors_name_the_parameter_path() -> Result<()> {
    let (settings, leaves) = small()?;
    let missing = "octo_transformer.obs_wrist_projection.kernel";
    let err = build(&settings, leaves.iter().filter(|(k, _)| k != missing).cloned().collect()).unwrap_err().to_string();
    assert!(err.contains(missing) && err.contains("missing"), "{err}");

    let key = "heads_action.diffusion_model.reverse_network.Dense_0.kernel";
    let reshaped: Vec<_> = leaves
        .iter()
        .map(|(k, s)| if k == key { (k.clone(), vec![445, 256]) } else { (k.clone(), s.clone()) })
        .collect();
    let err = build(&settings, reshaped).unwrap_err().to_string();
    assert!(err.contains(key) && err.contains("[445, 256]") && err.contains("[444, 256]"), "{err}");

    let mut extra = leaves.clone();
    extra.push(("octo_transformer.obs_proprio_projection.kernel".into(), vec![1, 384]));
    let err = build(&settings, extra).unwrap_err().to_string();
    assert!(err.contains("does not use") && err.contains("obs_proprio_projection"), "{err}");
    Ok(())
}

#[test]
fn corrupt_or_incomplete_directories_are_errors() -> Result<()> {
    let src = fixtures().join("octo_tiny");
    let dir = std::env::temp_dir().join(format!("a4a-octo-corrupt-{}", std::process::id()));
    let ckpt_dir = dir.join("5000/default");
    std::fs::create_dir_all(&ckpt_dir)?;
    for f in ["config.json", "dataset_statistics.json", "tokenizer.json"] {
        std::fs::copy(src.join(f), dir.join(f))?;
    }
    let bytes = std::fs::read(src.join("5000/default/checkpoint"))?;
    std::fs::write(ckpt_dir.join("checkpoint"), &bytes[..bytes.len() / 2])?;
    let err = octo::load(&dir, &LoadOptions::default()).err().context("truncated checkpoint loaded")?.to_string();
    assert!(err.contains("5000/default/checkpoint"), "{err}");

    let opts = LoadOptions { tokenizer: Some(dir.join("nope.json")), ..Default::default() };
    std::fs::write(ckpt_dir.join("checkpoint"), &bytes)?;
    let err = octo::load(&dir, &opts).err().context("missing tokenizer accepted")?.to_string();
    assert!(err.contains("nope.json") && err.contains("tokenizer.json"), "{err}");

    let policy = octo::load(&dir, &LoadOptions::default())?;
    assert_eq!(policy.spec().unnorm_keys, ["bridge_dataset", "no_mask_dataset", "six_dof_dataset"]);
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}
