//! openpi's msgpack-numpy dialect, byte for byte (docs/openpi.md).
//!
//! An ndarray travels as a map `{b"__ndarray__": true, b"data": <bin>, b"dtype": "<f4", b"shape":
//! [..]}` whose four marker keys are msgpack **bin**, not str (openpi's `unpack_array` tests
//! `b"__ndarray__" in obj`, so a str-keyed map reaches the client as a plain dict); a numpy scalar
//! as `{b"__npgeneric__": true, b"data": <python scalar>, b"dtype": ".."}`. Everything else is
//! plain msgpack with str keys.

use rmpv::{Value, ValueRef};

/// Nesting accepted in a request (observations are two levels deep; ALOHA's `images` three).
const MAX_DEPTH: usize = 16;

/// A decoded numpy array: little-endian element bytes, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    /// Dimensions, outermost first.
    pub shape: Vec<usize>,
    /// Element type.
    pub dtype: Dtype,
    /// `shape.product() * dtype.size()` bytes, little-endian.
    pub data: Vec<u8>,
}

/// The numpy element types an observation may use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    /// `|u1`.
    U8,
    /// `|b1`.
    Bool,
    /// `<f2`.
    F16,
    /// `<f4`.
    F32,
    /// `<f8`.
    F64,
    /// `<i4`.
    I32,
    /// `<i8`.
    I64,
}

impl Dtype {
    fn parse(s: &str) -> Option<(Dtype, bool)> {
        let (order, code) = s.split_at_checked(1)?;
        let big = match order {
            "<" | "|" | "=" => false,
            ">" => true,
            _ => return None,
        };
        let dtype = match code {
            "u1" => Dtype::U8,
            "b1" => Dtype::Bool,
            "f2" => Dtype::F16,
            "f4" => Dtype::F32,
            "f8" => Dtype::F64,
            "i4" => Dtype::I32,
            "i8" => Dtype::I64,
            _ => return None,
        };
        Some((dtype, big))
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Dtype::U8 | Dtype::Bool => 1,
            Dtype::F16 => 2,
            Dtype::F32 | Dtype::I32 => 4,
            Dtype::F64 | Dtype::I64 => 8,
        }
    }

    /// numpy's `dtype.str`.
    pub fn numpy(self) -> &'static str {
        match self {
            Dtype::U8 => "|u1",
            Dtype::Bool => "|b1",
            Dtype::F16 => "<f2",
            Dtype::F32 => "<f4",
            Dtype::F64 => "<f8",
            Dtype::I32 => "<i4",
            Dtype::I64 => "<i8",
        }
    }
}

impl NdArray {
    /// A float32 array (what responses carry).
    pub fn f32(shape: Vec<usize>, values: &[f32]) -> Self {
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        NdArray { shape, dtype: Dtype::F32, data }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.data.len() / self.dtype.size()
    }

    /// Whether the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The elements as `f32`, whatever the dtype.
    pub fn to_f32(&self) -> Vec<f32> {
        let n = self.dtype.size();
        self.data
            .chunks_exact(n)
            .map(|b| match self.dtype {
                Dtype::U8 => b[0] as f32,
                Dtype::Bool => (b[0] != 0) as u8 as f32,
                Dtype::F16 => half::f16::from_le_bytes([b[0], b[1]]).to_f32(),
                Dtype::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
                Dtype::F64 => f64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as f32,
                Dtype::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
                Dtype::I64 => i64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as f32,
            })
            .collect()
    }
}

/// A decoded request value: plain msgpack with ndarrays resolved.
#[derive(Debug, Clone, PartialEq)]
pub enum Obj {
    /// An ndarray or numpy scalar (a scalar has an empty shape).
    Array(NdArray),
    /// A str (or a bin that is valid UTF-8 where text is expected: openpi decodes `bytes` prompts).
    Str(String),
    /// Raw bytes.
    Bytes(Vec<u8>),
    /// Any number (ints and floats).
    Number(f64),
    /// A bool.
    Bool(bool),
    /// nil.
    Nil,
    /// A list.
    List(Vec<Obj>),
    /// A map with str (or UTF-8 bin) keys, in wire order.
    Map(Vec<(String, Obj)>),
}

/// Why a frame is not a valid request.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("{path}: {reason}")]
pub struct DecodeError {
    /// Where in the message, e.g. `observation/state` or `<frame>`.
    pub path: String,
    /// What is wrong.
    pub reason: String,
}

fn err(path: &str, reason: impl Into<String>) -> DecodeError {
    DecodeError { path: if path.is_empty() { "<frame>".into() } else { path.into() }, reason: reason.into() }
}

