//! `a4a-server transfer`: turns a stage-one (affordance) checkpoint into the stage-two
//! initialisation in the family's native format, for the reference code to finetune
//! (`docs/model-formats.md`, "What `a4a-server transfer` writes").
//!
//! Shared tensors are copied byte for byte in their stored dtype, the point interfaces are
//! dropped, the native state/action interfaces are initialised as the reference initialises
//! them, and `config.json` loses its `a4a` block and nothing else. Other files are copied.
//! π0/π0.5 (LeRobot safetensors), OpenVLA/OFT (Hugging Face shards) and Octo (Flax msgpack).

use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::{Path, PathBuf};

use a4a_models::Family;
use a4a_models::affordance::{A4A_KEY, A4aConfig};
use a4a_models::checkpoint::read_json;
use anyhow::{Context, anyhow, bail};
use candle_core::safetensors::MmapedSafetensors;
use clap::Args;
use safetensors::tensor::{Dtype, TensorView};

/// LeRobot's single weights file.
const LEROBOT_WEIGHTS: &str = "model.safetensors";
/// LeRobot's default `max_state_dim` / `max_action_dim` when a config omits them.
const LEROBOT_DEFAULT_MAX_DIM: usize = 32;
/// Stage-one interfaces of π0/π0.5 (without the `model.` prefix).
const PI_POINT_INTERFACES: [&str; 3] = ["point_state_proj", "residual_in_proj", "residual_out_proj"];
/// Stage-two interfaces of π0/π0.5 that must not already exist in a stage-one file.
const PI_NATIVE_INTERFACES: [&str; 3] = ["state_proj", "action_in_proj", "action_out_proj"];
/// Mixes `--seed` into per-tensor seeds (the 64-bit golden ratio), so tensors get unrelated streams.
const SEED_MIX: u64 = 0x9E37_79B9_7F4A_7C15;
/// Stem of the Hugging Face weights (`model.safetensors` or `model-*-of-*.safetensors` + index).
const HF_WEIGHTS_STEM: &str = "model";
/// OpenVLA's point projector inside the model safetensors.
const OPENVLA_POINT_PREFIX: &str = "point_projector.";
/// OFT's stage-one component files.
const OFT_POINT_FILES: [&str; 2] = ["point_projector--", "residual_head--"];
/// Flax msgpack extension type of an ndarray leaf (`flax.serialization`).
const FLAX_EXT_NDARRAY: i8 = 1;
/// Octo's stage-one leaves under `octo_transformer`, and its stage-one head.
const OCTO_POINT_LEAVES: [&str; 2] = ["obs_points_projection", "obs_points_pos_embedding"];
const OCTO_POINT_HEAD: &str = "heads_points";
/// Flax's `nn.initializers.normal(0.2)` of octo's learnable FourierFeatures.
const FOURIER_INIT_STD: f32 = 0.2;
/// `truncated_normal` cuts at ±2 standard normals; this is the std of what is left, which
/// `variance_scaling` divides by (jax.nn.initializers).
const TRUNCATED_STD: f64 = 0.879_625_661_034_239_8;

