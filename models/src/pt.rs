//! PyTorch zip checkpoints (`torch.save` of a state dict), read with every size bounded by the
//! file before anything is allocated.
//!
//! candle's pickle machine ([`candle_core::pickle::Stack`]) parses the opcodes but trusts them: a
//! memo reference clones its object (one opcode can double a tree), nesting is unbounded (a
//! deep tree overflows the stack when dropped), and its tensor reader allocates whatever shape
//! the pickle states and indexes argument tuples without checking their length. So [`scan`]
//! replays the opcode stream first, counting the objects that parsing would build and their
//! depth, and the tensor records are taken apart and checked against the size of their zip
//! entry here.

use std::collections::HashMap;
use std::io::{BufReader, Read};
use std::path::Path;

use candle_core::pickle::{Object, Stack};
use candle_core::{DType, Device, Tensor};

use crate::error::{PolicyError, Result};

/// Objects parsing may build per byte of pickle, memo copies included. `torch.save` writes
/// well under one per byte (each record's opcodes name its key, class and storage).
const OBJECTS_PER_BYTE: u64 = 8;
/// Object budget of the smallest pickles.
const MIN_OBJECTS: u64 = 1 << 16;
/// Bytes of string one object counts for (about the size of candle's `Object`).
const STRING_BYTES_PER_OBJECT: u64 = 32;
/// Deepest nesting accepted; a state dict's tensor records are five levels deep.
const MAX_DEPTH: u32 = 64;
/// The pickle of a `torch.save` archive: `<archive>/data.pkl`, its storages in `<archive>/data/`.
const PICKLE_SUFFIX: &str = "data.pkl";

/// Reads every tensor of a PyTorch state dict saved by `torch.save` (zip format) onto the CPU,
/// keyed as stored. Errors name the file and, where one is at fault, the key.
pub fn read_state_dict(path: &Path) -> Result<Vec<(String, Tensor)>> {
    let err = |reason: String| PolicyError::checkpoint(path, reason);
    let file = std::fs::File::open(path).map_err(|e| err(e.to_string()))?;
    let file_len = file.metadata().map_err(|e| err(e.to_string()))?.len();
    let mut zip = zip::ZipArchive::new(BufReader::new(file)).map_err(|e| err(format!("not a zip archive: {e}")))?;
    let mut pickles = Vec::new();
    for name in zip.file_names() {
        let name = name.map_err(|e| err(format!("bad zip entry name: {e}")))?;
        if name.ends_with(PICKLE_SUFFIX) {
            pickles.push(name.into_owned());
        }
    }
    let [pickle_name] = pickles.as_slice() else {
        return Err(err(format!("{} {PICKLE_SUFFIX} records, expected one", pickles.len())));
    };
    let pickle = read_entry(&mut zip, pickle_name, file_len).map_err(err)?;
    scan(&pickle).map_err(|r| err(format!("{pickle_name}: {r}")))?;
    let mut stack = Stack::empty();
    stack.read_loop(&mut &pickle[..]).map_err(|e| err(format!("{pickle_name}: {e}")))?;
    let root = stack.finalize().map_err(|e| err(format!("{pickle_name}: {e}")))?;
    let storage_dir = &pickle_name[..pickle_name.len() - ".pkl".len()];

    let mut storages: HashMap<String, Vec<u8>> = HashMap::new();
    let mut tensors = Vec::new();
    for (key, value) in state_dict_entries(root) {
        let Some(record) = tensor_record(value).map_err(|r| err(format!("{key}: {r}")))? else { continue };
        let entry = format!("{storage_dir}/{}", record.storage);
        if !storages.contains_key(&entry) {
            let bytes = read_entry(&mut zip, &entry, file_len).map_err(|r| err(format!("{key}: {r}")))?;
            storages.insert(entry.clone(), bytes);
        }
        let t = record.tensor(&storages[&entry]).map_err(|r| err(format!("{key}: {r}")))?;
        tensors.push((key, t));
    }
    Ok(tensors)
}

/// The bytes of one zip entry; stored entries cannot hold more than the file does.
fn read_entry<R: Read + std::io::Seek>(
    zip: &mut zip::ZipArchive<R>,
    name: &str,
    file_len: u64,
) -> std::result::Result<Vec<u8>, String> {
    let entry = zip.by_name(name).map_err(|e| format!("{name}: {e}"))?;
    if entry.size() > file_len {
        return Err(format!("{name} claims {} bytes, more than the {file_len} of the file", entry.size()));
    }
    let mut bytes = Vec::with_capacity(entry.size() as usize);
    entry.take(file_len).read_to_end(&mut bytes).map_err(|e| format!("{name}: {e}"))?;
    Ok(bytes)
}

