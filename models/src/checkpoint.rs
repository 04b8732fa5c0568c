//! Checkpoint directories: JSON configs and safetensors weights (single or sharded).

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};
use serde::de::DeserializeOwned;

use crate::error::{PolicyError, Result};

/// Resident and peak resident memory of this process (`VmRSS`, `VmHWM` of `/proc/self/status`),
/// in bytes; `None` where that file does not exist.
pub fn memory_usage() -> Option<(u64, u64)> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let field = |name: &str| -> Option<u64> {
        let value = status.lines().find_map(|l| l.strip_prefix(name))?;
        let kb: u64 = value.trim().trim_end_matches("kB").trim().parse().ok()?;
        Some(kb * 1024)
    };
    Some((field("VmRSS:")?, field("VmHWM:")?))
}

/// Reads and parses a JSON file; errors name the file.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| PolicyError::checkpoint(path, e.to_string()))?;
    serde_json::from_str(&text).map_err(|e| PolicyError::checkpoint(path, format!("invalid JSON: {e}")))
}

/// Reads a `tokenizer.json`; errors name the file.
///
/// The `tokenizers` parser panics on some malformed files (its decoder deserializer `expect`s
/// an inner parse), so the parse runs under `catch_unwind`: a guard around that third-party
/// parser only, turning a bad file into a checkpoint error instead of a crash.
pub fn read_tokenizer(path: &Path) -> Result<tokenizers::Tokenizer> {
    match std::panic::catch_unwind(|| tokenizers::Tokenizer::from_file(path)) {
        Ok(Ok(tokenizer)) => Ok(tokenizer),
        Ok(Err(e)) => Err(PolicyError::checkpoint(path, format!("not a readable tokenizer.json: {e}"))),
        Err(_) => {
            Err(PolicyError::checkpoint(path, "not a readable tokenizer.json: the tokenizers parser failed on it"))
        }
    }
}

/// `tokenizer.encode(text, add_special_tokens)`, a panic of the `tokenizers` crate turned into an
/// error: a post-processor template naming a special token the file does not define parses
/// fine and panics at encode time (a map lookup), on a request, not at load.
pub fn encode(tokenizer: &tokenizers::Tokenizer, text: &str, add_special_tokens: bool) -> Result<tokenizers::Encoding> {
    let run = std::panic::AssertUnwindSafe(|| tokenizer.encode(text, add_special_tokens));
    match std::panic::catch_unwind(run) {
        Ok(Ok(encoding)) => Ok(encoding),
        Ok(Err(e)) => Err(PolicyError::Tokenizer(e.to_string())),
        Err(_) => Err(PolicyError::Tokenizer(
            "the tokenizers library failed on this text (the model's tokenizer.json is malformed)".into(),
        )),
    }
}

/// The safetensors files of a model directory: `<stem>.safetensors`, or the shards listed in
/// `<stem>.safetensors.index.json`.
pub fn safetensors_files(dir: &Path, stem: &str) -> Result<Vec<PathBuf>> {
    let single = dir.join(format!("{stem}.safetensors"));
    if single.is_file() {
        return Ok(vec![single]);
    }
    let index_path = dir.join(format!("{stem}.safetensors.index.json"));
    if !index_path.is_file() {
        return Err(PolicyError::checkpoint(
            dir,
            format!("neither {stem}.safetensors nor {stem}.safetensors.index.json"),
        ));
    }
    let index: serde_json::Value = read_json(&index_path)?;
    let map = index
        .get("weight_map")
        .and_then(|m| m.as_object())
        .ok_or_else(|| PolicyError::checkpoint(&index_path, "no `weight_map` object"))?;
    let mut files: Vec<PathBuf> = Vec::new();
    for (key, file) in map {
        let file = file
            .as_str()
            .ok_or_else(|| PolicyError::checkpoint(&index_path, format!("weight_map[{key:?}] is not a file name")))?;
        let path = dir.join(file);
        if !files.contains(&path) {
            if !path.is_file() {
                return Err(PolicyError::checkpoint(&path, format!("shard listed for {key:?} is missing")));
            }
            files.push(path);
        }
    }
    Ok(files)
}