/// Arguments of `a4a-server transfer`.
#[derive(Args, Debug)]
pub struct TransferArgs {
    /// Stage-one checkpoint directory (its config.json has an `a4a` block).
    #[arg(long)]
    from: PathBuf,
    /// Output directory; created, and must be empty if it exists.
    #[arg(long)]
    to: PathBuf,
    /// Seed of the fresh initialisation of the native interfaces.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// What a transfer did.
#[derive(Debug)]
pub struct Report {
    /// The checkpoint's family.
    pub family: Family,
    /// Tensors copied unchanged.
    pub copied: usize,
    /// Point-interface tensors left out.
    pub dropped: Vec<String>,
    /// Freshly initialised tensors and their shapes.
    pub initialised: Vec<(String, Vec<usize>)>,
}

/// Runs the command.
pub fn run(args: TransferArgs) -> anyhow::Result<()> {
    let report = transfer(&args.from, &args.to, args.seed)?;
    tracing::info!(
        family = %report.family,
        copied = report.copied,
        dropped = ?report.dropped,
        initialised = ?report.initialised.iter().map(|(k, _)| k.as_str()).collect::<Vec<_>>(),
        out = %args.to.display(),
        "transferred"
    );
    Ok(())
}

/// Writes the stage-two initialisation of the stage-one checkpoint `from` into `to`.
pub fn transfer(from: &Path, to: &Path, seed: u64) -> anyhow::Result<Report> {
    let config_path = from.join("config.json");
    let mut config: serde_json::Value = read_json(&config_path)?;
    let a4a = A4aConfig::from_config(&config, &config_path)?
        .ok_or_else(|| anyhow!("{}: no `{A4A_KEY}` block, so not a stage-one checkpoint", config_path.display()))?;
    let family = a4a_models::policies::detect(from)?;
    prepare_output(from, to)?;
    let report = match family {
        Family::Octo => transfer_octo(from, to, seed)?,
        Family::Pi0 | Family::Pi05 => {
            let report = transfer_lerobot(from, to, &config, &a4a, family, seed)?;
            copy_tree(from, to, &|name| name == "config.json" || name == LEROBOT_WEIGHTS)?;
            report
        }
        _ => {
            let report = transfer_prismatic(from, to, family)?;
            copy_tree(from, to, &|name| {
                name == "config.json"
                    || is_hf_weights(name)
                    || (family == Family::OpenVlaOft && OFT_POINT_FILES.iter().any(|p| name.starts_with(p)))
            })?;
            report
        }
    };
    if let Some(obj) = config.as_object_mut() {
        obj.remove(A4A_KEY);
    }
    let text = serde_json::to_string_pretty(&config)?;
    std::fs::write(to.join("config.json"), text + "\n").with_context(|| format!("writing {}", to.display()))?;
    Ok(report)
}

/// Octo: the Flax msgpack tree without `obs_points_*` and `heads_points`, with `heads_action`
/// initialised the way octo's modules initialise it (xavier-uniform outer Dense kernels,
/// LeCun-normal block kernels, zero biases, unit LayerNorm scales, normal(0.2) Fourier kernel) for
/// the native head of config.json. Other files, and the other files of the step directory, are
/// copied.
fn transfer_octo(from: &Path, to: &Path, seed: u64) -> anyhow::Result<Report> {
    use a4a_models::policies::octo::DirConfig;
    use rmpv::Value;

    let config_path = from.join("config.json");
    let settings = DirConfig::read(&config_path)?.settings(&config_path)?;
    let head = &settings.model.head;
    let ckpt = a4a_models::flax::latest_checkpoint(from)?;
    let bytes = std::fs::read(&ckpt).with_context(|| format!("reading {}", ckpt.display()))?;
    let root =
        rmpv::decode::read_value(&mut bytes.as_slice()).with_context(|| format!("{}: not msgpack", ckpt.display()))?;
    let Value::Map(entries) = root else { bail!("{}: the parameter tree is not a map", ckpt.display()) };
    let key_is = |k: &Value, name: &str| k.as_str() == Some(name);
    if !entries.iter().any(|(k, _)| key_is(k, OCTO_POINT_HEAD)) {
        bail!("{}: no `{OCTO_POINT_HEAD}`, so not a stage-one Octo", ckpt.display());
    }
    let mut dropped = Vec::new();
    let mut copied = 0;
    let mut kept: Vec<(Value, Value)> = Vec::new();
    for (k, v) in entries {
        let name = k.as_str().unwrap_or_default().to_string();
        if name == OCTO_POINT_HEAD || name == format!("heads_{}", head.name) {
            dropped.push(name);
            continue;
        }
        let v = match (name.as_str(), v) {
            ("octo_transformer", Value::Map(children)) => {
                let (gone, rest): (Vec<_>, Vec<_>) =
                    children.into_iter().partition(|(c, _)| OCTO_POINT_LEAVES.iter().any(|p| key_is(c, p)));
                dropped
                    .extend(gone.iter().map(|(c, _)| format!("octo_transformer.{}", c.as_str().unwrap_or_default())));
                copied += rest.len();
                Value::Map(rest)
            }
            (_, v) => {
                copied += 1;
                v
            }
        };
        kept.push((k, v));
    }
    if dropped.len() < 1 + OCTO_POINT_LEAVES.len() {
        bail!("{}: the stage-one tree lacks some of {OCTO_POINT_LEAVES:?}", ckpt.display());
    }

    // The native head: ScoreActor(FourierFeatures, MLP((2t, t)), MLPResNet) of octo's diffusion.py.
    let (t, h, d) = (head.time_dim, head.hidden_dim, settings.model.token_embedding_size);
    let out = head.action_horizon * head.action_dim;
    let mut init = HeadInit { seed, counter: 0, initialised: Vec::new() };
    let time = map(vec![("kernel", init.param("time_preprocess.kernel", &[t / 2, 1], Init::Normal(FOURIER_INIT_STD)))]);
    let cond = map(vec![
        ("Dense_0", init.dense("cond_encoder.Dense_0", t, 2 * t, Init::XavierUniform)),
        ("Dense_1", init.dense("cond_encoder.Dense_1", 2 * t, t, Init::XavierUniform)),
    ]);
    let mut reverse =
        vec![("Dense_0".to_string(), init.dense("reverse_network.Dense_0", t + d + out, h, Init::XavierUniform))];
    for i in 0..head.num_blocks {
        let p = format!("reverse_network.MLPResNetBlock_{i}");
        let mut block = vec![
            ("Dense_0", init.dense(&format!("{p}.Dense_0"), h, 4 * h, Init::LecunNormal)),
            ("Dense_1", init.dense(&format!("{p}.Dense_1"), 4 * h, h, Init::LecunNormal)),
        ];
        if head.use_layer_norm {
            let scale = init.constant(&format!("{p}.LayerNorm_0.scale"), h, 1.0);
            let bias = init.constant(&format!("{p}.LayerNorm_0.bias"), h, 0.0);
            block.push(("LayerNorm_0", map(vec![("bias", bias), ("scale", scale)])));
        }
        reverse.push((format!("MLPResNetBlock_{i}"), map(block)));
    }
    reverse.push(("Dense_1".to_string(), init.dense("reverse_network.Dense_1", h, out, Init::XavierUniform)));
    let reverse = Value::Map(sorted(reverse.into_iter().map(|(k, v)| (Value::from(k), v)).collect()));
    let diffusion = map(vec![("cond_encoder", cond), ("reverse_network", reverse), ("time_preprocess", time)]);
    kept.push((Value::from(format!("heads_{}", head.name)), map(vec![("diffusion_model", diffusion)])));
    let initialised = init.initialised;

    let rel = ckpt.strip_prefix(from).context("checkpoint outside the directory")?.to_path_buf();
    let step_dir = rel.components().next().map(|c| c.as_os_str().to_string_lossy().into_owned()).unwrap_or_default();
    let out_ckpt = to.join(&rel);
    let out_dir = out_ckpt.parent().context("checkpoint without a directory")?;
    std::fs::create_dir_all(out_dir)?;
    copy_tree(from.join(&step_dir).as_path(), to.join(&step_dir).as_path(), &|_| false)?;
    let mut buf = Vec::with_capacity(bytes.len());
    rmpv::encode::write_value(&mut buf, &Value::Map(sorted(kept)))?;
    std::fs::write(&out_ckpt, buf).with_context(|| format!("writing {}", out_ckpt.display()))?;
    copy_tree(from, to, &|name| name == "config.json" || name == step_dir)?;
    Ok(Report { family: Family::Octo, copied, dropped, initialised })
}

/// Fresh leaves of the Octo head, each from its own seeded stream, recorded for the report.
struct HeadInit {
    seed: u64,
    counter: u64,
    initialised: Vec<(String, Vec<usize>)>,
}

impl HeadInit {
    fn leaf(&mut self, path: &str, shape: &[usize], values: &[f32]) -> rmpv::Value {
        self.initialised.push((format!("heads_action.diffusion_model.{path}"), shape.to_vec()));
        flax_leaf(shape, values)
    }