/// The `(key, value)` pairs of the pickled state dict (a TorchScript module's attributes too,
/// as candle's reader takes them).
fn state_dict_entries(root: Object) -> Vec<(String, Object)> {
    let root = match root {
        Object::Build { callable, args } => match *callable {
            Object::Reduce { callable, .. }
                if matches!(&*callable, Object::Class { module_name, class_name }
                    if module_name == "__torch__" && class_name == "Module") =>
            {
                *args
            }
            _ => return Vec::new(),
        },
        other => other,
    };
    let Object::Dict(entries) = root else { return Vec::new() };
    entries
        .into_iter()
        .filter_map(|(k, v)| match k {
            Object::Unicode(k) => Some((k, v)),
            _ => None,
        })
        .collect()
}

/// One `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)` record.
struct Record {
    storage: String,
    dtype: DType,
    offset: usize,
    shape: Vec<usize>,
    stride: Vec<usize>,
}

fn is_class(obj: &Object, module: &str, class: &str) -> bool {
    matches!(obj, Object::Class { module_name, class_name } if module_name == module && class_name == class)
}

/// The tensor record of a state-dict value, `None` for values that are not tensors.
fn tensor_record(value: Object) -> std::result::Result<Option<Record>, String> {
    let Object::Reduce { callable, args } = value else { return Ok(None) };
    let (mut callable, mut args) = (*callable, *args);
    if is_class(&callable, "torch._tensor", "_rebuild_from_type_v2") {
        // (func, type, args, state): the tensor subclass is dropped, as candle does.
        let mut parts = tuple(args, "_rebuild_from_type_v2 arguments")?.into_iter();
        let (Some(func), Some(_), Some(inner)) = (parts.next(), parts.next(), parts.next()) else {
            return Err("_rebuild_from_type_v2 needs (func, type, args)".into());
        };
        (callable, args) = (func, inner);
    } else if is_class(&callable, "torch._utils", "_rebuild_parameter") {
        match tuple(args, "_rebuild_parameter arguments")?.into_iter().next() {
            Some(Object::Reduce { callable: c, args: a }) => (callable, args) = (*c, *a),
            _ => return Err("_rebuild_parameter does not wrap a tensor".into()),
        }
    }
    if !is_class(&callable, "torch._utils", "_rebuild_tensor_v2") {
        return Ok(None);
    }
    let mut parts = tuple(args, "_rebuild_tensor_v2 arguments")?.into_iter();
    let (Some(storage), Some(offset), Some(size), Some(stride)) =
        (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return Err("_rebuild_tensor_v2 needs (storage, offset, size, stride)".into());
    };
    let Object::PersistentLoad(storage) = storage else { return Err("the storage is not a persistent id".into()) };
    // ("storage", torch.<Type>Storage, key, location, numel)
    let mut storage = tuple(*storage, "storage id")?.into_iter();
    let (Some(_), Some(class), Some(Object::Unicode(key))) = (storage.next(), storage.next(), storage.next()) else {
        return Err("the storage id is not (\"storage\", class, key, ...)".into());
    };
    let dtype = match &class {
        Object::Class { class_name, .. } => match class_name.as_str() {
            "FloatStorage" => DType::F32,
            "DoubleStorage" => DType::F64,
            "HalfStorage" => DType::F16,
            "BFloat16Storage" => DType::BF16,
            "ByteStorage" => DType::U8,
            "LongStorage" => DType::I64,
            other => return Err(format!("unsupported storage type {other}")),
        },
        _ => return Err("the storage class is not a class".into()),
    };
    // A storage key names a zip entry in the archive's data directory, nothing else.
    if key.is_empty() || !key.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_') {
        return Err(format!("storage key {key:?} is not a plain name"));
    }
    Ok(Some(Record {
        storage: key,
        dtype,
        offset: non_negative(offset, "storage offset")?,
        shape: dims(size, "size")?,
        stride: dims(stride, "stride")?,
    }))
}

fn tuple(obj: Object, what: &str) -> std::result::Result<Vec<Object>, String> {
    match obj {
        Object::Tuple(v) => Ok(v),
        _ => Err(format!("{what}: not a tuple")),
    }
}

fn non_negative(obj: Object, what: &str) -> std::result::Result<usize, String> {
    match obj {
        Object::Int(v) => usize::try_from(v).map_err(|_| format!("{what} {v} is negative")),
        Object::Long(v) => usize::try_from(v).map_err(|_| format!("{what} {v} is negative")),
        _ => Err(format!("{what} is not an integer")),
    }
}

fn dims(obj: Object, what: &str) -> std::result::Result<Vec<usize>, String> {
    tuple(obj, what)?.into_iter().map(|d| non_negative(d, what)).collect()
}

