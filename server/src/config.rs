//! `a4a-server serve` configuration: flags with environment fallbacks, plus an optional TOML
//! file listing the models (docs/operations.md).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use a4a_models::LoadOptions;
use candle_core::{DType, Device};
use serde::Deserialize;

use crate::api::{self, RequestLimits};
use crate::batcher::BatchLimits;
use crate::embedded;
use crate::registry::{ModelSpec, checkpoint_version};
use crate::security::auth::TOKENS_ENV;
use crate::security::tls::TlsPaths;
use crate::security::{AuthPolicy, SecurityError, SecurityOptions, TokenSet};
use crate::server::ServerOptions;
use crate::session::SessionLimits;

/// Default gRPC address (loopback: exposing the server is a deliberate choice).
pub const DEFAULT_ADDR: &str = "127.0.0.1:50051";
/// Default Prometheus address.
pub const DEFAULT_METRICS_ADDR: &str = "127.0.0.1:9187";
/// Default largest batch.
pub const DEFAULT_MAX_BATCH: usize = 8;
/// Default batching delay: none, batch only what queued up while the model was busy.
pub const DEFAULT_MAX_DELAY_MS: u64 = 0;
/// Default admitted requests per model.
pub const DEFAULT_QUEUE_CAPACITY: usize = 64;
pub use crate::api::{DEFAULT_MAX_IMAGE_PIXELS, DEFAULT_MAX_MESSAGE_BYTES};
/// Default drain deadline, seconds.
pub const DEFAULT_DRAIN_TIMEOUT_SECS: f64 = 10.0;

/// Flags of `a4a-server serve`; each has an `A4A_*` environment fallback.
#[derive(clap::Args, Debug, Clone)]
pub struct ServeArgs {
    /// gRPC listen address.
    #[arg(long, env = "A4A_ADDR", default_value = DEFAULT_ADDR)]
    pub addr: SocketAddr,
    /// Prometheus metrics listen address (`GET /metrics`; TLS with `--tls-cert`).
    #[arg(long, env = "A4A_METRICS_ADDR", default_value = DEFAULT_METRICS_ADDR)]
    pub metrics_addr: SocketAddr,
    /// Do not serve metrics.
    #[arg(long, env = "A4A_NO_METRICS")]
    pub no_metrics: bool,
    /// TOML file listing the models (`[[models]]` tables).
    #[arg(long, env = "A4A_CONFIG")]
    pub config: Option<PathBuf>,
    /// A model directory to serve, as `DIR` or `NAME=DIR`; repeatable, comma-separated in the
    /// environment. Served after the models of `--config`.
    #[arg(long = "model", env = "A4A_MODELS", value_delimiter = ',')]
    pub models: Vec<String>,
    /// Device for models that name none: `cpu` or `cuda:N`.
    #[arg(long, env = "A4A_DEVICE", default_value = "cpu")]
    pub device: String,
    /// Compute dtype for models that name none: `f32`, `bf16` or `f16`.
    #[arg(long, env = "A4A_DTYPE", default_value = "f32")]
    pub dtype: String,
    /// Largest batch, for models that set none.
    #[arg(long, env = "A4A_MAX_BATCH", default_value_t = DEFAULT_MAX_BATCH)]
    pub max_batch: usize,
    /// Milliseconds the oldest queued job waits for company, for models that set none.
    #[arg(long, env = "A4A_MAX_DELAY_MS", default_value_t = DEFAULT_MAX_DELAY_MS)]
    pub max_delay_ms: u64,
    /// Requests admitted per model (preprocessing or queued), for models that set none.
    #[arg(long, env = "A4A_QUEUE_CAPACITY", default_value_t = DEFAULT_QUEUE_CAPACITY)]
    pub queue_capacity: usize,
    /// Largest image accepted, in pixels.
    #[arg(long, env = "A4A_MAX_IMAGE_PIXELS", default_value_t = DEFAULT_MAX_IMAGE_PIXELS)]
    pub max_image_pixels: u64,
    /// Largest request or response message, bytes.
    #[arg(long, env = "A4A_MAX_MESSAGE_BYTES", default_value_t = DEFAULT_MAX_MESSAGE_BYTES)]
    pub max_message_bytes: usize,
    /// Largest sum of image pixels in one request, history included (read from the headers
    /// before decoding).
    #[arg(long, env = "A4A_MAX_REQUEST_PIXELS", default_value_t = api::DEFAULT_MAX_REQUEST_PIXELS)]
    pub max_request_pixels: u64,
    /// Decoded pixels per model and second (summed from the image headers, charged before
    /// decoding; beyond it RESOURCE_EXHAUSTED with the time to retry).
    #[arg(long, env = "A4A_MAX_PIXELS_PER_SECOND", default_value_t = api::DEFAULT_MAX_PIXELS_PER_SECOND)]
    pub max_pixels_per_second: u64,
    /// Most images in one request, history included.
    #[arg(long, env = "A4A_MAX_IMAGES", default_value_t = api::DEFAULT_MAX_IMAGES)]
    pub max_images: usize,
    /// Longest instruction, UTF-8 bytes (checked before tokenising).
    #[arg(long, env = "A4A_MAX_INSTRUCTION_BYTES", default_value_t = api::DEFAULT_MAX_INSTRUCTION_BYTES)]
    pub max_instruction_bytes: usize,
    /// Largest `sampling.num_steps` (default: 4 × each model's default steps).
    #[arg(long, env = "A4A_MAX_NUM_STEPS")]
    pub max_num_steps: Option<usize>,
    /// Requests preprocessed at once across all models (default: the number of CPUs).
    #[arg(long, env = "A4A_PREPROCESS_THREADS")]
    pub preprocess_threads: Option<usize>,
    /// Seconds a shutdown waits for in-flight requests before cancelling them.
    #[arg(long, env = "A4A_DRAIN_TIMEOUT_SECS", default_value_t = DEFAULT_DRAIN_TIMEOUT_SECS)]
    pub drain_timeout_secs: f64,
    /// Open `Session` streams allowed at once.
    #[arg(long, env = "A4A_MAX_SESSIONS", default_value_t = crate::session::DEFAULT_MAX_SESSIONS)]
    pub max_sessions: usize,
    /// Seconds a session may stay silent before the server ends it.
    #[arg(long, env = "A4A_SESSION_IDLE_SECS", default_value_t = crate::session::DEFAULT_IDLE_TIMEOUT.as_secs_f64())]
    pub session_idle_secs: f64,