    fn param(&mut self, path: &str, shape: &[usize], kind: Init) -> rmpv::Value {
        self.counter += 1;
        let values = init_values(kind, shape, self.seed.wrapping_mul(SEED_MIX).wrapping_add(self.counter));
        self.leaf(path, shape, &values)
    }

    fn constant(&mut self, path: &str, n: usize, value: f32) -> rmpv::Value {
        self.leaf(path, &[n], &vec![value; n])
    }

    /// `nn.Dense`: kernel `(in, out)` from `kind`, zero bias.
    fn dense(&mut self, path: &str, d_in: usize, d_out: usize, kind: Init) -> rmpv::Value {
        let kernel = self.param(&format!("{path}.kernel"), &[d_in, d_out], kind);
        let bias = self.constant(&format!("{path}.bias"), d_out, 0.0);
        map(vec![("bias", bias), ("kernel", kernel)])
    }
}

/// Initialisers of octo's diffusion head (flax.linen / jax.nn.initializers).
#[derive(Debug, Clone, Copy)]
enum Init {
    /// `normal(std)`.
    Normal(f32),
    /// `xavier_uniform()`: uniform in ±sqrt(6 / (fan_in + fan_out)).
    XavierUniform,
    /// `lecun_normal()`: truncated normal, std sqrt(1 / fan_in).
    LecunNormal,
}

/// Values of a `(fan_in, fan_out)` (or any 2-D) parameter.
fn init_values(kind: Init, shape: &[usize], seed: u64) -> Vec<f32> {
    let n: usize = shape.iter().product();
    let (fan_in, fan_out) = (shape[0] as f32, shape.get(1).copied().unwrap_or(1) as f32);
    match kind {
        Init::Normal(std) => a4a_models::sampling::gaussian(Some(seed), n).into_iter().map(|x| x * std).collect(),
        Init::XavierUniform => a4a_models::sampling::uniform(seed, n, (6.0 / (fan_in + fan_out)).sqrt()),
        Init::LecunNormal => {
            let std = (1.0 / fan_in).sqrt() / TRUNCATED_STD as f32;
            let mut out = Vec::with_capacity(n);
            let mut round = 0u64;
            while out.len() < n {
                let draws = a4a_models::sampling::gaussian(Some(seed.wrapping_add(round << 32)), 2 * n + 16);
                out.extend(draws.into_iter().filter(|x| x.abs() <= 2.0).map(|x| x * std));
                round += 1;
            }
            out.truncate(n);
            out
        }
    }
}

/// One Flax ndarray leaf: extension 1 holding msgpack `[shape, "float32", C-order bytes]`.
fn flax_leaf(shape: &[usize], values: &[f32]) -> rmpv::Value {
    use rmpv::Value;
    let payload = Value::Array(vec![
        Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        Value::from("float32"),
        Value::Binary(values.iter().flat_map(|v| v.to_le_bytes()).collect()),
    ]);
    let mut buf = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut buf, &payload);
    Value::Ext(FLAX_EXT_NDARRAY, buf)
}

