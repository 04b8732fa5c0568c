//! Hot reload (docs/operations.md, "Hot reload"): a model's new version is loaded beside the
//! serving one, warmed up on its own model thread, and swapped in atomically once its warm-up
//! forward passed; the old version drains: requests and sessions that took it keep it until they
//! finish, and when the last one lets go its queue closes and its thread exits. A reload that
//! fails at any step leaves the old version serving.
//!
//! Triggered by SIGHUP (every model) or `a4a.v1.AdminService/ReloadModels` (scope `admin`).
//! Reloads run one at a time, so that at most two versions of one model are ever being loaded
//! or warmed up. The version is the checkpoint's content hash ([`crate::registry::checkpoint_version`]):
//! a reload of unchanged files loads nothing.

mod admin;
mod plan;

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock, PoisonError};
use std::time::{Duration, Instant, SystemTime};

use a4a_proto::v1 as pb;
use tokio_util::sync::CancellationToken;

use crate::error::ServeError;
use crate::metrics;
use crate::registry::{ModelSpec, Registry};
use crate::worker::ModelState;

pub use admin::AdminApi;
pub use plan::PlanLoader;

/// Loads a model's checkpoint afresh, from where the server first loaded it.
pub trait ModelLoader: Send + Sync + 'static {
    /// The version the checkpoint of model `name` has now (blocking: hashes it), so that an
    /// unchanged checkpoint is not loaded again.
    fn version(&self, name: &str) -> Result<String, String>;
    /// The new version of model `name` (blocking: reads and hashes the checkpoint). The error
    /// says why, for the log and the reply.
    fn load(&self, name: &str) -> Result<ModelSpec, String>;
}

/// How a reload ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The new version serves; the old one drains.
    Reloaded,
    /// The checkpoint is the one already served.
    Unchanged,
    /// The checkpoint did not load.
    LoadFailed,
    /// The new version's warm-up forward failed.
    WarmupFailed,
    /// The reload did not start.
    Refused,
}

impl Outcome {
    /// The `result` label of `a4a_reloads_total`.
    pub fn label(self) -> &'static str {
        match self {
            Outcome::Reloaded => "reloaded",
            Outcome::Unchanged => "unchanged",
            Outcome::LoadFailed => "load_failed",
            Outcome::WarmupFailed => "warmup_failed",
            Outcome::Refused => "refused",
        }
    }

    fn to_pb(self) -> pb::ReloadResult {
        match self {
            Outcome::Reloaded => pb::ReloadResult::Reloaded,
            Outcome::Unchanged => pb::ReloadResult::Unchanged,
            Outcome::LoadFailed => pb::ReloadResult::LoadFailed,
            Outcome::WarmupFailed => pb::ReloadResult::WarmupFailed,
            Outcome::Refused => pb::ReloadResult::Refused,
        }
    }
}

/// One model's reload, as logged, counted and replied.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Report {
    /// The model.
    pub model: String,
    /// How it ended.
    pub outcome: Outcome,
    /// The version served before.
    pub previous_version: String,
    /// The version served after.
    pub version: String,
    /// What happened, for operators.
    pub message: String,
    /// When it ended.
    pub finished: SystemTime,
    /// Loading and warm-up.
    pub took: Duration,
}

impl Report {
    /// The protobuf message.
    pub fn to_pb(&self) -> pb::ModelReload {
        pb::ModelReload {
            model: self.model.clone(),
            result: self.outcome.to_pb() as i32,
            previous_version: self.previous_version.clone(),
            version: self.version.clone(),
            message: self.message.clone(),
            finished_unix_ms: self
                .finished
                .duration_since(SystemTime::UNIX_EPOCH)
                .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX)),
            duration_us: crate::api::micros(self.took),
        }
    }
}

/// Runs reloads against a registry.
pub struct Reloader {
    registry: Arc<Registry>,
    loader: OnceLock<Arc<dyn ModelLoader>>,
    draining: CancellationToken,
    /// One reload at a time.
    running: tokio::sync::Mutex<()>,
    last: Mutex<HashMap<String, Report>>,
}

impl Reloader {
    /// A reloader over `registry` that refuses once `draining` is cancelled. It cannot reload
    /// until [`Reloader::set_loader`].
    pub fn new(registry: Arc<Registry>, draining: CancellationToken) -> Self {
        Reloader {
            registry,
            loader: OnceLock::new(),
            draining,
            running: tokio::sync::Mutex::new(()),
            last: Mutex::new(HashMap::new()),
        }
    }

    /// Sets where new versions come from (once; later calls are ignored and return false).
    pub fn set_loader(&self, loader: Arc<dyn ModelLoader>) -> bool {
        self.loader.set(loader).is_ok()
    }

    /// Whether a loader is set.
    pub fn can_reload(&self) -> bool {
        self.loader.get().is_some()
    }

    /// The last reload of each model reloaded so far, in configuration order.
    pub fn status(&self) -> Vec<Report> {
        let last = self.last.lock().unwrap_or_else(PoisonError::into_inner);
        self.registry.names().iter().filter_map(|n| last.get(n).cloned()).collect()
    }