impl Record {
    /// The tensor, after its extent has been checked against the storage bytes.
    fn tensor(&self, storage: &[u8]) -> std::result::Result<Tensor, String> {
        let (shape, stride) = (&self.shape, &self.stride);
        if stride.len() != shape.len() {
            return Err(format!("{} strides for {} dimensions", stride.len(), shape.len()));
        }
        fn contiguous<'a>(dims: impl Iterator<Item = (&'a usize, &'a usize)>) -> bool {
            let mut acc = 1usize;
            for (&d, &s) in dims {
                if d > 1 && s != acc {
                    return false;
                }
                acc = acc.saturating_mul(d);
            }
            true
        }
        let row_major = contiguous(shape.iter().zip(stride).rev());
        let col_major = !row_major && contiguous(shape.iter().zip(stride));
        if !row_major && !col_major {
            return Err(format!("shape {shape:?} with strides {stride:?} is not contiguous"));
        }
        let elem = self.dtype.size_in_bytes();
        let span = shape
            .iter()
            .try_fold(elem, |n, &d| n.checked_mul(d))
            .zip(self.offset.checked_mul(elem))
            .and_then(|(n, start)| Some((start, start.checked_add(n)?)));
        let Some((start, end)) = span.filter(|&(_, end)| end <= storage.len()) else {
            return Err(format!(
                "shape {shape:?} at offset {} does not fit storage {} ({} bytes)",
                self.offset,
                self.storage,
                storage.len()
            ));
        };
        let bytes = &storage[start..end];
        let t = if row_major {
            Tensor::from_raw_buffer(bytes, self.dtype, shape.as_slice(), &Device::Cpu)
        } else {
            // Column-major (a saved transpose): read reversed, then put the axes back.
            let reversed: Vec<usize> = shape.iter().rev().copied().collect();
            let axes: Vec<usize> = (0..shape.len()).rev().collect();
            Tensor::from_raw_buffer(bytes, self.dtype, reversed.as_slice(), &Device::Cpu).and_then(|t| t.permute(axes))
        };
        t.map_err(|e| e.to_string())
    }
}

/// One stack slot of the replay: how many objects it holds and how deep it nests.
#[derive(Clone, Copy)]
struct Slot {
    objects: u64,
    depth: u32,
    mark: bool,
}

impl Slot {
    const LEAF: Slot = Slot { objects: 1, depth: 1, mark: false };

    fn string(len: usize) -> Slot {
        Slot { objects: 1 + len as u64 / STRING_BYTES_PER_OBJECT, ..Slot::LEAF }
    }

    /// A new object holding `parts`.
    fn holding(parts: &[Slot]) -> Slot {
        Slot {
            objects: 1 + parts.iter().map(|s| s.objects).sum::<u64>(),
            depth: 1 + parts.iter().map(|s| s.depth).max().unwrap_or(0),
            mark: false,
        }
    }

    /// `self` with `parts` appended (list append, dict set-item).
    fn absorb(&mut self, parts: &[Slot]) {
        let grown = Slot::holding(parts);
        self.objects += grown.objects - 1;
        self.depth = self.depth.max(grown.depth);
    }
}