fn map(entries: Vec<(&str, rmpv::Value)>) -> rmpv::Value {
    rmpv::Value::Map(sorted(entries.into_iter().map(|(k, v)| (rmpv::Value::from(k), v)).collect()))
}

/// Map entries in key order, as flax writes them.
fn sorted(mut entries: Vec<(rmpv::Value, rmpv::Value)>) -> Vec<(rmpv::Value, rmpv::Value)> {
    entries.sort_by(|a, b| a.0.as_str().cmp(&b.0.as_str()));
    entries
}

fn is_hf_weights(name: &str) -> bool {
    name.starts_with(HF_WEIGHTS_STEM) && (name.ends_with(".safetensors") || name.ends_with(".safetensors.index.json"))
}

/// OpenVLA / OpenVLA-OFT: the backbone shards without `point_projector.*` (OpenVLA), the index
/// rewritten to match; OFT's point projector and residual head files are left behind (OFT's
/// finetuning script creates and initialises its proprio projector and action head itself).
fn transfer_prismatic(from: &Path, to: &Path, family: Family) -> anyhow::Result<Report> {
    let files = a4a_models::checkpoint::safetensors_files(from, HF_WEIGHTS_STEM)?;
    let mut opened = Vec::with_capacity(files.len());
    for path in &files {
        // SAFETY: read-only mapping of a checkpoint nobody is expected to truncate meanwhile.
        let st = unsafe { MmapedSafetensors::new(path) }.with_context(|| format!("opening {}", path.display()))?;
        let mut names: Vec<String> = st.tensors().into_iter().map(|(n, _)| n).collect();
        names.sort();
        opened.push((path, st, names));
    }
    let mut dropped: Vec<String> =
        opened.iter().flat_map(|(_, _, n)| n.iter().filter(|n| n.starts_with(OPENVLA_POINT_PREFIX)).cloned()).collect();
    if family == Family::OpenVla && dropped.is_empty() {
        bail!("{}: no `{OPENVLA_POINT_PREFIX}*` tensors, so not a stage-one OpenVLA", from.display());
    }
    if family == Family::OpenVlaOft {
        let mut names: Vec<String> = std::fs::read_dir(from)?
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| OFT_POINT_FILES.iter().any(|p| n.starts_with(p)))
            .collect();
        names.sort();
        for prefix in OFT_POINT_FILES {
            if !names.iter().any(|n| n.starts_with(prefix)) {
                bail!("{}: no {prefix}* file, so not a stage-one OpenVLA-OFT", from.display());
            }
        }
        dropped.extend(names);
    }

    let mut copied = 0;
    let mut kept_files: BTreeMap<String, (Vec<String>, usize)> = BTreeMap::new();
    for (path, st, names) in &opened {
        let file_name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let out = to.join(&file_name);
        let kept: Vec<String> = names.iter().filter(|n| !n.starts_with(OPENVLA_POINT_PREFIX)).cloned().collect();
        let mut bytes = 0;
        let mut views: BTreeMap<String, TensorView<'_>> = BTreeMap::new();
        for name in &kept {
            let view = st.get(name).with_context(|| format!("{}: {name}", path.display()))?;
            bytes += view.data().len();
            views.insert(name.clone(), view);
        }
        if kept.len() == names.len() {
            std::fs::copy(path, &out).with_context(|| format!("copying {}", path.display()))?;
        } else if !kept.is_empty() {
            let metadata = read_metadata(path)?;
            safetensors::serialize_to_file(views, metadata, &out)
                .with_context(|| format!("writing {}", out.display()))?;
        }
        copied += kept.len();
        if !kept.is_empty() {
            kept_files.insert(file_name, (kept, bytes));
        }
    }
    let index_name = format!("{HF_WEIGHTS_STEM}.safetensors.index.json");
    if from.join(&index_name).is_file() {
        let mut index: serde_json::Value = read_json(&from.join(&index_name))?;
        let weight_map: BTreeMap<String, serde_json::Value> = kept_files
            .iter()
            .flat_map(|(file, (names, _))| {
                names.iter().map(move |n| (n.clone(), serde_json::Value::from(file.clone())))
            })
            .collect();
        let total: usize = kept_files.values().map(|(_, b)| b).sum();
        index["weight_map"] = serde_json::Value::Object(weight_map.into_iter().collect());
        index["metadata"]["total_size"] = serde_json::Value::from(total);
        std::fs::write(to.join(&index_name), serde_json::to_string_pretty(&index)? + "\n")?;
    }
    Ok(Report { family, copied, dropped, initialised: Vec::new() })
}