    /// Reloads `names` (every model when empty), one after the other. Fails only for an unknown
    /// name (before anything is reloaded); per-model failures are in the reports.
    pub async fn reload(&self, names: &[String]) -> Result<Vec<Report>, ServeError> {
        let mut names = if names.is_empty() { self.registry.names() } else { names.to_vec() };
        for name in &names {
            self.registry.get(name)?;
        }
        // A name given twice is reloaded once: each reload reads the whole checkpoint to hash it.
        let mut seen = std::collections::HashSet::new();
        names.retain(|n| seen.insert(n.clone()));
        let _one_at_a_time = self.running.lock().await;
        let mut reports = Vec::with_capacity(names.len());
        for name in names {
            let report = self.reload_one(&name).await;
            ::metrics::counter!(metrics::RELOADS, "model" => report.model.clone(), "result" => report.outcome.label())
                .increment(1);
            match report.outcome {
                Outcome::Reloaded | Outcome::Unchanged => tracing::info!(
                    model = %report.model,
                    result = report.outcome.label(),
                    previous_version = %report.previous_version,
                    version = %report.version,
                    secs = report.took.as_secs_f64(),
                    "{}", report.message
                ),
                _ => tracing::warn!(
                    model = %report.model,
                    result = report.outcome.label(),
                    version = %report.version,
                    "reload failed; the old version keeps serving: {}", report.message
                ),
            }
            self.last.lock().unwrap_or_else(PoisonError::into_inner).insert(name, report.clone());
            reports.push(report);
        }
        Ok(reports)
    }

    async fn reload_one(&self, name: &str) -> Report {
        let t0 = Instant::now();
        let previous = match self.registry.get(name) {
            Ok(m) => m.version().to_string(),
            Err(e) => return report(name, Outcome::Refused, String::new(), String::new(), e.to_string(), t0),
        };
        // The version served after the reload: the new one only if it switched.
        let end = |outcome, served: Option<String>, message: String| {
            let version = served.unwrap_or_else(|| previous.clone());
            report(name, outcome, previous.clone(), version, message, t0)
        };
        if self.draining.is_cancelled() {
            return end(Outcome::Refused, None, "the server is shutting down".into());
        }
        let Some(loader) = self.loader.get().cloned() else {
            return end(Outcome::Refused, None, "this server has no checkpoint directories to reload from".into());
        };
        let (owned, unchanged_check) = (name.to_string(), previous.clone());
        let loaded = tokio::task::spawn_blocking(move || {
            let version = loader.version(&owned)?;
            if version == unchanged_check {
                return Ok(None);
            }
            loader.load(&owned).map(Some)
        });
        let spec = match loaded.await {
            Ok(Ok(Some(spec))) => spec,
            Ok(Ok(None)) => {
                return end(Outcome::Unchanged, None, "the checkpoint is the one served; nothing loaded".into());
            }
            Ok(Err(e)) => return end(Outcome::LoadFailed, None, e),
            Err(e) => return end(Outcome::LoadFailed, None, format!("the loading thread failed: {e}")),
        };
        if spec.name != name {
            return end(Outcome::LoadFailed, None, format!("the loader returned model {:?}", spec.name));
        }
        let version = spec.version.clone();
        if version == previous {
            return end(Outcome::Unchanged, None, "the checkpoint is the one served; nothing loaded".into());
        }
        let new = match self.registry.launch_version(spec) {
            Ok(m) => m,
            Err(e) => return end(Outcome::LoadFailed, None, format!("version {version}: {e}")),
        };
        let mut state = new.state.clone();
        let settled = tokio::select! {
            s = state.wait_for(|s| *s != ModelState::WarmingUp) => s.map(|s| s.clone()).ok(),
            _ = self.draining.cancelled() => None,
        };
        match settled {
            Some(ModelState::Ready) => {}
            other => {
                new.queue.retire();
                drop(new);
                let why = match other {
                    Some(ModelState::Failed(reason)) => reason,
                    None if self.draining.is_cancelled() => "the server began shutting down during the warm-up".into(),
                    _ => "the model thread stopped during the warm-up".into(),
                };
                return end(Outcome::WarmupFailed, None, format!("version {version}: {why}"));
            }
        }
        if self.draining.is_cancelled() {
            new.queue.retire();
            return end(Outcome::Refused, None, "the server began shutting down before the switch".into());
        }
        match self.registry.switch(new) {
            // Requests and sessions holding the old version finish on it; the last to let go
            // closes its queue.
            Ok(old) => drop(old),
            Err(e) => return end(Outcome::LoadFailed, None, format!("version {version}: {e}")),
        }
        end(Outcome::Reloaded, Some(version), "switched to the new version; the old one drains".into())
    }
}

fn report(
    name: &str,
    outcome: Outcome,
    previous_version: String,
    version: String,
    message: String,
    t0: Instant,
) -> Report {
    Report {
        model: name.to_string(),
        outcome,
        previous_version,
        version,
        message,
        finished: SystemTime::now(),
        took: t0.elapsed(),
    }
}