    // Security (docs/operations.md, "Security").
    /// Server certificate chain, PEM: serves gRPC and metrics over TLS (needs `--tls-key`).
    #[arg(long, env = "A4A_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// Private key of `--tls-cert`, PEM (PKCS#8, PKCS#1 or SEC1).
    #[arg(long, env = "A4A_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// CA certificate(s), PEM: clients must present a certificate it signed (mutual TLS).
    #[arg(long, env = "A4A_TLS_CLIENT_CA")]
    pub tls_client_ca: Option<PathBuf>,
    /// File of bearer tokens, one `SCOPES TOKEN` per line (scopes `predict`, `admin`); with
    /// tokens, every call needs one.
    #[arg(long, env = "A4A_AUTH_TOKEN_FILE")]
    pub auth_token_file: Option<PathBuf>,
    /// Bearer tokens in the token-file format, `;`-separated; prefer the environment variable
    /// or the file, since command lines are visible to other users.
    #[arg(long, env = TOKENS_ENV, hide_env_values = true)]
    pub auth_tokens: Option<Secret>,
    /// Serve `grpc.health.v1` without a token (for probes that cannot send one).
    #[arg(long, env = "A4A_AUTH_OPEN_HEALTH")]
    pub auth_open_health: bool,
    /// Serve reflection without a token.
    #[arg(long, env = "A4A_AUTH_OPEN_REFLECTION")]
    pub auth_open_reflection: bool,

    // openpi endpoint (docs/openpi.md).
    /// Also speak openpi's WebSocket protocol on this address (docs/openpi.md).
    #[arg(long, env = "A4A_OPENPI_ADDR")]
    pub openpi_addr: Option<SocketAddr>,
    /// Model the openpi endpoint serves (default: the first action model).
    #[arg(long, env = "A4A_OPENPI_MODEL")]
    pub openpi_model: Option<String>,
    /// Observation keys the openpi clients send.
    #[arg(long, env = "A4A_OPENPI_KEYS", value_enum, default_value = "libero")]
    pub openpi_keys: crate::openpi::keys::Preset,
    /// Maps an openpi camera key onto a model camera, `KEY=CAMERA`; repeatable. Without it the
    /// preset's cameras map onto the model's in token order.
    #[arg(long = "openpi-camera", env = "A4A_OPENPI_CAMERAS", value_delimiter = ',')]
    pub openpi_cameras: Vec<String>,
    /// Prompt for openpi requests that carry none (ALOHA clients send none).
    #[arg(long, env = "A4A_OPENPI_DEFAULT_PROMPT", default_value = "")]
    pub openpi_default_prompt: String,
}