/// Decodes one binary frame. Trailing bytes are an error; sizes are checked before copying.
pub fn decode(frame: &[u8]) -> Result<Obj, DecodeError> {
    let mut rd = frame;
    let value = rmpv::decode::read_value_ref_with_max_depth(&mut rd, MAX_DEPTH)
        .map_err(|e| err("", format!("not msgpack: {e}")))?;
    if !rd.is_empty() {
        return Err(err("", format!("{} bytes after the message", rd.len())));
    }
    obj(&value, "")
}

fn key_str<'a>(k: &'a ValueRef<'a>) -> Option<&'a str> {
    match k {
        ValueRef::String(s) => s.as_str(),
        ValueRef::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

fn join(path: &str, key: &str) -> String {
    if path.is_empty() { key.to_string() } else { format!("{path}.{key}") }
}

fn obj(v: &ValueRef<'_>, path: &str) -> Result<Obj, DecodeError> {
    Ok(match v {
        ValueRef::Nil => Obj::Nil,
        ValueRef::Boolean(b) => Obj::Bool(*b),
        ValueRef::Integer(i) => Obj::Number(i.as_f64().unwrap_or(f64::NAN)),
        ValueRef::F32(f) => Obj::Number(*f as f64),
        ValueRef::F64(f) => Obj::Number(*f),
        ValueRef::String(s) => match s.as_str() {
            Some(s) => Obj::Str(s.to_string()),
            None => return Err(err(path, "string is not valid UTF-8")),
        },
        ValueRef::Binary(b) => Obj::Bytes(b.to_vec()),
        ValueRef::Array(items) => {
            Obj::List(items.iter().enumerate().map(|(i, x)| obj(x, &format!("{path}[{i}]"))).collect::<Result<_, _>>()?)
        }
        ValueRef::Map(entries) => {
            // openpi's marker keys are bin; str-keyed "__ndarray__" maps stay plain dicts there too.
            let marker = |name: &[u8]| {
                entries.iter().any(|(k, v)| {
                    matches!(k, ValueRef::Binary(b) if *b == name) && matches!(v, ValueRef::Boolean(true))
                })
            };
            if marker(b"__ndarray__") {
                return ndarray(entries, path).map(Obj::Array);
            }
            if marker(b"__npgeneric__") {
                return npgeneric(entries, path).map(Obj::Array);
            }
            let mut out = Vec::with_capacity(entries.len());
            for (k, v) in entries {
                let key = key_str(k).ok_or_else(|| err(path, "map keys must be strings"))?;
                out.push((key.to_string(), obj(v, &join(path, key))?));
            }
            Obj::Map(out)
        }
        ValueRef::Ext(..) => return Err(err(path, "msgpack ext types are not supported")),
    })
}

fn field<'a>(entries: &'a [(ValueRef<'a>, ValueRef<'a>)], name: &[u8]) -> Option<&'a ValueRef<'a>> {
    entries.iter().find(|(k, _)| matches!(k, ValueRef::Binary(b) if *b == name)).map(|(_, v)| v)
}

fn dtype_of(entries: &[(ValueRef<'_>, ValueRef<'_>)], path: &str) -> Result<(Dtype, bool), DecodeError> {
    let s = match field(entries, b"dtype") {
        Some(ValueRef::String(s)) => s.as_str().unwrap_or(""),
        _ => return Err(err(path, "ndarray without a dtype string")),
    };
    Dtype::parse(s).ok_or_else(|| err(path, format!("unsupported dtype {:?}", truncate(s))))
}

fn truncate(s: &str) -> String {
    s.chars().take(16).collect()
}

fn little_endian(mut data: Vec<u8>, size: usize, big: bool) -> Vec<u8> {
    if big && size > 1 {
        data.chunks_exact_mut(size).for_each(|c| c.reverse());
    }
    data
}

fn ndarray(entries: &[(ValueRef<'_>, ValueRef<'_>)], path: &str) -> Result<NdArray, DecodeError> {
    let (dtype, big) = dtype_of(entries, path)?;
    let shape = match field(entries, b"shape") {
        Some(ValueRef::Array(dims)) => dims
            .iter()
            .map(|d| match d {
                ValueRef::Integer(i) => i.as_u64().and_then(|n| usize::try_from(n).ok()),
                _ => None,
            })
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| err(path, "ndarray shape must be non-negative integers"))?,
        _ => return Err(err(path, "ndarray without a shape")),
    };
    let data = match field(entries, b"data") {
        Some(ValueRef::Binary(b)) => *b,
        _ => return Err(err(path, "ndarray without bin data")),
    };
    let expected = shape
        .iter()
        .try_fold(dtype.size(), |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| err(path, format!("shape {shape:?} overflows")))?;
    if data.len() != expected {
        return Err(err(
            path,
            format!("{} data bytes, expected {expected} for shape {shape:?} of {}", data.len(), dtype.numpy()),
        ));
    }
    Ok(NdArray { shape, dtype, data: little_endian(data.to_vec(), dtype.size(), big) })
}

