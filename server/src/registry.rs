//! The loaded models: each with its description, its queue, its model thread and its state.

use std::collections::HashMap;
use std::io::Read;
use std::path::Path;
use std::sync::{Arc, Mutex, MutexGuard, PoisonError, RwLock};
use std::thread::JoinHandle;

use a4a_models::{Policy, PolicyError, Stage};
use a4a_proto::v1 as pb;
use candle_core::Device;
use tokio::sync::watch;

use crate::api::{self, ModelDescription};
use crate::batcher::BatchLimits;
use crate::error::ServeError;
use crate::worker::{ModelQueue, ModelState, Worker};

/// A model ready to be served: what the configuration (or a test) hands the server.
pub struct ModelSpec {
    /// Name used in requests.
    pub name: String,
    /// The loaded model.
    pub policy: Arc<dyn Policy>,
    /// Where it came from (a path, or `embedded:<name>`).
    pub source: String,
    /// Content hash of the checkpoint (see [`checkpoint_version`]).
    pub version: String,
    /// Device the model runs on.
    pub device: Device,
    /// Batching limits.
    pub batching: BatchLimits,
}

/// One served version of a model. Handlers and sessions hold it (`Arc`) for as long as they use
/// it; once a reload has replaced it in the [`Registry`] and the last holder lets go, dropping it
/// closes its queue, and its model thread finishes what is queued and exits (the drain).
pub struct Model {
    /// Name used in requests.
    pub name: String,
    /// The model (shared by preprocessing and the model thread).
    pub policy: Arc<dyn Policy>,
    /// Its description, as `GetModel` returns it.
    pub info: pb::ModelInfo,
    /// Its queue.
    pub queue: Arc<ModelQueue>,
    /// Its state, published by the model thread.
    pub state: watch::Receiver<ModelState>,
}

impl Drop for Model {
    fn drop(&mut self) {
        self.queue.close();
    }
}

impl Model {
    /// Fails with FAILED_PRECONDITION unless the model is of `stage`; `rpc` names the call.
    pub fn expect_stage(&self, stage: Stage, rpc: &str) -> Result<(), ServeError> {
        let actual = self.policy.spec().stage;
        if actual == stage {
            return Ok(());
        }
        let other = match actual {
            Stage::Action => "Predict or PredictStream",
            Stage::Affordance => "PredictAffordance",
        };
        Err(ServeError::Policy(PolicyError::WrongStage {
            stage: actual,
            reason: format!("{rpc} needs an {stage}-stage model; call {other} for model {:?}", self.name),
        }))
    }

    /// Fails with UNAVAILABLE when the model cannot serve (its warm-up failed, or it stopped).
    pub fn expect_serving(&self) -> Result<(), ServeError> {
        match &*self.state.borrow() {
            ModelState::WarmingUp | ModelState::Ready => Ok(()),
            ModelState::Failed(reason) => Err(ServeError::Unavailable(format!("model {:?}: {reason}", self.name))),
            ModelState::Stopped => Err(ServeError::Unavailable(format!("model {:?} has stopped", self.name))),
        }
    }

    /// The served version (the checkpoint's content hash).
    pub fn version(&self) -> &str {
        &self.info.version
    }
}

/// Starts the model thread of `spec` (it warms the model up first).
fn launch(spec: ModelSpec) -> Result<(Arc<Model>, JoinHandle<()>), ServeError> {
    let queue = ModelQueue::new(&spec.name, spec.batching);
    let (state_tx, state_rx) = watch::channel(ModelState::WarmingUp);
    let info = api::model_info(
        spec.policy.spec(),
        ModelDescription {
            name: &spec.name,
            version: &spec.version,
            source: &spec.source,
            device: &device_name(&spec.device),
            batching: pb::BatchingInfo {
                max_batch: spec.batching.max_batch as u32,
                max_delay_ms: spec.batching.max_delay.as_millis() as u32,
                queue_capacity: spec.batching.queue_capacity as u32,
            },
        },
    );
    let worker = Worker {
        name: spec.name.clone(),
        policy: Arc::clone(&spec.policy),
        device: spec.device.clone(),
        queue: Arc::clone(&queue),
        state: state_tx,
    };
    let thread = worker
        .spawn()
        .map_err(|e| ServeError::Internal(format!("cannot start the thread of model {:?}: {e}", spec.name)))?;
    Ok((Arc::new(Model { name: spec.name, policy: spec.policy, info, queue, state: state_rx }), thread))
}