/// A flag value that is never printed (`Debug` shows `<redacted>`).
#[derive(Clone)]
pub struct Secret(String);

impl Secret {
    /// The value.
    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("<redacted>")
    }
}

impl std::str::FromStr for Secret {
    type Err = std::convert::Infallible;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(Secret(s.to_string()))
    }
}

/// Errors in the configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The TOML file cannot be read.
    #[error("{path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The TOML file does not parse.
    #[error("{path}: {source}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: toml::de::Error,
    },
    /// A value is out of range or inconsistent.
    #[error("{0}")]
    Invalid(String),
    /// A model does not load.
    #[error("model {name:?} ({source_path}): {error}")]
    Load {
        /// The model.
        name: String,
        /// Where it was loaded from.
        source_path: String,
        /// The cause.
        error: Box<a4a_models::PolicyError>,
    },
    /// The embedded checkpoints cannot be written out.
    #[error("embedded models: {0}")]
    Embedded(std::io::Error),
    /// The TLS or token configuration is unusable.
    #[error(transparent)]
    Security(#[from] SecurityError),
}

/// The TOML model list.
#[derive(Debug, Clone, Deserialize, Default, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FileConfig {
    /// Models, in serving order.
    #[serde(default)]
    pub models: Vec<ModelEntry>,
}

/// One `[[models]]` table.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelEntry {
    /// Name used in requests.
    pub name: String,
    /// Checkpoint directory; relative paths are relative to the TOML file.
    pub path: PathBuf,
    /// `cpu` or `cuda:N`.
    pub device: Option<String>,
    /// `f32`, `bf16` or `f16`.
    pub dtype: Option<String>,
    /// Largest batch.
    pub max_batch: Option<usize>,
    /// Milliseconds the oldest queued job waits for company.
    pub max_delay_ms: Option<u64>,
    /// Requests admitted at once.
    pub queue_capacity: Option<usize>,
    /// `tokenizer.json` to use instead of the checkpoint's.
    pub tokenizer: Option<PathBuf>,
    /// Default dataset statistics key for un-normalisation.
    pub unnorm_key: Option<String>,
}

impl FileConfig {
    /// Parses TOML text; relative paths are resolved against `base`.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let mut cfg: FileConfig =
            toml::from_str(text).map_err(|source| ConfigError::Parse { path: path.to_path_buf(), source })?;
        let base = path.parent().unwrap_or(Path::new("."));
        for m in &mut cfg.models {
            if m.path.is_relative() {
                m.path = base.join(&m.path);
            }
            if let Some(t) = &m.tokenizer
                && t.is_relative()
            {
                m.tokenizer = Some(base.join(t));
            }
        }
        Ok(cfg)
    }

    /// Reads and parses a TOML file.
    pub fn read(path: &Path) -> Result<Self, ConfigError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
        Self::parse(&text, path)
    }
}

/// Parses `cpu` / `cuda:N` (`cuda` alone means `cuda:0`) and opens the device.
///
/// A CUDA device gets one explicit stream rather than cudarc's per-thread default stream: the
/// weights are uploaded on the loading thread and used (and freed) on the model thread, and one
/// stream orders those copies before the first forward without events.
pub fn parse_device(s: &str) -> Result<Device, ConfigError> {
    let bad = |why: String| ConfigError::Invalid(format!("device {s:?}: {why}"));
    match s {
        "cpu" => Ok(Device::Cpu),
        _ => {
            let ordinal = match s.strip_prefix("cuda") {
                Some("") => 0,
                Some(rest) => rest
                    .strip_prefix(':')
                    .and_then(|n| n.parse::<usize>().ok())
                    .ok_or_else(|| bad("expected cuda:N".into()))?,
                None => return Err(bad("expected cpu or cuda:N".into())),
            };
            Device::new_cuda_with_stream(ordinal).map_err(|e| bad(device_error(e)))
        }
    }
}