/// A checkpoint's tensors behind a candle [`VarBuilder`], with errors that name the file, the
/// key and both shapes, and a record of which keys the model consumed.
///
/// Sources: memory-mapped safetensors (single or sharded), tensors already in memory (from a
/// pickle or msgpack reader), or shapes alone, which hands out zero-stride tensors so that the
/// loader of a real-size config can be checked against its key list without any weights.
///
/// A mapped tensor is copied out in its stored dtype and converted only when the model asks for
/// another one, so a BF16 checkpoint served in BF16 is never widened. Once copied, its pages are
/// released from the mapping, so that the file's pages do not count twice in the resident set
/// while a checkpoint larger than half the memory loads.
pub struct Weights {
    origin: PathBuf,
    source: Source,
    consumed: Mutex<BTreeSet<String>>,
}

enum Source {
    Files { shards: Vec<Shard>, index: HashMap<String, usize> },
    Tensors(HashMap<String, Tensor>),
    ShapeOnly(HashMap<String, Vec<usize>>),
}

/// One mapped safetensors file and the byte range, dtype and shape of each of its tensors.
struct Shard {
    path: PathBuf,
    mmap: memmap2::Mmap,
    tensors: HashMap<String, Entry>,
}

struct Entry {
    dtype: DType,
    shape: Vec<usize>,
    /// Absolute byte range in the file.
    start: usize,
    end: usize,
}

/// The 8-byte little-endian header length in front of a safetensors JSON header.
const SAFETENSORS_LEN_BYTES: usize = 8;
/// Page size the released ranges are rounded to (x86-64, and arm64 with 4 KiB pages; with larger
/// pages `madvise` refuses the unaligned range and the pages merely stay resident).
const RELEASE_PAGE_BYTES: usize = 4096;

impl Shard {
    fn open(path: &Path) -> Result<Self> {
        let file = std::fs::File::open(path).map_err(|e| PolicyError::checkpoint(path, e.to_string()))?;
        // SAFETY: the file is mapped read-only; like every mmap user we rely on nobody
        // truncating a checkpoint while it is being served.
        let mmap = unsafe { memmap2::MmapOptions::new().map(&file) }
            .map_err(|e| PolicyError::checkpoint(path, format!("cannot map: {e}")))?;
        let bad = |e: String| PolicyError::checkpoint(path, format!("not a readable safetensors file: {e}"));
        // Validates every offset against the file size (`MetadataIncompleteBuffer` otherwise).
        let (header_len, metadata) = safetensors::SafeTensors::read_metadata(&mmap).map_err(|e| bad(e.to_string()))?;
        let data_start = SAFETENSORS_LEN_BYTES + header_len;
        let mut tensors = HashMap::new();
        for (name, info) in metadata.tensors() {
            let dtype = DType::try_from(info.dtype).map_err(|e| bad(format!("{name}: {e}")))?;
            let (a, b) = info.data_offsets;
            tensors
                .insert(name, Entry { dtype, shape: info.shape.clone(), start: data_start + a, end: data_start + b });
        }
        Ok(Shard { path: path.to_path_buf(), mmap, tensors })
    }

    fn load(&self, key: &str, e: &Entry, dev: &Device) -> candle_core::Result<Tensor> {
        let bytes = self.mmap.get(e.start..e.end).ok_or_else(|| {
            candle_core::Error::Msg(format!("{}: {key}: byte range outside the file", self.path.display()))
        })?;
        let t = Tensor::from_raw_buffer(bytes, e.dtype, &e.shape, dev)
            .map_err(|err| candle_core::Error::Msg(format!("{}: {key}: {err}", self.path.display())))?;
        self.release(e.start, e.end);
        Ok(t)
    }

