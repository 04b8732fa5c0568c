//! Flax msgpack checkpoints, read directly: the `<step>/default/checkpoint` file that orbax's
//! aggregate handler (and `flax.serialization.msgpack_serialize`) writes.
//!
//! The file is one msgpack map nested like the Flax parameter dict. Every array leaf is an
//! extension value of type 1 whose payload is itself msgpack: `[shape, dtype name, raw C-order
//! little-endian bytes]` (type 3 is a numpy scalar with the same payload). Leaves are returned
//! under their path joined with `.`, e.g. `octo_transformer.obs_primary_projection.kernel`, so a
//! [`VarBuilder`](candle_nn::VarBuilder) over them spells Flax paths with `pp` segments and every
//! error names the parameter path.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use rmpv::ValueRef;

use crate::checkpoint::Weights;
use crate::error::{PolicyError, Result};

/// Extension type of an `np.ndarray` leaf (flax.serialization).
const EXT_NDARRAY: i8 = 1;
/// Extension type of a numpy scalar leaf.
const EXT_NPSCALAR: i8 = 3;
/// Deepest nesting accepted; parameter trees are a dozen levels deep.
const MAX_DEPTH: usize = 64;
/// A leaf payload is `[shape, dtype, data]`: two levels, plus rmpv's own accounting.
const LEAF_DEPTH: usize = 8;
/// Key flax uses for arrays it had to split into chunks (over 2^30 bytes).
const CHUNKED_KEY: &str = "__msgpack_chunked_array__";

/// Reads every array leaf of a Flax msgpack file into tensors on `device`, keyed by the
/// `.`-joined parameter path. Floating-point leaves keep their dtype; int32 becomes i64 and
/// bool becomes u8 (candle has neither).
pub fn read_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    let bytes = std::fs::read(path).map_err(|e| PolicyError::checkpoint(path, e.to_string()))?;
    decode_tensors(&bytes, device).map_err(|reason| PolicyError::checkpoint(path, reason))
}

/// [`read_tensors`] on bytes already in memory; errors name the parameter path.
pub fn decode_tensors(bytes: &[u8], device: &Device) -> std::result::Result<HashMap<String, Tensor>, String> {
    let mut rd = bytes;
    let root = rmpv::decode::read_value_ref_with_max_depth(&mut rd, MAX_DEPTH)
        .map_err(|e| format!("not a msgpack file: {e}"))?;
    if !rd.is_empty() {
        return Err(format!("{} trailing bytes after the msgpack value", rd.len()));
    }
    let mut out = HashMap::new();
    let ValueRef::Map(entries) = &root else { return Err("the top level is not a map".into()) };
    walk(entries, &mut Vec::new(), device, &mut out)?;
    Ok(out)
}

/// The Weights of a Flax msgpack file; errors name the file and the parameter path.
pub fn weights(path: &Path, device: &Device) -> Result<Arc<Weights>> {
    Ok(Weights::from_tensors(path, read_tensors(path, device)?))
}

/// `<dir>/<step>/default/checkpoint` for the largest numeric `<step>` (what orbax's
/// `CheckpointManager.latest_step` restores).
pub fn latest_checkpoint(dir: &Path) -> Result<PathBuf> {
    let entries = std::fs::read_dir(dir).map_err(|e| PolicyError::checkpoint(dir, e.to_string()))?;
    let step = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| e.file_name().to_str().and_then(|s| s.parse::<u64>().ok()))
        .filter(|s| dir.join(s.to_string()).join("default").join("checkpoint").is_file())
        .max()
        .ok_or_else(|| PolicyError::checkpoint(dir, "no <step>/default/checkpoint file"))?;
    Ok(dir.join(step.to_string()).join("default").join("checkpoint"))
}

fn walk(
    entries: &[(ValueRef<'_>, ValueRef<'_>)],
    prefix: &mut Vec<String>,
    device: &Device,
    out: &mut HashMap<String, Tensor>,
) -> std::result::Result<(), String> {
    for (k, v) in entries {
        let key = match k {
            ValueRef::String(s) => s.as_str().ok_or("a map key is not UTF-8")?.to_string(),
            ValueRef::Integer(i) => i.to_string(),
            other => return Err(format!("{}: unsupported map key {other}", prefix.join("."))),
        };
        prefix.push(key);
        let name = prefix.join(".");
        match v {
            ValueRef::Map(inner) => {
                if inner.iter().any(|(k, _)| matches!(k, ValueRef::String(s) if s.as_str() == Some(CHUNKED_KEY))) {
                    return Err(format!("{name}: chunked arrays (over 1 GiB) are not supported"));
                }
                walk(inner, prefix, device, out)?;
            }
            ValueRef::Ext(code @ (EXT_NDARRAY | EXT_NPSCALAR), payload) => {
                let t = leaf(payload, device).map_err(|e| format!("{name}: {e}"))?;
                let t = if *code == EXT_NPSCALAR { t.reshape(()).map_err(|e| format!("{name}: {e}"))? } else { t };
                out.insert(name, t);
            }
            ValueRef::Ext(code, _) => return Err(format!("{name}: unsupported msgpack extension type {code}")),
            other => return Err(format!("{name}: expected an array leaf or a map, found {other}")),
        }
        prefix.pop();
    }
    Ok(())
}