/// π0 / π0.5: one `model.safetensors`, keys with or without the `model.` prefix.
fn transfer_lerobot(
    from: &Path,
    to: &Path,
    config: &serde_json::Value,
    a4a: &A4aConfig,
    family: Family,
    seed: u64,
) -> anyhow::Result<Report> {
    let path = from.join(LEROBOT_WEIGHTS);
    // SAFETY: read-only mapping of a checkpoint nobody is expected to truncate meanwhile.
    let st = unsafe { MmapedSafetensors::new(&path) }.with_context(|| format!("opening {}", path.display()))?;
    let mut names: Vec<String> = st.tensors().into_iter().map(|(n, _)| n).collect();
    names.sort();
    let prefix = if names.iter().any(|n| n == "model.residual_in_proj.weight") { "model." } else { "" };
    let shape = |module: &str, param: &str| -> anyhow::Result<Vec<usize>> {
        let key = format!("{prefix}{module}.{param}");
        let view = st.get(&key).map_err(|_| anyhow!("{}: missing tensor `{key}`", path.display()))?;
        Ok(view.shape().to_vec())
    };
    let expect = |module: &str, param: &str, want: &[usize]| -> anyhow::Result<()> {
        let found = shape(module, param)?;
        if found != want {
            bail!("{}: tensor `{prefix}{module}.{param}` has shape {found:?}, expected {want:?}", path.display());
        }
        Ok(())
    };
    let w_e = *shape("residual_in_proj", "weight")?.first().unwrap_or(&0);
    let residual = a4a.residual_dim();
    expect("residual_in_proj", "weight", &[w_e, residual])?;
    expect("residual_in_proj", "bias", &[w_e])?;
    expect("residual_out_proj", "weight", &[residual, w_e])?;
    expect("residual_out_proj", "bias", &[residual])?;
    let w_p = *shape("point_state_proj", "weight")?.first().unwrap_or(&0);
    expect("point_state_proj", "weight", &[w_p, a4a.point_state_len()])?;
    expect("point_state_proj", "bias", &[w_p])?;
    for module in PI_NATIVE_INTERFACES {
        let stem = format!("{prefix}{module}.");
        if let Some(key) = names.iter().find(|n| n.starts_with(&stem)) {
            bail!("{}: a stage-one checkpoint must not contain the stage-two tensor `{key}`", path.display());
        }
    }

    let dim = |key: &str| -> anyhow::Result<usize> {
        match config.get(key) {
            None => Ok(LEROBOT_DEFAULT_MAX_DIM),
            Some(v) => v.as_u64().map(|d| d as usize).ok_or_else(|| anyhow!("config.json: `{key}` is not a count")),
        }
    };
    let (max_state, max_action) = (dim("max_state_dim")?, dim("max_action_dim")?);
    // (module, out, in): nn.Linear(in, out), initialised by PyTorch's default.
    let mut fresh: Vec<(&str, usize, usize)> = Vec::new();
    if family == Family::Pi0 {
        fresh.push(("state_proj", w_e, max_state));
    }
    fresh.push(("action_in_proj", w_e, max_action));
    fresh.push(("action_out_proj", max_action, w_e));

    let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (module, out_dim, in_dim) in fresh {
        let bound = 1.0 / (in_dim as f32).sqrt();
        for (param, shape) in [("weight", vec![out_dim, in_dim]), ("bias", vec![out_dim])] {
            let n: usize = shape.iter().product();
            let tensor_seed = seed.wrapping_mul(SEED_MIX).wrapping_add(owned.len() as u64);
            let values = a4a_models::sampling::uniform(tensor_seed, n, bound);
            owned.push((
                format!("{prefix}{module}.{param}"),
                shape,
                values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ));
        }
    }

    let dropped: Vec<String> = names
        .iter()
        .filter(|n| PI_POINT_INTERFACES.iter().any(|m| n.starts_with(&format!("{prefix}{m}."))))
        .cloned()
        .collect();
    let mut views: BTreeMap<String, TensorView<'_>> = BTreeMap::new();
    for name in names.iter().filter(|n| !dropped.contains(n)) {
        views.insert(name.clone(), st.get(name).with_context(|| format!("{}: {name}", path.display()))?);
    }
    let copied = views.len();
    for (name, shape, bytes) in &owned {
        views.insert(name.clone(), TensorView::new(Dtype::F32, shape.clone(), bytes)?);
    }
    let metadata = read_metadata(&path)?;
    let out = to.join(LEROBOT_WEIGHTS);
    safetensors::serialize_to_file(views, metadata, &out).with_context(|| format!("writing {}", out.display()))?;
    Ok(Report {
        family,
        copied,
        dropped,
        initialised: owned.into_iter().map(|(name, shape, _)| (name, shape)).collect(),
    })
}