    /// Drops the mapping's resident pages over `start..end` (rounded out to whole pages); a later
    /// read of a neighbouring tensor sharing an edge page faults it back in from the page cache.
    fn release(&self, start: usize, end: usize) {
        let page = RELEASE_PAGE_BYTES;
        let from = start - start % page;
        let to = end.div_ceil(page).saturating_mul(page).min(self.mmap.len());
        if to > from {
            // SAFETY: the mapping is a read-only shared file mapping and no reference into this
            // range is alive (the tensor was copied out above): MADV_DONTNEED only discards page
            // table entries, and the next access reads the same bytes from the file again.
            let released =
                unsafe { self.mmap.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, from, to - from) };
            if let Err(e) = released {
                tracing::debug!(file = %self.path.display(), error = %e, "madvise(DONTNEED) failed; pages stay resident");
            }
        }
    }
}

impl Weights {
    /// Memory-maps safetensors files (all shards of one checkpoint).
    pub fn open(files: &[PathBuf]) -> Result<Arc<Self>> {
        let mut shards = Vec::with_capacity(files.len());
        let mut index = HashMap::new();
        for (i, path) in files.iter().enumerate() {
            let shard = Shard::open(path)?;
            for name in shard.tensors.keys() {
                if let Some(j) = index.insert(name.clone(), i) {
                    return Err(PolicyError::checkpoint(
                        path,
                        format!("tensor `{name}` is also in {}", files[j].display()),
                    ));
                }
            }
            shards.push(shard);
        }
        let origin = files.first().cloned().unwrap_or_default();
        Ok(Arc::new(Weights { origin, source: Source::Files { shards, index }, consumed: Default::default() }))
    }

    /// The stored dtype of `key` (`None` for shape-only weights or a missing key).
    pub fn stored_dtype(&self, key: &str) -> Option<DType> {
        match &self.source {
            Source::Files { shards, index } => shards[*index.get(key)?].tensors.get(key).map(|e| e.dtype),
            Source::Tensors(t) => t.get(key).map(Tensor::dtype),
            Source::ShapeOnly(_) => None,
        }
    }

    /// Tensors already in memory; `origin` names them in errors.
    pub fn from_tensors(origin: impl Into<PathBuf>, tensors: HashMap<String, Tensor>) -> Arc<Self> {
        Arc::new(Weights { origin: origin.into(), source: Source::Tensors(tensors), consumed: Default::default() })
    }

    /// Shapes only: every tensor handed out is a zero-stride zero of the requested shape.
    pub fn shape_only(origin: impl Into<PathBuf>, shapes: impl IntoIterator<Item = (String, Vec<usize>)>) -> Arc<Self> {
        let shapes = shapes.into_iter().collect();
        Arc::new(Weights { origin: origin.into(), source: Source::ShapeOnly(shapes), consumed: Default::default() })
    }

    /// The file (first shard) or name these weights came from, for error messages.
    pub fn origin(&self) -> &Path {
        &self.origin
    }

    /// All keys, sorted.
    pub fn keys(&self) -> Vec<String> {
        let mut keys: Vec<String> = match &self.source {
            Source::Files { index, .. } => index.keys().cloned().collect(),
            Source::Tensors(t) => t.keys().cloned().collect(),
            Source::ShapeOnly(s) => s.keys().cloned().collect(),
        };
        keys.sort();
        keys
    }

    /// The stored shape of `key`.
    pub fn shape(&self, key: &str) -> Option<Vec<usize>> {
        match &self.source {
            Source::Files { shards, index } => shards[*index.get(key)?].tensors.get(key).map(|e| e.shape.clone()),
            Source::Tensors(t) => t.get(key).map(|t| t.dims().to_vec()),
            Source::ShapeOnly(s) => s.get(key).cloned(),
        }
    }