/// All served models, in configuration order. Each name has one current version, which a hot
/// reload ([`crate::reload`]) swaps atomically; requests take the current version once, at
/// admission, and keep it to the end.
pub struct Registry {
    slots: Vec<RwLock<Arc<Model>>>,
    by_name: HashMap<String, usize>,
    /// Queues of versions that are not current (warming up for a reload, or draining after
    /// one), so that a shutdown reaches them too; pruned once only this list holds them.
    others: Mutex<Vec<Arc<ModelQueue>>>,
    /// Model threads started by reloads (those of the first versions go to the caller of
    /// [`Registry::start`]).
    threads: Mutex<Vec<JoinHandle<()>>>,
    /// Counts switches, so that watchers (health) can follow the current versions.
    switches: watch::Sender<u64>,
}

impl Registry {
    /// Starts one model thread per model. Names must be unique.
    pub fn start(specs: Vec<ModelSpec>) -> Result<(Registry, Vec<JoinHandle<()>>), ServeError> {
        let mut slots = Vec::with_capacity(specs.len());
        let mut by_name = HashMap::new();
        let mut threads = Vec::with_capacity(specs.len());
        for spec in specs {
            if by_name.insert(spec.name.clone(), slots.len()).is_some() {
                return Err(ServeError::Internal(format!("model name {:?} is used twice", spec.name)));
            }
            let (model, thread) = launch(spec)?;
            threads.push(thread);
            slots.push(RwLock::new(model));
        }
        let registry = Registry {
            slots,
            by_name,
            others: Mutex::new(Vec::new()),
            threads: Mutex::new(Vec::new()),
            switches: watch::Sender::new(0),
        };
        Ok((registry, threads))
    }

    fn slot(&self, name: &str) -> Result<&RwLock<Arc<Model>>, ServeError> {
        self.by_name
            .get(name)
            .map(|&i| &self.slots[i])
            .ok_or_else(|| ServeError::UnknownModel { name: name.to_string(), known: self.names() })
    }

    /// The current version of the model called `name`, or NOT_FOUND.
    pub fn get(&self, name: &str) -> Result<Arc<Model>, ServeError> {
        self.slot(name).map(|s| Arc::clone(&read(s)))
    }

    /// The current version of every model, in configuration order.
    pub fn models(&self) -> Vec<Arc<Model>> {
        self.slots.iter().map(|s| Arc::clone(&read(s))).collect()
    }

    /// The model names, in configuration order.
    pub fn names(&self) -> Vec<String> {
        self.slots.iter().map(|s| read(s).name.clone()).collect()
    }

    /// Starts a new version of an existing model beside the current one; it serves only after
    /// [`Registry::switch`].
    pub fn launch_version(&self, spec: ModelSpec) -> Result<Arc<Model>, ServeError> {
        self.slot(&spec.name)?;
        let (model, thread) = launch(spec)?;
        lock(&self.threads).push(thread);
        let mut others = lock(&self.others);
        others.retain(|q| Arc::strong_count(q) > 1);
        others.push(Arc::clone(&model.queue));
        Ok(model)
    }