fn npgeneric(entries: &[(ValueRef<'_>, ValueRef<'_>)], path: &str) -> Result<NdArray, DecodeError> {
    let (dtype, _) = dtype_of(entries, path)?;
    let value = match field(entries, b"data") {
        Some(ValueRef::Boolean(b)) => *b as u8 as f64,
        Some(ValueRef::Integer(i)) => i.as_f64().unwrap_or(f64::NAN),
        Some(ValueRef::F32(f)) => *f as f64,
        Some(ValueRef::F64(f)) => *f,
        _ => return Err(err(path, "numpy scalar without a numeric data field")),
    };
    let data = match dtype {
        Dtype::U8 | Dtype::Bool => vec![value as u8],
        Dtype::F16 => half::f16::from_f64(value).to_le_bytes().to_vec(),
        Dtype::F32 => (value as f32).to_le_bytes().to_vec(),
        Dtype::F64 => value.to_le_bytes().to_vec(),
        Dtype::I32 => (value as i32).to_le_bytes().to_vec(),
        Dtype::I64 => (value as i64).to_le_bytes().to_vec(),
    };
    Ok(NdArray { shape: vec![], dtype, data })
}

/// A response value to encode.
#[derive(Debug, Clone, PartialEq)]
pub enum Out {
    /// An ndarray (bin marker keys, as openpi's `pack_array`).
    Array(NdArray),
    /// A Python float (msgpack float64).
    F64(f64),
    /// A str.
    Str(String),
    /// A list of numbers (Python floats).
    Floats(Vec<f64>),
    /// A map with str keys, written in this order.
    Map(Vec<(String, Out)>),
}

fn bin(s: &str) -> Value {
    Value::Binary(s.as_bytes().to_vec())
}

fn value(out: &Out) -> Value {
    match out {
        Out::Array(a) => Value::Map(vec![
            (bin("__ndarray__"), Value::Boolean(true)),
            (bin("data"), Value::Binary(a.data.clone())),
            (bin("dtype"), Value::from(a.dtype.numpy())),
            (bin("shape"), Value::Array(a.shape.iter().map(|&d| Value::from(d as u64)).collect())),
        ]),
        Out::F64(f) => Value::F64(*f),
        Out::Str(s) => Value::from(s.as_str()),
        Out::Floats(v) => Value::Array(v.iter().map(|&f| Value::F64(f)).collect()),
        Out::Map(entries) => Value::Map(entries.iter().map(|(k, v)| (Value::from(k.as_str()), value(v))).collect()),
    }
}

