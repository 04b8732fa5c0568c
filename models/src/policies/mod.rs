//! One module per model family, and [`load`], which recognises a checkpoint directory.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};

use crate::error::{PolicyError, Result};
use crate::policy::{Family, Policy};

pub mod lerobot;
pub mod octo;
pub mod openvla;
pub mod pi0;

/// How to load a checkpoint directory.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// Device to run on.
    pub device: Device,
    /// `tokenizer.json` to use instead of the one in the model directory.
    pub tokenizer: Option<PathBuf>,
    /// Dataset statistics key used when a request names none (OpenVLA, Octo).
    pub unnorm_key: Option<String>,
    /// Dtype of the weights and of the compute that the reference runs in that dtype.
    pub dtype: DType,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions { device: Device::Cpu, tokenizer: None, unnorm_key: None, dtype: DType::F32 }
    }
}

/// Recognises the family of a checkpoint directory from its files.
pub fn detect(dir: &Path) -> Result<Family> {
    let config_path = dir.join("config.json");
    let config: serde_json::Value = crate::checkpoint::read_json(&config_path)?;
    match config.get("type").and_then(|t| t.as_str()) {
        Some("pi0") => return Ok(Family::Pi0),
        Some("pi05") => return Ok(Family::Pi05),
        _ => {}
    }
    let model_type = config.get("model_type").and_then(|t| t.as_str());
    let architectures = config.get("architectures").and_then(|a| a.as_array()).cloned().unwrap_or_default();
    if model_type == Some("openvla") || architectures.iter().any(|a| a.as_str() == Some("OpenVLAForActionPrediction")) {
        let oft = std::fs::read_dir(dir)
            .map_err(|e| PolicyError::checkpoint(dir, e.to_string()))?
            .filter_map(|e| e.ok())
            .any(|e| {
                // The L1 head of stage two, or the residual head of a stage-one (affordance) OFT.
                let name = e.file_name();
                let name = name.to_string_lossy();
                name.starts_with("action_head--") || name.starts_with("residual_head--")
            });
        return Ok(if oft { Family::OpenVlaOft } else { Family::OpenVla });
    }
    if config.get("model").is_some_and(|m| m.get("observation_tokenizers").is_some()) {
        return Ok(Family::Octo);
    }
    Err(PolicyError::checkpoint(
        config_path,
        "not a recognised checkpoint: expected a LeRobot π0/π0.5 (`type`), an OpenVLA (`model_type`) or an Octo config",
    ))
}

/// Loads any supported checkpoint directory.
pub fn load(dir: &Path, opts: &LoadOptions) -> Result<Box<dyn Policy>> {
    let family = detect(dir)?;
    match family {
        Family::Pi0 | Family::Pi05 => Ok(Box::new(pi0::Pi0Policy::load(dir, opts.tokenizer.as_deref(), &opts.device)?)),
        Family::OpenVla | Family::OpenVlaOft => Ok(Box::new(openvla::load(dir, opts, family == Family::OpenVlaOft)?)),
        Family::Octo => Ok(Box::new(octo::load(dir, opts)?)),
    }
}