/// Parses `f32` / `bf16` / `f16` (LeRobot's `float32` / `bfloat16` / `float16` too).
pub fn parse_dtype(s: &str) -> Result<DType, ConfigError> {
    a4a_models::parse_dtype(s).ok_or_else(|| ConfigError::Invalid(format!("dtype {s:?}: expected f32, bf16 or f16")))
}

/// One line for a device that does not open: candle appends a multi-line backtrace to its errors
/// whenever `RUST_BACKTRACE` is set, which says nothing about a missing GPU.
fn device_error(e: candle_core::Error) -> String {
    match e {
        candle_core::Error::WithBacktrace { inner, .. } => device_error(*inner),
        candle_core::Error::NotCompiledWithCudaSupport => {
            "this a4a-server was built without cuda support (build it with `--features cuda`, docs/gpu.md)".into()
        }
        e => e.to_string().lines().next().unwrap_or_default().to_string(),
    }
}

/// Where a model comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum ModelSource {
    /// A checkpoint directory.
    Dir(PathBuf),
    /// An embedded checkpoint, by name.
    Embedded(String),
}

/// A model to load, with its settings resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedModel {
    /// Name used in requests.
    pub name: String,
    /// Where it comes from.
    pub source: ModelSource,
    /// Device name.
    pub device: String,
    /// Compute dtype name.
    pub dtype: String,
    /// Batching limits.
    pub batching: BatchLimits,
    /// Tokenizer override.
    pub tokenizer: Option<PathBuf>,
    /// Default un-normalisation key.
    pub unnorm_key: Option<String>,
}

impl ServeArgs {
    fn default_batching(&self) -> BatchLimits {
        BatchLimits {
            max_batch: self.max_batch,
            max_delay: Duration::from_millis(self.max_delay_ms),
            queue_capacity: self.queue_capacity,
        }
    }

    /// The models to serve: the TOML list, then `--model`, or else the embedded default.
    pub fn plan(&self, file: Option<&FileConfig>) -> Result<Vec<PlannedModel>, ConfigError> {
        let defaults = self.default_batching();
        let mut plan = Vec::new();
        for m in file.map(|f| f.models.as_slice()).unwrap_or_default() {
            plan.push(PlannedModel {
                name: m.name.clone(),
                source: ModelSource::Dir(m.path.clone()),
                device: m.device.clone().unwrap_or_else(|| self.device.clone()),
                dtype: m.dtype.clone().unwrap_or_else(|| self.dtype.clone()),
                batching: BatchLimits {
                    max_batch: m.max_batch.unwrap_or(defaults.max_batch),
                    max_delay: m.max_delay_ms.map_or(defaults.max_delay, Duration::from_millis),
                    queue_capacity: m.queue_capacity.unwrap_or(defaults.queue_capacity),
                },
                tokenizer: m.tokenizer.clone(),
                unnorm_key: m.unnorm_key.clone(),
            });
        }
        for spec in &self.models {
            let (name, dir) = match spec.split_once('=') {
                Some((name, dir)) => (name.to_string(), PathBuf::from(dir)),
                None => {
                    let dir = PathBuf::from(spec);
                    let name = dir.file_name().and_then(|n| n.to_str()).unwrap_or(spec).to_string();
                    (name, dir)
                }
            };
            plan.push(PlannedModel {
                name,
                source: ModelSource::Dir(dir),
                device: self.device.clone(),
                dtype: self.dtype.clone(),
                batching: defaults,
                tokenizer: None,
                unnorm_key: None,
            });
        }
        if plan.is_empty() {
            for name in embedded::names() {
                plan.push(PlannedModel {
                    name: name.to_string(),
                    source: ModelSource::Embedded(name.to_string()),
                    device: self.device.clone(),
                    dtype: self.dtype.clone(),
                    batching: defaults,
                    tokenizer: None,
                    unnorm_key: None,
                });
            }
        }
        validate_plan(&plan)?;
        Ok(plan)
    }

