//! `a4a-server convert`: an Octo checkpoint directory (Flax msgpack) → the same directory with
//! `model.safetensors`, lossless (every leaf under its `.`-joined Flax path, dtype and layout
//! untouched). The Octo loader reads either; safetensors loads by mmap and other tools read it.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use candle_core::Device;
use clap::Args;

/// Files of an Octo directory carried over unchanged.
const COPIED: [&str; 4] = ["config.json", "dataset_statistics.json", "tokenizer.json", "example_batch.msgpack"];

/// Arguments of `a4a-server convert`.
#[derive(Args, Debug)]
pub struct ConvertArgs {
    /// Octo checkpoint directory as published (`config.json`, `<step>/default/checkpoint`).
    #[arg(long)]
    from: PathBuf,
    /// Output directory (created; must not hold a model.safetensors already).
    #[arg(long)]
    to: PathBuf,
}

/// Runs the command.
pub fn run(args: ConvertArgs) -> anyhow::Result<()> {
    let ckpt = a4a_models::flax::latest_checkpoint(&args.from)?;
    let out = args.to.join("model.safetensors");
    if out.exists() {
        bail!("{} exists; refusing to overwrite", out.display());
    }
    std::fs::create_dir_all(&args.to).with_context(|| format!("creating {}", args.to.display()))?;
    let tensors = a4a_models::flax::read_tensors(&ckpt, &Device::Cpu)?;
    let n: usize = tensors.values().map(|t| t.elem_count()).sum();
    candle_core::safetensors::save(&tensors, &out).with_context(|| format!("writing {}", out.display()))?;
    for f in COPIED {
        copy_if_present(&args.from.join(f), &args.to.join(f))?;
    }
    tracing::info!(from = %ckpt.display(), to = %out.display(), tensors = tensors.len(), params = n, "converted");
    Ok(())
}

fn copy_if_present(src: &Path, dst: &Path) -> anyhow::Result<()> {
    if src.is_file() && src != dst {
        std::fs::copy(src, dst).with_context(|| format!("copying {}", src.display()))?;
    }
    Ok(())
}