/// Encodes a response (or the metadata frame) the way openpi's `packb` does.
pub fn encode(out: &Out) -> Vec<u8> {
    let mut buf = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut buf, &value(out));
    buf
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(s: &str) -> Vec<u8> {
        let s: String = s.split_whitespace().collect();
        (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
    }

    fn with_str(mut out: Vec<u8>, s: &str) -> Vec<u8> {
        out.extend_from_slice(s.as_bytes());
        out
    }

    /// openpi's default metadata `{}`.
    #[test]
    fn empty_metadata_is_one_byte() {
        assert_eq!(encode(&Out::Map(vec![])), vec![0x80]);
    }

    /// `{"actions": f4[[0,1],[2,3]], "policy_timing": {"infer_ms": 1.5}, "server_timing": {"infer_ms": 2.0}}`
    /// as openpi's server writes it.
    #[test]
    fn response_matches_openpi_bytes() {
        let golden = hex(
            "83a7616374696f6e7384c40b5f5f6e6461727261795f5fc3c40464617461c410000000000000803f0000004000004040c4056474797065
             a33c6634c4057368617065920202ad706f6c6963795f74696d696e6781a8696e6665725f6d73cb3ff8000000000000ad7365727665725f
             74696d696e6781a8696e6665725f6d73cb4000000000000000",
        );
        let out = Out::Map(vec![
            ("actions".into(), Out::Array(NdArray::f32(vec![2, 2], &[0.0, 1.0, 2.0, 3.0]))),
            ("policy_timing".into(), Out::Map(vec![("infer_ms".into(), Out::F64(1.5))])),
            ("server_timing".into(), Out::Map(vec![("infer_ms".into(), Out::F64(2.0))])),
        ]);
        assert_eq!(encode(&out), golden);
    }

    /// `{"observation/state": f8[0,1], "prompt": "hi", "flag": np.True_}` as openpi's client writes it.
    #[test]
    fn request_from_openpi_bytes() {
        let mut frame = with_str(vec![0x83, 0xb1], "observation/state");
        frame.extend(with_str(vec![0x84, 0xc4, 0x0b], "__ndarray__"));
        frame.push(0xc3);
        frame.extend(with_str(vec![0xc4, 0x04], "data"));
        frame.extend(hex("c410 0000000000000000 000000000000f03f"));
        frame.extend(with_str(vec![0xc4, 0x05], "dtype"));
        frame.extend(with_str(vec![0xa3], "<f8"));
        frame.extend(with_str(vec![0xc4, 0x05], "shape"));
        frame.extend([0x91, 0x02]);
        frame.extend(with_str(vec![0xa6], "prompt"));
        frame.extend(with_str(vec![0xa2], "hi"));
        frame.extend(with_str(vec![0xa4], "flag"));
        frame.extend(with_str(vec![0x83, 0xc4, 0x0d], "__npgeneric__"));
        frame.push(0xc3);
        frame.extend(with_str(vec![0xc4, 0x04], "data"));
        frame.push(0xc3);
        frame.extend(with_str(vec![0xc4, 0x05], "dtype"));
        frame.extend(with_str(vec![0xa3], "|b1"));

        let Obj::Map(entries) = decode(&frame).unwrap() else { panic!("not a map") };
        assert_eq!(entries[0].0, "observation/state");
        let Obj::Array(state) = &entries[0].1 else { panic!("state is not an array") };
        assert_eq!((state.shape.clone(), state.dtype, state.to_f32()), (vec![2], Dtype::F64, vec![0.0, 1.0]));
        assert_eq!(entries[1], ("prompt".into(), Obj::Str("hi".into())));
        let Obj::Array(flag) = &entries[2].1 else { panic!("flag is not a scalar") };
        assert_eq!((flag.shape.len(), flag.dtype, flag.to_f32()), (0, Dtype::Bool, vec![1.0]));
    }

    /// A str-keyed "__ndarray__" map is a plain dict, as in openpi's `unpack_array`.
    #[test]
    fn str_marker_keys_are_not_arrays() {
        let v = Value::Map(vec![(Value::from("__ndarray__"), Value::Boolean(true))]);
        let mut buf = Vec::new();
        rmpv::encode::write_value(&mut buf, &v).unwrap();
        assert_eq!(decode(&buf).unwrap(), Obj::Map(vec![("__ndarray__".into(), Obj::Bool(true))]));
    }

    #[test]
    fn malformed_arrays_are_errors_naming_the_key() {
        let arr = |data: Vec<u8>, dtype: &str, shape: Vec<u64>| {
            Value::Map(vec![(
                Value::from("observation/image"),
                Value::Map(vec![
                    (bin("__ndarray__"), Value::Boolean(true)),
                    (bin("data"), Value::Binary(data)),
                    (bin("dtype"), Value::from(dtype)),
                    (bin("shape"), Value::Array(shape.into_iter().map(Value::from).collect())),
                ]),
            )])
        };
        let enc = |v: Value| {
            let mut buf = Vec::new();
            rmpv::encode::write_value(&mut buf, &v).unwrap();
            buf
        };
        let e = decode(&enc(arr(vec![0; 5], "|u1", vec![2, 2]))).unwrap_err();
        assert_eq!(e.path, "observation/image");
        assert!(e.reason.contains("expected 4"), "{e}");
        let e = decode(&enc(arr(vec![], "|u1", vec![u64::MAX, u64::MAX]))).unwrap_err();
        assert!(e.reason.contains("overflows"), "{e}");
        let e = decode(&enc(arr(vec![0; 4], "<c8", vec![1]))).unwrap_err();
        assert!(e.reason.contains("unsupported dtype"), "{e}");
        assert!(decode(&[0x92, 0x01]).is_err());
        assert!(decode(&[0x80, 0x80]).unwrap_err().reason.contains("after the message"));
        // Big-endian data is converted.
        let Obj::Map(m) = decode(&enc(arr(1.5f32.to_be_bytes().to_vec(), ">f4", vec![1]))).unwrap() else { panic!() };
        let Obj::Array(a) = &m[0].1 else { panic!() };
        assert_eq!(a.to_f32(), vec![1.5]);
    }
}