    /// Server-wide settings.
    pub fn server_options(&self) -> Result<ServerOptions, ConfigError> {
        if !(self.drain_timeout_secs.is_finite() && self.drain_timeout_secs >= 0.0) {
            return Err(ConfigError::Invalid(format!(
                "--drain-timeout-secs {} is not a duration",
                self.drain_timeout_secs
            )));
        }
        if !(self.session_idle_secs.is_finite() && self.session_idle_secs > 0.0) {
            return Err(ConfigError::Invalid(format!(
                "--session-idle-secs {} is not a positive duration",
                self.session_idle_secs
            )));
        }
        let defaults = ServerOptions::default();
        let limits = RequestLimits {
            max_image_pixels: self.max_image_pixels,
            max_request_pixels: self.max_request_pixels,
            max_pixels_per_second: self.max_pixels_per_second,
            max_images: self.max_images,
            max_instruction_bytes: self.max_instruction_bytes,
            max_num_steps: self.max_num_steps,
            max_message_bytes: self.max_message_bytes,
        };
        limits.check().map_err(ConfigError::Invalid)?;
        if self.preprocess_threads == Some(0) {
            return Err(ConfigError::Invalid("--preprocess-threads must be at least 1".into()));
        }
        let openpi = match self.openpi_addr {
            Some(addr) => Some(crate::openpi::OpenpiOptions {
                addr,
                model: self.openpi_model.clone(),
                preset: self.openpi_keys,
                cameras: self
                    .openpi_cameras
                    .iter()
                    .map(|m| {
                        m.split_once('=')
                            .map(|(k, c)| (k.to_string(), c.to_string()))
                            .ok_or_else(|| ConfigError::Invalid(format!("--openpi-camera {m:?}: expected KEY=CAMERA")))
                    })
                    .collect::<Result<_, _>>()?,
                default_prompt: self.openpi_default_prompt.clone(),
                max_frame_bytes: self.max_message_bytes,
            }),
            None => None,
        };
        Ok(ServerOptions {
            addr: self.addr,
            limits,
            preprocess_threads: self.preprocess_threads.unwrap_or(defaults.preprocess_threads).max(1),
            drain_timeout: Duration::from_secs_f64(self.drain_timeout_secs),
            http2_keepalive: defaults.http2_keepalive,
            security: self.security_options()?,
            openpi,
            sessions: SessionLimits {
                max_sessions: self.max_sessions,
                idle_timeout: Duration::from_secs_f64(self.session_idle_secs),
            },
        })
    }

    /// TLS material and tokens, read and checked.
    pub fn security_options(&self) -> Result<SecurityOptions, ConfigError> {
        let tls_paths =
            TlsPaths { cert: self.tls_cert.clone(), key: self.tls_key.clone(), client_ca: self.tls_client_ca.clone() };
        let tls = tls_paths.load()?.map(Arc::new);
        let mut tokens = match &self.auth_token_file {
            Some(path) => Some(TokenSet::read(path)?),
            None => None,
        };
        if let Some(value) = &self.auth_tokens {
            tokens.get_or_insert_with(TokenSet::default).extend_from_env(value.expose())?;
        }
        let auth = match tokens {
            Some(tokens) => Some(Arc::new(AuthPolicy::new(tokens, self.auth_open_health, self.auth_open_reflection)?)),
            None if self.auth_open_health || self.auth_open_reflection => {
                return Err(SecurityError::Flags(
                    "--auth-open-health and --auth-open-reflection need tokens (--auth-token-file or A4A_AUTH_TOKENS)"
                        .into(),
                )
                .into());
            }
            None => None,
        };
        Ok(SecurityOptions { tls, auth })
    }
}

fn validate_plan(plan: &[PlannedModel]) -> Result<(), ConfigError> {
    if plan.is_empty() {
        return Err(ConfigError::Invalid(
            "no models: pass --config FILE or --model DIR (this build embeds no default model)".into(),
        ));
    }
    for (i, m) in plan.iter().enumerate() {
        if m.name.is_empty() {
            return Err(ConfigError::Invalid(format!("model #{i} has an empty name")));
        }
        if plan[..i].iter().any(|o| o.name == m.name) {
            return Err(ConfigError::Invalid(format!("model name {:?} is used twice", m.name)));
        }
        parse_dtype(&m.dtype).map_err(|e| ConfigError::Invalid(format!("model {:?}: {e}", m.name)))?;
        if m.batching.max_batch == 0 || m.batching.queue_capacity == 0 {
            return Err(ConfigError::Invalid(format!(
                "model {:?}: max_batch and queue_capacity must be at least 1",
                m.name
            )));
        }
    }
    Ok(())
}

