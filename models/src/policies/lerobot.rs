//! LeRobot processor pipelines as saved next to a policy: `policy_preprocessor.json` /
//! `policy_postprocessor.json` and the statistics file each (un)normaliser step names in its
//! `state_file`. We read the steps that change numbers (normaliser, un-normaliser, relative /
//! absolute actions, tokenizer length) and apply the normalisation exactly as
//! `lerobot/processor/normalize_processor.py` (0.6.1) does, in F32 and in the same operation
//! order.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device};
use serde::Deserialize;

use crate::checkpoint::read_json;
use crate::error::{PolicyError, Result};

/// File name of the preprocessor pipeline.
pub const PREPROCESSOR_FILE: &str = "policy_preprocessor.json";
/// File name of the postprocessor pipeline.
pub const POSTPROCESSOR_FILE: &str = "policy_postprocessor.json";
/// Default epsilon of the normaliser steps.
const DEFAULT_EPS: f32 = 1e-8;

/// One saved pipeline.
#[derive(Debug, Clone, Deserialize)]
pub struct Pipeline {
    /// Pipeline name, e.g. `policy_preprocessor`.
    #[serde(default)]
    pub name: String,
    /// Steps in order.
    pub steps: Vec<Step>,
}

/// One saved step.
#[derive(Debug, Clone, Deserialize)]
pub struct Step {
    /// Registry name, e.g. `normalizer_processor`.
    #[serde(default)]
    pub registry_name: Option<String>,
    /// The step's configuration.
    #[serde(default)]
    pub config: serde_json::Value,
    /// Statistics file (relative to the directory) of stateful steps.
    #[serde(default)]
    pub state_file: Option<String>,
}

impl Pipeline {
    /// Reads `dir/file`.
    pub fn read(dir: &Path, file: &str) -> Result<Self> {
        read_json(&dir.join(file))
    }

    /// The first step named `registry_name`.
    pub fn step(&self, registry_name: &str) -> Option<&Step> {
        self.steps.iter().find(|s| s.registry_name.as_deref() == Some(registry_name))
    }

    /// Whether a step named `registry_name` exists and has `"enabled": true`.
    pub fn enabled(&self, registry_name: &str) -> bool {
        self.step(registry_name).and_then(|s| s.config.get("enabled")).and_then(|e| e.as_bool()).unwrap_or(false)
    }
}

/// A normalisation mode (`NormalizationMode` in LeRobot).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum NormMode {
    /// Pass through.
    Identity,
    /// `(x - mean) / (std + eps)`.
    MeanStd,
    /// `2 (x - min) / (max - min) - 1`.
    MinMax,
    /// `2 (x - q01) / (q99 - q01) - 1`.
    Quantiles,
    /// `2 (x - q10) / (q90 - q10) - 1`.
    Quantile10,
}