    /// Makes `model` the current version of its name and returns the one it replaces, marked
    /// retired (its thread exits without touching the readiness gauge once it has drained).
    pub fn switch(&self, model: Arc<Model>) -> Result<Arc<Model>, ServeError> {
        let slot = self.slot(&model.name)?;
        let new_queue = Arc::clone(&model.queue);
        let old = std::mem::replace(&mut *slot.write().unwrap_or_else(PoisonError::into_inner), model);
        old.queue.retire();
        {
            let mut others = lock(&self.others);
            others.retain(|q| !Arc::ptr_eq(q, &new_queue) && Arc::strong_count(q) > 1);
            others.push(Arc::clone(&old.queue));
        }
        self.switches.send_modify(|n| *n += 1);
        Ok(old)
    }

    /// Queues of every version: the current ones, then those warming up or draining.
    pub fn all_queues(&self) -> Vec<Arc<ModelQueue>> {
        let mut queues: Vec<_> = self.models().iter().map(|m| Arc::clone(&m.queue)).collect();
        queues.extend(lock(&self.others).iter().cloned());
        queues
    }

    /// Takes the handles of the model threads that reloads started.
    pub fn take_threads(&self) -> Vec<JoinHandle<()>> {
        std::mem::take(&mut *lock(&self.threads))
    }

    /// Changes whenever a model's current version does.
    pub fn subscribe_switches(&self) -> watch::Receiver<u64> {
        self.switches.subscribe()
    }
}

// A slot or list is replaced whole under its lock, so a poisoned lock still holds a valid value.
fn read(slot: &RwLock<Arc<Model>>) -> std::sync::RwLockReadGuard<'_, Arc<Model>> {
    slot.read().unwrap_or_else(PoisonError::into_inner)
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// `cpu`, `cuda:0`, `metal:0`.
pub fn device_name(device: &Device) -> String {
    match device.location() {
        candle_core::DeviceLocation::Cpu => "cpu".into(),
        candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        candle_core::DeviceLocation::Metal { gpu_id } => format!("metal:{gpu_id}"),
    }
}

/// FNV-1a, 64 bit: a stable, dependency-free content hash (not a security digest).
#[derive(Debug, Clone, Copy)]
pub struct Fnv64(u64);

impl Fnv64 {
    const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;

    /// A fresh hash.
    pub fn new() -> Self {
        Fnv64(Self::OFFSET)
    }

    /// Adds bytes.
    pub fn update(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ u64::from(b)).wrapping_mul(Self::PRIME);
        }
    }

    /// The hash, as 16 hex digits.
    pub fn hex(&self) -> String {
        format!("{:016x}", self.0)
    }
}

impl Default for Fnv64 {
    fn default() -> Self {
        Self::new()
    }
}

/// Content hash of a checkpoint directory: the names and bytes of its files (not recursive),
/// in name order, so that two checkpoints with equal files get equal versions.
pub fn checkpoint_version(dir: &Path) -> Result<String, PolicyError> {
    const READ_BUFFER: usize = 1 << 20;
    let io = |p: &Path, e: std::io::Error| PolicyError::checkpoint(p, e.to_string());
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .map_err(|e| io(dir, e))?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    let mut hash = Fnv64::new();
    let mut buf = vec![0u8; READ_BUFFER];
    for path in files {
        hash.update(path.file_name().map(|n| n.as_encoded_bytes()).unwrap_or_default());
        let mut f = std::fs::File::open(&path).map_err(|e| io(&path, e))?;
        loop {
            let n = f.read(&mut buf).map_err(|e| io(&path, e))?;
            if n == 0 {
                break;
            }
            hash.update(&buf[..n]);
        }
    }
    Ok(format!("fnv1a64:{}", hash.hex()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv_reference_values() {
        // Published FNV-1a 64 test vectors.
        let mut h = Fnv64::new();
        assert_eq!(h.hex(), "cbf29ce484222325");
        h.update(b"a");
        assert_eq!(h.hex(), "af63dc4c8601ec8c");
        let mut h = Fnv64::new();
        h.update(b"foobar");
        assert_eq!(h.hex(), "85944171f73967e8");
    }
}