/// Loads the planned models. Embedded checkpoints are written to `embedded_dir`'s directory,
/// which must outlive the server.
pub fn load(plan: &[PlannedModel], embedded: Option<&embedded::Materialized>) -> Result<Vec<ModelSpec>, ConfigError> {
    plan.iter().map(|m| load_from(m, &resolve(m, embedded)?)).collect()
}

/// Where a planned model's checkpoint is: its directory and the `source` that `GetModel` shows.
#[derive(Debug, Clone)]
pub struct Resolved {
    /// The checkpoint directory.
    pub dir: PathBuf,
    /// A path, or `embedded:<name>`.
    pub source: String,
}

/// Finds a planned model's checkpoint directory.
pub fn resolve(m: &PlannedModel, embedded: Option<&embedded::Materialized>) -> Result<Resolved, ConfigError> {
    Ok(match &m.source {
        ModelSource::Dir(dir) => Resolved { dir: dir.clone(), source: dir.display().to_string() },
        ModelSource::Embedded(name) => {
            let dir = embedded
                .and_then(|e| e.models.iter().find(|(n, _)| n == name))
                .map(|(_, d)| d.clone())
                .ok_or_else(|| ConfigError::Invalid(format!("no embedded model {name:?} in this build")))?;
            Resolved { dir, source: format!("embedded:{name}") }
        }
    })
}