fn leaf(payload: &[u8], device: &Device) -> std::result::Result<Tensor, String> {
    let mut rd = payload;
    let value =
        rmpv::decode::read_value_ref_with_max_depth(&mut rd, LEAF_DEPTH).map_err(|e| format!("bad leaf: {e}"))?;
    let ValueRef::Array(parts) = value else { return Err("leaf payload is not [shape, dtype, data]".into()) };
    let [shape, dtype, data] = parts.as_slice() else {
        return Err(format!("leaf payload has {} parts, expected [shape, dtype, data]", parts.len()));
    };
    let shape: Vec<usize> = match shape {
        ValueRef::Array(dims) => dims
            .iter()
            .map(|d| match d {
                ValueRef::Integer(i) => i.as_u64().map(|v| v as usize).ok_or_else(|| format!("bad dimension {i}")),
                other => Err(format!("bad dimension {other}")),
            })
            .collect::<std::result::Result<_, _>>()?,
        other => return Err(format!("shape is {other}, expected an array")),
    };
    let dtype = match dtype {
        ValueRef::String(s) => s.as_str().ok_or("dtype is not UTF-8")?,
        other => return Err(format!("dtype is {other}, expected a string")),
    };
    let ValueRef::Binary(data) = data else { return Err("data is not a byte string".into()) };
    let (elem, dt) = match dtype {
        "float32" => (4, DType::F32),
        "float64" => (8, DType::F64),
        "float16" => (2, DType::F16),
        "bfloat16" => (2, DType::BF16),
        "int32" | "int64" => (if dtype == "int32" { 4 } else { 8 }, DType::I64),
        "uint8" | "bool" => (1, DType::U8),
        other => return Err(format!("unsupported dtype {other:?}")),
    };
    // The dims come from the file: a product that overflows is a bad shape, not a panic.
    let Some(expected) = shape.iter().try_fold(elem, |n: usize, &d| n.checked_mul(d)) else {
        return Err(format!("shape {shape:?} of {dtype} has too many elements"));
    };
    if data.len() != expected {
        return Err(format!("{} bytes for shape {shape:?} of {dtype} ({expected} expected)", data.len()));
    }
    let t = match dtype {
        "int32" => {
            let v: Vec<i64> =
                data.chunks_exact(4).map(|b| i64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]]))).collect();
            Tensor::from_vec(v, shape.as_slice(), device)
        }
        _ => Tensor::from_raw_buffer(data, dt, &shape, device),
    };
    t.map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    use rmpv::Value;

    /// A leaf the way flax.serialization encodes it.
    fn leaf_value(shape: &[usize], dtype: &str, data: &[u8]) -> Value {
        let payload = Value::Array(vec![
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
            Value::from(dtype),
            Value::Binary(data.to_vec()),
        ]);
        let mut buf = Vec::new();
        rmpv::encode::write_value(&mut buf, &payload).unwrap();
        Value::Ext(EXT_NDARRAY, buf)
    }

    fn encode(v: &Value) -> Vec<u8> {
        let mut buf = Vec::new();
        rmpv::encode::write_value(&mut buf, v).unwrap();
        buf
    }

    fn tree() -> Vec<u8> {
        let vals: Vec<u8> = [1f32, 2., 3., 4., 5., 6.].iter().flat_map(|v| v.to_le_bytes()).collect();
        let block = Value::Map(vec![
            (Value::from("0"), Value::Map(vec![(Value::from("kernel"), leaf_value(&[2, 3], "float32", &vals))])),
            (Value::from("ids"), leaf_value(&[2], "int32", &[7, 0, 0, 0, 0xff, 0xff, 0xff, 0xff])),
        ]);
        encode(&Value::Map(vec![(Value::from("block"), block)]))
    }

    #[test]
    fn decodes_nested_leaves_with_dotted_paths() {
        let t = decode_tensors(&tree(), &Device::Cpu).unwrap();
        let k = &t["block.0.kernel"];
        assert_eq!(k.dims(), &[2, 3]);
        assert_eq!(k.to_vec2::<f32>().unwrap(), vec![vec![1., 2., 3.], vec![4., 5., 6.]]);
        assert_eq!(t["block.ids"].to_vec1::<i64>().unwrap(), vec![7, -1]);
    }

    #[test]
    fn corrupt_leaves_name_their_path() {
        let mut bytes = tree();
        // Drop the last byte of the int32 leaf: its length no longer matches the shape.
        bytes.pop();
        let err = decode_tensors(&bytes, &Device::Cpu).unwrap_err();
        assert!(err.contains("not a msgpack") || err.contains("block.ids"), "{err}");
        let buf = encode(&Value::Map(vec![(Value::from("w"), leaf_value(&[4], "float32", &[0u8; 12]))]));
        let err = decode_tensors(&buf, &Device::Cpu).unwrap_err();
        assert!(err.contains("w: 12 bytes for shape [4]"), "{err}");
    }
}