    /// Whether `key` exists.
    pub fn contains(&self, key: &str) -> bool {
        match &self.source {
            Source::Files { index, .. } => index.contains_key(key),
            Source::Tensors(t) => t.contains_key(key),
            Source::ShapeOnly(s) => s.contains_key(key),
        }
    }

    /// Keys handed out so far.
    pub fn consumed(&self) -> BTreeSet<String> {
        self.consumed.lock().map(|c| c.clone()).unwrap_or_default()
    }

    /// Loads `key` in `dtype`, without a shape check; a tensor is converted only when it is
    /// stored in another dtype.
    pub fn load(&self, key: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let t = match &self.source {
            Source::Files { shards, index } => {
                let shard = index.get(key).map(|&i| &shards[i]).ok_or_else(|| self.missing(key))?;
                let entry = shard.tensors.get(key).ok_or_else(|| self.missing(key))?;
                shard.load(key, entry, dev)?
            }
            Source::Tensors(t) => t.get(key).ok_or_else(|| self.missing(key))?.to_device(dev)?,
            Source::ShapeOnly(s) => {
                let shape = s.get(key).ok_or_else(|| self.missing(key))?;
                Tensor::zeros((), dtype, dev)?.broadcast_as(shape.as_slice())?
            }
        };
        // An integer tensor where a float weight belongs is a corrupt checkpoint, not a cast.
        if dtype.is_float() && !t.dtype().is_float() {
            return Err(candle_core::Error::Msg(format!(
                "{}: tensor `{key}` is stored as {:?}; float weights (F32, BF16, F16) are expected",
                self.file_of(key).display(),
                t.dtype()
            )));
        }
        if let Ok(mut c) = self.consumed.lock() {
            c.insert(key.to_string());
        }
        t.to_dtype(dtype)
    }

    /// A [`VarBuilder`] over these weights.
    pub fn var_builder(self: &Arc<Self>, dtype: DType, dev: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(Shared(self.clone())), dtype, dev.clone())
    }

    fn file_of(&self, key: &str) -> PathBuf {
        match &self.source {
            Source::Files { shards, index } => {
                index.get(key).map(|&i| shards[i].path.clone()).unwrap_or(self.origin.clone())
            }
            _ => self.origin.clone(),
        }
    }

    fn missing(&self, key: &str) -> candle_core::Error {
        candle_core::Error::Msg(format!("{}: missing tensor `{key}`", self.origin.display()))
    }
}

/// Fails unless `value`, read from `key` of the config file `path`, lies in `range`: sizes
/// that drive loops and allocations (steps, chunk lengths, prompt lengths) are checked at load.
pub fn check_range(path: &Path, key: &str, value: usize, range: std::ops::RangeInclusive<usize>) -> Result<()> {
    if range.contains(&value) {
        return Ok(());
    }
    Err(PolicyError::checkpoint(path, format!("{key}: {value} is outside {}..={}", range.start(), range.end())))
}

struct Shared(Arc<Weights>);