impl NormMode {
    /// The two statistics the mode reads.
    fn stats(self) -> Option<(&'static str, &'static str)> {
        match self {
            NormMode::Identity => None,
            NormMode::MeanStd => Some(("mean", "std")),
            NormMode::MinMax => Some(("min", "max")),
            NormMode::Quantiles => Some(("q01", "q99")),
            NormMode::Quantile10 => Some(("q10", "q90")),
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
struct FeatureEntry {
    #[serde(rename = "type")]
    kind: String,
}

#[derive(Debug, Clone, Deserialize)]
struct NormalizerConfig {
    #[serde(default)]
    eps: Option<f32>,
    #[serde(default)]
    features: HashMap<String, FeatureEntry>,
    #[serde(default)]
    norm_map: HashMap<String, NormMode>,
}

/// The statistics of one feature under its mode: `(a, b)` = (mean, std), (min, max), (q01, q99)
/// or (q10, q90).
#[derive(Debug, Clone)]
struct FeatureStats {
    mode: NormMode,
    a: Vec<f32>,
    b: Vec<f32>,
}

/// A (un)normaliser step: per feature key, its mode and statistics. Features whose mode is
/// IDENTITY or that have no statistics in the file pass through, as in LeRobot.
#[derive(Debug, Clone, Default)]
pub struct Normalizer {
    eps: f32,
    features: HashMap<String, FeatureStats>,
}

impl Normalizer {
    /// Builds the normaliser of step `registry_name` of `pipeline` (read from `dir`); an empty
    /// one when the pipeline has no such step.
    pub fn from_pipeline(dir: &Path, file: &str, pipeline: &Pipeline, registry_name: &str) -> Result<Self> {
        let path = dir.join(file);
        let Some(step) = pipeline.step(registry_name) else { return Ok(Normalizer::default()) };
        let cfg: NormalizerConfig = serde_json::from_value(step.config.clone())
            .map_err(|e| PolicyError::checkpoint(&path, format!("{registry_name}: {e}")))?;
        let Some(state_file) = &step.state_file else {
            return Ok(Normalizer { eps: cfg.eps.unwrap_or(DEFAULT_EPS), features: HashMap::new() });
        };
        let stats = read_stats(&dir.join(state_file))?;
        let mut features = HashMap::new();
        for (key, entry) in &cfg.features {
            let mode = cfg.norm_map.get(&entry.kind).copied().unwrap_or(NormMode::Identity);
            let Some((sa, sb)) = mode.stats() else { continue };
            let (Some(a), Some(b)) = (stats.get(&format!("{key}.{sa}")), stats.get(&format!("{key}.{sb}"))) else {
                if stats.keys().any(|k| k.rsplit_once('.').is_some_and(|(f, _)| f == key)) {
                    return Err(PolicyError::checkpoint(
                        dir.join(state_file),
                        format!("{key}: {mode:?} needs `{key}.{sa}` and `{key}.{sb}`"),
                    ));
                }
                continue;
            };
            if a.len() != b.len() {
                return Err(PolicyError::checkpoint(
                    dir.join(state_file),
                    format!("{key}: `{sa}` has {} values, `{sb}` {}", a.len(), b.len()),
                ));
            }
            check_stats(&dir.join(state_file), key, mode, (sa, a), (sb, b))?;
            features.insert(key.clone(), FeatureStats { mode, a: a.clone(), b: b.clone() });
        }
        Ok(Normalizer { eps: cfg.eps.unwrap_or(DEFAULT_EPS), features })
    }

    /// Whether `key` is transformed (has a non-identity mode and statistics).
    pub fn covers(&self, key: &str) -> bool {
        self.features.contains_key(key)
    }

    /// Number of values per item the statistics of `key` expect.
    pub fn dim(&self, key: &str) -> Option<usize> {
        self.features.get(key).map(|f| f.a.len())
    }

    /// The mode applied to `key`.
    pub fn mode(&self, key: &str) -> NormMode {
        self.features.get(key).map_or(NormMode::Identity, |f| f.mode)
    }

    /// Normalises `values` (rows of the feature's dimension) in place.
    pub fn normalize(&self, key: &str, values: &mut [f32]) -> Result<()> {
        self.apply(key, values, false)
    }

    /// Un-normalises `values` (rows of the feature's dimension) in place.
    pub fn unnormalize(&self, key: &str, values: &mut [f32]) -> Result<()> {
        self.apply(key, values, true)
    }

    fn apply(&self, key: &str, values: &mut [f32], inverse: bool) -> Result<()> {
        let Some(f) = self.features.get(key) else { return Ok(()) };
        let dim = f.a.len();
        if dim == 0 || !values.len().is_multiple_of(dim) {
            return Err(PolicyError::invalid(key, format!("{} values are not rows of {dim}", values.len())));
        }
        let eps = self.eps;
        for row in values.chunks_mut(dim) {
            for ((x, &a), &b) in row.iter_mut().zip(&f.a).zip(&f.b) {
                // Operation order as in `_apply_transform`, so F32 results agree bit for bit.
                *x = match (f.mode, inverse) {
                    (NormMode::Identity, _) => *x,
                    (NormMode::MeanStd, false) => (*x - a) / (b + eps),
                    (NormMode::MeanStd, true) => *x * b + a,
                    (NormMode::MinMax, false) => 2.0 * (*x - a) / range(a, b, eps) - 1.0,
                    (NormMode::MinMax, true) => (*x + 1.0) / 2.0 * range(a, b, eps) + a,
                    (NormMode::Quantiles | NormMode::Quantile10, false) => 2.0 * (*x - a) / range(a, b, eps) - 1.0,
                    (NormMode::Quantiles | NormMode::Quantile10, true) => (*x + 1.0) * range(a, b, eps) / 2.0 + a,
                };
            }
        }
        Ok(())
    }
}

/// Refuses statistics that would turn every request into NaN or a mirrored range: non-finite
/// values, a negative std, a lower bound above its upper bound. Errors name the file and key.
fn check_stats(path: &Path, key: &str, mode: NormMode, a: (&str, &[f32]), b: (&str, &[f32])) -> Result<()> {
    for (stat, values) in [a, b] {
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(PolicyError::checkpoint(path, format!("{key}.{stat}[{i}] is {}, not finite", values[i])));
        }
    }
    let ((sa, lo), (sb, hi)) = (a, b);
    if mode == NormMode::MeanStd {
        if let Some(i) = hi.iter().position(|&v| v < 0.0) {
            return Err(PolicyError::checkpoint(path, format!("{key}.{sb}[{i}] is {}, a negative std", hi[i])));
        }
    } else if let Some(i) = lo.iter().zip(hi).position(|(l, h)| l > h) {
        return Err(PolicyError::checkpoint(
            path,
            format!("{key}.{sa}[{i}] = {} is above {key}.{sb}[{i}] = {}", lo[i], hi[i]),
        ));
    }
    Ok(())
}

/// `hi - lo`, or `eps` where they are equal.
fn range(lo: f32, hi: f32, eps: f32) -> f32 {
    let d = hi - lo;
    if d == 0.0 { eps } else { d }
}

/// A flat `"<feature>.<stat>"` statistics file, every tensor as F32 values.
fn read_stats(path: &PathBuf) -> Result<HashMap<String, Vec<f32>>> {
    // SAFETY: read-only map of a small file we only read during loading.
    let st = unsafe { MmapedSafetensors::new(path) }
        .map_err(|e| PolicyError::checkpoint(path, format!("not a readable safetensors file: {e}")))?;
    let mut out = HashMap::new();
    for (name, _) in st.tensors() {
        let t = st
            .load(&name, &Device::Cpu)
            .and_then(|t| t.to_dtype(DType::F32))
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| PolicyError::checkpoint(path, format!("{name}: {e}")))?;
        out.insert(name, t);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn norm(mode: NormMode, a: Vec<f32>, b: Vec<f32>) -> Normalizer {
        let features = HashMap::from([("x".to_string(), FeatureStats { mode, a, b })]);
        Normalizer { eps: DEFAULT_EPS, features }
    }

    #[test]
    fn modes_round_trip_and_pass_through_unknown_keys() {
        for mode in [NormMode::MeanStd, NormMode::MinMax, NormMode::Quantiles] {
            let n = norm(mode, vec![-1.0, 0.5], vec![3.0, 2.5]);
            let orig = vec![0.25f32, 1.75, -4.0, 9.0];
            let mut v = orig.clone();
            n.normalize("x", &mut v).unwrap();
            assert_ne!(v, orig);
            n.unnormalize("x", &mut v).unwrap();
            for (a, b) in v.iter().zip(&orig) {
                assert!((a - b).abs() < 1e-5, "{mode:?}: {a} vs {b}");
            }
            let mut other = orig.clone();
            n.normalize("y", &mut other).unwrap();
            assert_eq!(other, orig);
        }
        let n = norm(NormMode::Quantiles, vec![-1.0], vec![3.0]);
        let mut v = vec![5.0f32];
        n.normalize("x", &mut v).unwrap();
        assert_eq!(v, vec![2.0], "quantile normalisation does not clip");
        assert!(n.normalize("x", &mut [0.0, 1.0, 2.0][..1].to_vec()).is_ok());
    }
}