/// The `__metadata__` of a safetensors file (LeRobot writes `{"format": "pt"}`), read from the
/// header alone.
fn read_metadata(path: &Path) -> anyhow::Result<Option<HashMap<String, String>>> {
    let mut file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut len = [0u8; 8];
    file.read_exact(&mut len).with_context(|| format!("{}: reading the header length", path.display()))?;
    let len = usize::try_from(u64::from_le_bytes(len))?;
    let mut header = vec![0u8; len];
    file.read_exact(&mut header).with_context(|| format!("{}: reading the header", path.display()))?;
    let header: serde_json::Value =
        serde_json::from_slice(&header).with_context(|| format!("{}: header", path.display()))?;
    Ok(header.get("__metadata__").and_then(|m| serde_json::from_value(m.clone()).ok()))
}

fn prepare_output(from: &Path, to: &Path) -> anyhow::Result<()> {
    if to.exists() {
        if std::fs::canonicalize(to)? == std::fs::canonicalize(from)? {
            bail!("--to must differ from --from");
        }
        if std::fs::read_dir(to)?.next().is_some() {
            bail!("{}: output directory is not empty", to.display());
        }
    }
    std::fs::create_dir_all(to).with_context(|| format!("creating {}", to.display()))
}

/// Copies every file and folder of `from` into `to` except the top-level names `skip` accepts.
fn copy_tree(from: &Path, to: &Path, skip: &dyn Fn(&str) -> bool) -> anyhow::Result<()> {
    for entry in std::fs::read_dir(from).with_context(|| format!("reading {}", from.display()))? {
        let entry = entry?;
        let name = entry.file_name();
        if skip(&name.to_string_lossy()) {
            continue;
        }
        let (src, dst) = (entry.path(), to.join(&name));
        if entry.file_type()?.is_dir() {
            std::fs::create_dir_all(&dst)?;
            copy_tree(&src, &dst, &|_| false)?;
        } else {
            std::fs::copy(&src, &dst).with_context(|| format!("copying {}", src.display()))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::SafeTensors;

    const N: usize = 4;
    const C: usize = 2;
    const H: usize = 3;
    const W_E: usize = 8;
    const W_V: usize = 12;

    fn a4a_block() -> serde_json::Value {
        serde_json::json!({
            "format_version": 1, "stage": "affordance", "num_points": N, "context_frames": C, "horizon": H,
            "frame": "camera", "point_stats": {"mean": [0, 0, 0.8], "std": [0.2, 0.2, 0.3]},
            "residual_stats": {"normalization": "mean_std", "mean": [0, 0, 0], "std": [0.01, 0.01, 0.01]}
        })
    }

    fn f32_bytes(n: usize, start: f32) -> Vec<u8> {
        (0..n).flat_map(|i| (start + i as f32 * 0.5).to_le_bytes()).collect()
    }

    /// A tiny stage-one directory: a few backbone tensors (F32 and BF16), the point interfaces.
    fn stage_one(dir: &Path, family: &str, prefix: &str, extra: &[(&str, Vec<usize>)]) {
        std::fs::create_dir_all(dir.join("sub")).unwrap();
        let w_p = if family == "pi05" { W_V } else { W_E };
        let config = serde_json::json!({
            "type": family, "max_state_dim": 6, "max_action_dim": 5, "chunk_size": 10, "a4a": a4a_block(),
            "tokenizer_max_length": 48
        });
        std::fs::write(dir.join("config.json"), serde_json::to_string(&config).unwrap()).unwrap();
        std::fs::write(dir.join("policy_preprocessor.json"), "{\"steps\": []}").unwrap();
        std::fs::write(dir.join("sub/notes.txt"), "kept").unwrap();
        let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = vec![
            (
                format!("{prefix}paligemma_with_expert.gemma_expert.model.norm.weight"),
                Dtype::F32,
                vec![W_E],
                f32_bytes(W_E, 1.0),
            ),
            (
                format!("{prefix}paligemma_with_expert.paligemma.lm_head.weight"),
                Dtype::BF16,
                vec![3, 2],
                vec![1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12],
            ),
            (
                format!("{prefix}action_time_mlp_in.weight"),
                Dtype::F32,
                vec![W_E, 2 * W_E],
                f32_bytes(2 * W_E * W_E, -3.0),
            ),
            (
                format!("{prefix}point_state_proj.weight"),
                Dtype::F32,
                vec![w_p, N * (3 * C + 1)],
                f32_bytes(w_p * N * (3 * C + 1), 0.0),
            ),
            (format!("{prefix}point_state_proj.bias"), Dtype::F32, vec![w_p], f32_bytes(w_p, 0.0)),
            (format!("{prefix}residual_in_proj.weight"), Dtype::F32, vec![W_E, N * 3], f32_bytes(W_E * N * 3, 0.0)),
            (format!("{prefix}residual_in_proj.bias"), Dtype::F32, vec![W_E], f32_bytes(W_E, 0.0)),
            (format!("{prefix}residual_out_proj.weight"), Dtype::F32, vec![N * 3, W_E], f32_bytes(W_E * N * 3, 0.0)),
            (format!("{prefix}residual_out_proj.bias"), Dtype::F32, vec![N * 3], f32_bytes(N * 3, 0.0)),
        ];
        for (name, shape) in extra {
            let n = shape.iter().product();
            tensors.retain(|(k, ..)| k != name);
            tensors.push((name.to_string(), Dtype::F32, shape.clone(), f32_bytes(n, 0.0)));
        }
        let views: Vec<(String, TensorView<'_>)> =
            tensors.iter().map(|(k, d, s, b)| (k.clone(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
        let meta = HashMap::from([("format".to_string(), "pt".to_string())]);
        safetensors::serialize_to_file(views, Some(meta), &dir.join(LEROBOT_WEIGHTS)).unwrap();
    }

    fn tmp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("a4a-transfer-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn pi0_transfer_copies_drops_and_initialises() {
        let root = tmp("pi0");
        let (from, to) = (root.join("stage1"), root.join("stage2"));
        stage_one(&from, "pi0", "model.", &[]);
        let report = transfer(&from, &to, 0).unwrap();
        assert_eq!(report.family, Family::Pi0);
        assert_eq!((report.copied, report.dropped.len()), (3, 6));

        let src_bytes = std::fs::read(from.join(LEROBOT_WEIGHTS)).unwrap();
        let out_bytes = std::fs::read(to.join(LEROBOT_WEIGHTS)).unwrap();
        let (src, out) = (SafeTensors::deserialize(&src_bytes).unwrap(), SafeTensors::deserialize(&out_bytes).unwrap());
        let mut names: Vec<&str> = out.names();
        names.sort();
        assert_eq!(
            names,
            [
                "model.action_in_proj.bias",
                "model.action_in_proj.weight",
                "model.action_out_proj.bias",
                "model.action_out_proj.weight",
                "model.action_time_mlp_in.weight",
                "model.paligemma_with_expert.gemma_expert.model.norm.weight",
                "model.paligemma_with_expert.paligemma.lm_head.weight",
                "model.state_proj.bias",
                "model.state_proj.weight",
            ]
        );
        for kept in ["model.action_time_mlp_in.weight", "model.paligemma_with_expert.paligemma.lm_head.weight"] {
            let (a, b) = (src.tensor(kept).unwrap(), out.tensor(kept).unwrap());
            assert_eq!((a.dtype(), a.shape(), a.data()), (b.dtype(), b.shape(), b.data()), "{kept}");
        }
        for (name, shape, fan_in) in [
            ("model.state_proj.weight", vec![W_E, 6], 6),
            ("model.state_proj.bias", vec![W_E], 6),
            ("model.action_in_proj.weight", vec![W_E, 5], 5),
            ("model.action_out_proj.weight", vec![5, W_E], W_E),
            ("model.action_out_proj.bias", vec![5], W_E),
        ] {
            let t = out.tensor(name).unwrap();
            assert_eq!((t.dtype(), t.shape()), (Dtype::F32, shape.as_slice()), "{name}");
            let v: Vec<f32> = t.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
            let bound = 1.0 / (fan_in as f32).sqrt();
            assert!(v.iter().all(|x| x.abs() <= bound), "{name}");
            assert!(v.iter().any(|&x| x != v[0]), "{name} is constant");
        }
        let (_, meta) = SafeTensors::read_metadata(&out_bytes).unwrap();
        assert_eq!(meta.metadata().as_ref().and_then(|m| m.get("format")).map(String::as_str), Some("pt"));

        let config: serde_json::Value = read_json(&to.join("config.json")).unwrap();
        let mut expected: serde_json::Value = read_json(&from.join("config.json")).unwrap();
        expected.as_object_mut().unwrap().remove("a4a");
        assert_eq!(config, expected);
        assert_eq!(std::fs::read_to_string(to.join("sub/notes.txt")).unwrap(), "kept");
        assert!(to.join("policy_preprocessor.json").is_file());

        // Reproducible for a seed, different across seeds.
        let again = root.join("again");
        transfer(&from, &again, 0).unwrap();
        assert_eq!(std::fs::read(again.join(LEROBOT_WEIGHTS)).unwrap(), out_bytes);
        let other = root.join("other");
        transfer(&from, &other, 1).unwrap();
        assert_ne!(std::fs::read(other.join(LEROBOT_WEIGHTS)).unwrap(), out_bytes);
        std::fs::remove_dir_all(&root).ok();
    }

    #[test]
    fn pi05_transfer_without_prefix_has_no_state_proj() {
        let root = tmp("pi05");
        let (from, to) = (root.join("stage1"), root.join("stage2"));
        stage_one(&from, "pi05", "", &[]);
        let report = transfer(&from, &to, 3).unwrap();
        assert_eq!(report.family, Family::Pi05);
        let names: Vec<&str> = report.initialised.iter().map(|(k, _)| k.as_str()).collect();
        assert_eq!(
            names,
            ["action_in_proj.weight", "action_in_proj.bias", "action_out_proj.weight", "action_out_proj.bias"]
        );
        assert_eq!(report.initialised[0].1, vec![W_E, 5]);
        std::fs::remove_dir_all(&root).ok();
    }

    #[test]
    fn transfer_refuses_what_it_cannot_do() {
        let root = tmp("errors");
        let check = |name: &str, extra: &[(&str, Vec<usize>)], needle: &str| {
            let from = root.join(name);
            stage_one(&from, "pi0", "model.", extra);
            let err = format!("{:#}", transfer(&from, &root.join(format!("{name}-out")), 0).unwrap_err());
            assert!(err.contains(needle), "{name}: {err}");
        };
        check(
            "native",
            &[("model.state_proj.weight", vec![W_E, 6])],
            "must not contain the stage-two tensor `model.state_proj.weight`",
        );
        check(
            "shape",
            &[("model.residual_out_proj.weight", vec![N * 3 + 1, W_E])],
            "has shape [13, 8], expected [12, 8]",
        );
        check("points", &[("model.point_state_proj.weight", vec![W_E, 5])], "expected [8, 28]");

        let from = root.join("ok");
        stage_one(&from, "pi0", "model.", &[]);
        let busy = root.join("busy");
        std::fs::create_dir_all(&busy).unwrap();
        std::fs::write(busy.join("x"), "").unwrap();
        assert!(format!("{:#}", transfer(&from, &busy, 0).unwrap_err()).contains("not empty"));
        assert!(format!("{:#}", transfer(&from, &from, 0).unwrap_err()).contains("must differ"));

        let mut config: serde_json::Value = read_json(&from.join("config.json")).unwrap();
        config.as_object_mut().unwrap().remove("a4a");
        std::fs::write(from.join("config.json"), config.to_string()).unwrap();
        let err = format!("{:#}", transfer(&from, &root.join("plain-out"), 0).unwrap_err());
        assert!(err.contains("no `a4a` block"), "{err}");
        assert!(!root.join("plain-out").exists());
        std::fs::remove_dir_all(&root).ok();
    }
}