/// Loads one planned model from its resolved checkpoint (at start, and again on a hot reload).
pub fn load_from(m: &PlannedModel, at: &Resolved) -> Result<ModelSpec, ConfigError> {
    let Resolved { dir, source } = at;
    let load_err =
        |error| ConfigError::Load { name: m.name.clone(), source_path: source.clone(), error: Box::new(error) };
    let device = parse_device(&m.device)?;
    let opts = LoadOptions {
        device: device.clone(),
        tokenizer: m.tokenizer.clone(),
        unnorm_key: m.unnorm_key.clone(),
        dtype: parse_dtype(&m.dtype)?,
    };
    let t0 = std::time::Instant::now();
    let policy = a4a_models::load(dir, &opts).map_err(load_err)?;
    let version = checkpoint_version(dir).map_err(load_err)?;
    tracing::info!(
        model = %m.name,
        source = %source,
        family = %policy.spec().family,
        stage = %policy.spec().stage,
        version = %version,
        dtype = %policy.spec().dtype,
        secs = t0.elapsed().as_secs_f64(),
        peak_rss_bytes = a4a_models::peak_rss_bytes().unwrap_or(0),
        "loaded"
    );
    Ok(ModelSpec {
        name: m.name.clone(),
        policy: Arc::from(policy),
        source: source.clone(),
        version,
        device,
        batching: m.batching,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        serve: ServeArgs,
    }

    fn args(argv: &[&str]) -> ServeArgs {
        Cli::try_parse_from(std::iter::once("serve").chain(argv.iter().copied())).expect("parses").serve
    }

    #[test]
    fn toml_models_resolve_paths_and_defaults() {
        let text = r#"
            [[models]]
            name = "pi0"
            path = "ckpt/pi0"
            max_batch = 4
            max_delay_ms = 2

            [[models]]
            name = "octo"
            path = "/abs/octo"
            device = "cpu"
            queue_capacity = 3
        "#;
        let file = FileConfig::parse(text, Path::new("/etc/a4a/models.toml")).expect("parses");
        let plan = args(&["--max-batch", "16"]).plan(Some(&file)).expect("valid");
        assert_eq!(plan.len(), 2);
        assert_eq!(plan[0].source, ModelSource::Dir(PathBuf::from("/etc/a4a/ckpt/pi0")));
        assert_eq!(plan[0].batching.max_batch, 4);
        assert_eq!(plan[0].batching.max_delay, Duration::from_millis(2));
        assert_eq!(plan[0].batching.queue_capacity, DEFAULT_QUEUE_CAPACITY);
        assert_eq!(plan[1].source, ModelSource::Dir(PathBuf::from("/abs/octo")));
        assert_eq!(plan[1].batching.max_batch, 16);
        assert_eq!(plan[1].batching.queue_capacity, 3);
    }

    #[test]
    fn unknown_keys_and_duplicates_are_refused() {
        let bad = "[[models]]\nname = \"a\"\npath = \"x\"\nmax_batchh = 3\n";
        assert!(matches!(FileConfig::parse(bad, Path::new("m.toml")), Err(ConfigError::Parse { .. })));
        let twice = "[[models]]\nname = \"a\"\npath = \"x\"\n[[models]]\nname = \"a\"\npath = \"y\"\n";
        let file = FileConfig::parse(twice, Path::new("m.toml")).expect("parses");
        assert!(matches!(args(&[]).plan(Some(&file)), Err(ConfigError::Invalid(_))));
        let zero = "[[models]]\nname = \"a\"\npath = \"x\"\nmax_batch = 0\n";
        let file = FileConfig::parse(zero, Path::new("m.toml")).expect("parses");
        assert!(matches!(args(&[]).plan(Some(&file)), Err(ConfigError::Invalid(_))));
    }

    #[test]
    fn model_flags_name_models_after_their_directory() {
        let plan = args(&["--model", "ckpts/pi0_libero", "--model", "fast=other/dir"]).plan(None).expect("valid");
        assert_eq!(plan[0].name, "pi0_libero");
        assert_eq!(plan[1].name, "fast");
        assert_eq!(plan[1].source, ModelSource::Dir(PathBuf::from("other/dir")));
    }

    #[test]
    fn no_models_means_the_embedded_default() {
        match args(&[]).plan(None) {
            Ok(plan) => {
                assert_eq!(plan.iter().map(|m| m.name.as_str()).collect::<Vec<_>>(), embedded::names());
                assert!(plan.iter().all(|m| matches!(m.source, ModelSource::Embedded(_))));
            }
            Err(e) => {
                assert!(embedded::names().is_empty(), "{e}");
                assert!(e.to_string().contains("embeds no default model"));
            }
        }
    }

    #[test]
    fn limits_are_validated_and_passed_on() {
        for bad in [
            &["--max-message-bytes", "0"][..],
            &["--max-images", "0"],
            &["--max-request-pixels", "0"],
            &["--max-pixels-per-second", "0"],
            &["--max-instruction-bytes", "0"],
            &["--max-num-steps", "0"],
            &["--max-num-steps", "1000000000"],
            &["--preprocess-threads", "0"],
        ] {
            let e = args(bad).server_options().expect_err("refused");
            assert!(e.to_string().contains(bad[0]), "{e} should name {}", bad[0]);
        }
        let opts = args(&["--max-images", "3", "--max-num-steps", "20", "--max-instruction-bytes", "100"])
            .server_options()
            .expect("valid");
        assert_eq!(opts.limits.max_images, 3);
        assert_eq!(opts.limits.max_num_steps, Some(20));
        assert_eq!(opts.limits.max_instruction_bytes, 100);
        assert_eq!(opts.limits.max_message_bytes, DEFAULT_MAX_MESSAGE_BYTES);
    }

    #[test]
    fn dtype_per_model_from_toml_or_the_flag() {
        let text = "[[models]]\nname = \"a\"\npath = \"x\"\ndtype = \"bf16\"\n[[models]]\nname = \"b\"\npath = \"y\"\n";
        let file = FileConfig::parse(text, Path::new("m.toml")).expect("parses");
        let plan = args(&["--dtype", "f16"]).plan(Some(&file)).expect("valid");
        assert_eq!((plan[0].dtype.as_str(), plan[1].dtype.as_str()), ("bf16", "f16"));
        assert_eq!(args(&[]).plan(Some(&file)).expect("valid")[1].dtype, "f32");
        let bad = "[[models]]\nname = \"a\"\npath = \"x\"\ndtype = \"int8\"\n";
        let file = FileConfig::parse(bad, Path::new("m.toml")).expect("parses");
        let err = args(&[]).plan(Some(&file)).expect_err("int8 is no dtype").to_string();
        assert!(err.contains("model \"a\"") && err.contains("int8"), "{err}");
        assert!(matches!(parse_dtype("bfloat16"), Ok(DType::BF16)));
        assert!(matches!(parse_dtype("f32"), Ok(DType::F32)));
    }

    #[test]
    fn devices() {
        assert!(matches!(parse_device("cpu"), Ok(Device::Cpu)));
        assert!(parse_device("tpu").is_err());
        assert!(parse_device("cuda:x").is_err());
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn cuda_in_a_cpu_build_is_refused_in_one_line() {
        let e = parse_device("cuda:0").err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.starts_with("device \"cuda:0\": this a4a-server was built without cuda support"), "{e}");
        assert_eq!(e.lines().count(), 1, "{e}");
    }
}
