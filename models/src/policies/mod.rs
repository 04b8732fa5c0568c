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
    /// Compute dtype (F32, BF16 or F16); each family decides which parts follow it and which
    /// stay F32 where its reference keeps them F32.
    pub dtype: DType,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions { device: Device::Cpu, tokenizer: None, unnorm_key: None, dtype: DType::F32 }
    }
}

/// Parses a model dtype name: `f32`, `bf16` or `f16` (also `float32`, `bfloat16`, `float16`).
pub fn parse_dtype(s: &str) -> Option<DType> {
    match s {
        "f32" | "float32" => Some(DType::F32),
        "bf16" | "bfloat16" => Some(DType::BF16),
        "f16" | "float16" => Some(DType::F16),
        _ => None,
    }
}

/// The peak resident set of this process in bytes (`VmHWM` of `/proc/self/status`), where the
/// platform reports one.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.trim_start_matches("VmHWM:").trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kib * 1024)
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
/// Logs the load time and the process's peak resident set afterwards.
pub fn load(dir: &Path, opts: &LoadOptions) -> Result<Box<dyn Policy>> {
    let t0 = std::time::Instant::now();
    let family = detect(dir)?;
    let policy: Box<dyn Policy> = match family {
        Family::Pi0 | Family::Pi05 => Box::new(pi0::Pi0Policy::load_with(dir, opts)?),
        Family::OpenVla | Family::OpenVlaOft => Box::new(openvla::load(dir, opts, family == Family::OpenVlaOft)?),
        Family::Octo => {
            if opts.dtype != DType::F32 {
                return Err(PolicyError::checkpoint(
                    dir,
                    format!("dtype {} is not supported for Octo checkpoints (f32 only)", opts.dtype.as_str()),
                ));
            }
            Box::new(octo::load(dir, opts)?)
        }
    };
    tracing::info!(
        dir = %dir.display(),
        family = %family,
        dtype = %policy.spec().dtype,
        load_secs = t0.elapsed().as_secs_f64(),
        peak_rss_bytes = peak_rss_bytes().unwrap_or(0),
        "checkpoint loaded"
    );
    Ok(policy)
}