/// Replays candle's pickle machine on sizes alone: every opcode it knows, with the same stack
/// and memo effects, counting the objects built (memo copies included) and their depth.
/// Returns an error where parsing would build more than the byte budget allows, nest deeper
/// than [`MAX_DEPTH`], read past the end, or meet an opcode candle does not know.
pub fn scan(pickle: &[u8]) -> std::result::Result<(), String> {
    let budget = MIN_OBJECTS.saturating_add(OBJECTS_PER_BYTE.saturating_mul(pickle.len() as u64));
    let mut rd = pickle;
    let mut stack: Vec<Slot> = Vec::new();
    let mut memo: HashMap<u32, Slot> = HashMap::new();
    let mut built = 0u64;
    fn take<'a>(rd: &mut &'a [u8], n: usize) -> std::result::Result<&'a [u8], String> {
        if rd.len() < n {
            return Err("truncated pickle".into());
        }
        let (head, tail) = rd.split_at(n);
        *rd = tail;
        Ok(head)
    }
    fn u32_le(rd: &mut &[u8]) -> std::result::Result<u32, String> {
        let b = take(rd, 4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn line_len(rd: &mut &[u8]) -> usize {
        let n = rd.iter().position(|&b| b == b'\n').map_or(rd.len(), |i| i + 1);
        *rd = &rd[n..];
        n
    }
    fn pop(stack: &mut Vec<Slot>) -> std::result::Result<Slot, String> {
        stack.pop().ok_or_else(|| "pop from an empty stack".to_string())
    }
    fn pop_n(stack: &mut Vec<Slot>, n: usize) -> std::result::Result<Vec<Slot>, String> {
        if stack.len() < n {
            return Err("pop from an empty stack".into());
        }
        Ok(stack.split_off(stack.len() - n))
    }
    fn pop_to_mark(stack: &mut Vec<Slot>) -> std::result::Result<Vec<Slot>, String> {
        let at = stack.iter().rposition(|s| s.mark).ok_or("no mark on the stack")?;
        let parts = stack.split_off(at + 1);
        stack.pop();
        Ok(parts)
    }
    fn last(stack: &mut [Slot]) -> std::result::Result<&mut Slot, String> {
        stack.last_mut().ok_or_else(|| "empty stack".to_string())
    }
    loop {
        let op = take(&mut rd, 1)?[0];
        let pushed = match op {
            0x80 => {
                take(&mut rd, 1)?;
                None
            }
            b'c' => Some(Slot::string(line_len(&mut rd) + line_len(&mut rd))),
            b'K' => take(&mut rd, 1).map(|_| Some(Slot::LEAF))?,
            b'M' => take(&mut rd, 2).map(|_| Some(Slot::LEAF))?,
            b'J' => take(&mut rd, 4).map(|_| Some(Slot::LEAF))?,
            b'G' => take(&mut rd, 8).map(|_| Some(Slot::LEAF))?,
            0x8a => {
                let n = take(&mut rd, 1)?[0];
                take(&mut rd, usize::from(n))?;
                Some(Slot::LEAF)
            }
            b'X' => {
                let len = u32_le(&mut rd)? as usize;
                take(&mut rd, len)?;
                Some(Slot::string(len))
            }
            b'N' | 0x88 | 0x89 | b'}' | b'd' | b')' | b']' => Some(Slot::LEAF),
            b'(' => Some(Slot { mark: true, ..Slot::LEAF }),
            b'Q' => Some(Slot::holding(&[pop(&mut stack)?])),
            b't' => Some(Slot::holding(&pop_to_mark(&mut stack)?)),
            0x85 => Some(Slot::holding(&pop_n(&mut stack, 1)?)),
            0x86 | b'b' | b'R' | 0x81 => Some(Slot::holding(&pop_n(&mut stack, 2)?)),
            0x87 => Some(Slot::holding(&pop_n(&mut stack, 3)?)),
            b'a' => {
                let value = pop(&mut stack)?;
                last(&mut stack)?.absorb(&[value]);
                None
            }
            b's' => {
                let pair = pop_n(&mut stack, 2)?;
                last(&mut stack)?.absorb(&pair);
                None
            }
            b'e' | b'u' => {
                let parts = pop_to_mark(&mut stack)?;
                last(&mut stack)?.absorb(&parts);
                None
            }
            b'h' | b'j' => {
                let id = if op == b'h' { u32::from(take(&mut rd, 1)?[0]) } else { u32_le(&mut rd)? };
                let slot = *memo.get(&id).ok_or_else(|| format!("missing object in memo {id}"))?;
                built = built.saturating_add(slot.objects);
                Some(slot)
            }
            b'q' | b'r' => {
                let id = if op == b'q' { u32::from(take(&mut rd, 1)?[0]) } else { u32_le(&mut rd)? };
                let slot = *last(&mut stack)?;
                built = built.saturating_add(slot.objects);
                memo.insert(id, slot);
                None
            }
            b'.' => return Ok(()),
            other => return Err(format!("unknown opcode {other:#04x}")),
        };
        if let Some(slot) = pushed {
            built = built.saturating_add(1);
            stack.push(slot);
        }
        if let Some(top) = stack.last() {
            if top.depth > MAX_DEPTH {
                return Err(format!("objects nested deeper than {MAX_DEPTH}"));
            }
            if top.objects > budget || built > budget {
                return Err(format!("builds more than {budget} objects from {} bytes", pickle.len()));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memo_copies_that_double_are_refused() {
        // [] memo0, then 40 x (get0 get0 tuple2 put0): each round doubles the object.
        let mut p = vec![0x80, 2, b']', b'q', 0];
        for _ in 0..40 {
            p.extend_from_slice(&[b'h', 0, b'h', 0, 0x86, b'q', 0]);
        }
        p.push(b'.');
        assert!(scan(&p).unwrap_err().contains("builds more than"));
    }

    #[test]
    fn deep_nesting_and_long_strings_are_refused() {
        let mut p = vec![b']'; 100];
        p.extend(std::iter::repeat_n(b'a', 99));
        p.push(b'.');
        assert!(scan(&p).unwrap_err().contains("nested deeper"));
        let mut p = vec![b'X'];
        p.extend_from_slice(&u32::MAX.to_le_bytes());
        p.extend_from_slice(b"abc.");
        assert_eq!(scan(&p).unwrap_err(), "truncated pickle");
    }
}