impl SimpleBackend for Shared {
    fn get(&self, s: Shape, name: &str, _: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let w = &self.0;
        let Some(found) = w.shape(name) else { return Err(w.missing(name)) };
        if found.as_slice() != s.dims() {
            return Err(candle_core::Error::Msg(format!(
                "{}: tensor `{name}` has shape {found:?}, expected {:?}",
                w.file_of(name).display(),
                s.dims()
            )));
        }
        w.load(name, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.0.load(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.0.contains(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_fixture(dir: &Path) -> PathBuf {
        let t = Tensor::arange(0f32, 6., &Device::Cpu).unwrap().reshape((2, 3)).unwrap();
        let path = dir.join("model.safetensors");
        candle_core::safetensors::save(&HashMap::from([("a.weight".to_string(), t)]), &path).unwrap();
        path
    }

    #[test]
    fn errors_name_file_key_and_shapes() {
        let dir = std::env::temp_dir().join(format!("a4a-weights-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = write_fixture(&dir);
        let w = Weights::open(std::slice::from_ref(&path)).unwrap();
        let vb = w.var_builder(DType::F32, &Device::Cpu);
        let err = vb.get((3, 2), "a.weight").unwrap_err().to_string();
        assert!(err.contains("model.safetensors") && err.contains("a.weight"), "{err}");
        assert!(err.contains("[2, 3]") && err.contains("[3, 2]"), "{err}");
        let err = vb.get(3, "b.bias").unwrap_err().to_string();
        assert!(err.contains("missing tensor `b.bias`"), "{err}");
        assert_eq!(vb.get((2, 3), "a.weight").unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 15.0);
        assert_eq!(w.consumed(), BTreeSet::from(["a.weight".to_string()]));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn integer_tensors_are_refused_as_float_weights() {
        let dir = std::env::temp_dir().join(format!("a4a-weights-int-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("model.safetensors");
        let t = Tensor::new(&[1i16, 2, 3], &Device::Cpu).unwrap();
        candle_core::safetensors::save(&HashMap::from([("w".to_string(), t)]), &path).unwrap();
        let w = Weights::open(std::slice::from_ref(&path)).unwrap();
        let err = w.var_builder(DType::F32, &Device::Cpu).get(3, "w").unwrap_err().to_string();
        assert!(err.contains("model.safetensors") && err.contains("`w`") && err.contains("I16"), "{err}");
        assert!(w.load("w", DType::I64, &Device::Cpu).is_ok(), "integer buffers still load as integers");
    }

    #[test]
    fn bf16_is_kept_and_converted_only_when_asked() {
        let dir = std::env::temp_dir().join(format!("a4a-weights-bf16-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let t = Tensor::new(&[1.5f32, -2.25, 3.0e-3], &Device::Cpu).unwrap().to_dtype(DType::BF16).unwrap();
        let path = dir.join("model.safetensors");
        candle_core::safetensors::save(&HashMap::from([("w".to_string(), t.clone())]), &path).unwrap();
        let w = Weights::open(std::slice::from_ref(&path)).unwrap();
        assert_eq!(w.stored_dtype("w"), Some(DType::BF16));
        let kept = w.var_builder(DType::BF16, &Device::Cpu).get(3, "w").unwrap();
        assert_eq!(kept.dtype(), DType::BF16);
        let widened = w.load("w", DType::F32, &Device::Cpu).unwrap();
        assert_eq!(widened.dtype(), DType::F32);
        assert_eq!(widened.to_vec1::<f32>().unwrap(), t.to_dtype(DType::F32).unwrap().to_vec1::<f32>().unwrap());
        assert_eq!(kept.to_dtype(DType::F32).unwrap().to_vec1::<f32>().unwrap(), widened.to_vec1::<f32>().unwrap());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_key_in_two_shards_is_refused() {
        let dir = std::env::temp_dir().join(format!("a4a-weights-dup-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let t = Tensor::zeros(2, DType::BF16, &Device::Cpu).unwrap();
        let paths: Vec<PathBuf> = (1..=2).map(|i| dir.join(format!("model-0000{i}-of-00002.safetensors"))).collect();
        for p in &paths {
            candle_core::safetensors::save(&HashMap::from([("w".to_string(), t.clone())]), p).unwrap();
        }
        let err = Weights::open(&paths).err().expect("duplicate key accepted").to_string();
        assert!(err.contains("model-00002-of-00002") && err.contains("`w`") && err.contains("model-00001"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn shape_only_hands_out_zero_stride_tensors() {
        let w = Weights::shape_only("keys.tsv", [("big".to_string(), vec![100_000, 100_000])]);
        let t = w.var_builder(DType::F32, &Device::Cpu).get((100_000, 100_000), "big").unwrap();
        assert_eq!(t.dims(), &[100_000, 100_000]);
        assert_eq!(t.stride(), &[0, 0]);
    }
}
