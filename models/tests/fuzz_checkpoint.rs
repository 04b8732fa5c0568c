//! Fuzz targets for everything a checkpoint directory holds: safetensors headers, Flax msgpack,
//! PyTorch `.pt` archives, the JSON configs and statistics, and tokenizer.json. Inputs are
//! mutations of the real tiny fixtures; a load must return `Ok` or an error, never panic, abort
//! or allocate more than [`MAX_ALLOC`]. Cases per target: `PROPTEST_CASES` (docs/fuzzing.md).

mod fuzzing;

use std::collections::HashMap;
use std::io::{Read, Write};
use std::path::Path;

use a4a_models::checkpoint::Weights;
use a4a_models::{
    Image, Instruction, LoadOptions, Observation, PointQuery, PolicyError, Request, Stage, flax, policies, pt,
};
use candle_core::{DType, Device, Tensor};
use fuzzing::{CappedAlloc, JsonMutation, Mutation, Scratch, config, fixtures, json_mutation, mutate, mutate_within};
use proptest::prelude::*;
use proptest::sample::Index;
use rmpv::Value as Msg;

/// Largest single allocation a load of the tiny fixtures may make; they are at most 3 MB.
const MAX_ALLOC: usize = 256 << 20;

/// Where proptest records failing cases (committed; replayed first).
const REGRESSIONS: &str = "proptest-regressions/fuzz_checkpoint.txt";

#[global_allocator]
static ALLOC: CappedAlloc = CappedAlloc { max: MAX_ALLOC };

// ---------------------------------------------------------------- safetensors

/// Safetensors files of the fixtures: LeRobot statistics (small) and one OpenVLA shard.
const SAFETENSORS: &[&str] = &[
    "pi0/pi0_tiny/policy_preprocessor_step_6_normalizer_processor.safetensors",
    "openvla/openvla_tiny/model-00002-of-00002.safetensors",
];

/// How a safetensors file is damaged: its header bytes, its header JSON, or its length prefix.
#[derive(Debug, Clone)]
enum StMutation {
    HeaderBytes(Vec<Mutation>),
    HeaderJson(JsonMutation),
    Prefix(u64),
    Anywhere(Vec<Mutation>),
}

fn st_mutation() -> impl Strategy<Value = StMutation> {
    prop_oneof![
        3 => fuzzing::mutations().prop_map(StMutation::HeaderBytes),
        4 => json_mutation().prop_map(StMutation::HeaderJson),
        1 => prop::sample::select(&[0u64, 1, 7, 8, 1 << 20, 100_000_001, 1 << 32, 1 << 60, u64::MAX][..]).prop_map(StMutation::Prefix),
        1 => fuzzing::mutations().prop_map(StMutation::Anywhere),
    ]
}

fn mutate_safetensors(original: &[u8], m: &StMutation) -> Vec<u8> {
    let n = u64::from_le_bytes(original[..8].try_into().expect("8 bytes")) as usize;
    let mut bytes = original.to_vec();
    match m {
        StMutation::HeaderBytes(edits) => mutate_within(&mut bytes, 0..8 + n, edits),
        StMutation::HeaderJson(jm) => {
            let header = fuzzing::apply_json(&original[8..8 + n], jm);
            bytes = (header.len() as u64).to_le_bytes().to_vec();
            bytes.extend_from_slice(&header);
            bytes.extend_from_slice(&original[8 + n..]);
        }
        StMutation::Prefix(v) => bytes[..8].copy_from_slice(&v.to_le_bytes()),
        StMutation::Anywhere(edits) => mutate(&mut bytes, edits),
    }
    bytes
}

/// Opens the file as the loaders do and reads every tensor it lists.
fn read_all_weights(path: &Path) {
    let Ok(w) = Weights::open(&[path.to_path_buf()]) else { return };
    for key in w.keys() {
        let _ = w.shape(&key);
        let _ = w.load(&key, DType::F32, &Device::Cpu);
    }
}

proptest! {
    #![proptest_config(config(fuzzing::DEFAULT_CASES, REGRESSIONS))]

    #[test]
    fn safetensors_headers(file in prop::sample::select(SAFETENSORS), m in st_mutation()) {
        let original = std::fs::read(fixtures().join(file)).expect("fixture");
        let dir = Scratch::new("st");
        let path = dir.0.join("model.safetensors");
        std::fs::write(&path, mutate_safetensors(&original, &m)).expect("write");
        read_all_weights(&path);
    }
}

// ---------------------------------------------------------------- Flax msgpack

const OCTO_CHECKPOINT: &str = "octo/octo_tiny/5000/default/checkpoint";

/// How a Flax msgpack file is damaged.
#[derive(Debug, Clone)]
enum MsgMutation {
    /// Byte edits of the `[shape, dtype, data]` head of one array leaf (the path picks it).
    LeafHead(Vec<Index>, Vec<Mutation>),
    /// One node replaced by another msgpack value.
    Replace(Vec<Index>, MsgValue),
    /// Byte edits anywhere in the file.
    Anywhere(Vec<Mutation>),
}

/// Msgpack values worth substituting: wrong types, huge leaves' shapes, odd extension types.
#[derive(Debug, Clone)]
enum MsgValue {
    Nil,
    Int(u64),
    Str(String),
    EmptyMap,
    Leaf { shape: Vec<u64>, dtype: String, data_len: usize },
    Ext(i8, Vec<u8>),
}

fn msg_value() -> impl Strategy<Value = MsgValue> {
    let dim = prop::sample::select(&[0u64, 1, 2, 3, 1 << 16, 1 << 31, 1 << 32, 1 << 62, u64::MAX][..]);
    let dtype = prop::sample::select(&["float32", "float64", "int32", "bool", "bfloat16", "complex64", ""][..]);
    prop_oneof![
        Just(MsgValue::Nil),
        any::<u64>().prop_map(MsgValue::Int),
        "[a-z]{0,8}".prop_map(MsgValue::Str),
        Just(MsgValue::EmptyMap),
        (prop::collection::vec(dim, 0..5), dtype, 0usize..64).prop_map(|(shape, dtype, data_len)| MsgValue::Leaf {
            shape,
            dtype: dtype.to_string(),
            data_len
        }),
        (any::<i8>(), prop::collection::vec(any::<u8>(), 0..24)).prop_map(|(t, b)| MsgValue::Ext(t, b)),
    ]
}

fn msg_mutation() -> impl Strategy<Value = MsgMutation> {
    let path = || prop::collection::vec(any::<Index>(), 1..8);
    prop_oneof![
        4 => (path(), fuzzing::mutations()).prop_map(|(p, m)| MsgMutation::LeafHead(p, m)),
        2 => (path(), msg_value()).prop_map(|(p, v)| MsgMutation::Replace(p, v)),
        1 => fuzzing::mutations().prop_map(MsgMutation::Anywhere),
    ]
}

fn encode(v: &Msg) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).expect("encodable");
    out
}

impl MsgValue {
    fn to_msg(&self) -> Msg {
        match self {
            MsgValue::Nil => Msg::Nil,
            MsgValue::Int(i) => Msg::from(*i),
            MsgValue::Str(s) => Msg::from(s.as_str()),
            MsgValue::EmptyMap => Msg::Map(vec![]),
            MsgValue::Leaf { shape, dtype, data_len } => {
                let payload = Msg::Array(vec![
                    Msg::Array(shape.iter().map(|&d| Msg::from(d)).collect()),
                    Msg::from(dtype.as_str()),
                    Msg::Binary(vec![0; *data_len]),
                ]);
                Msg::Ext(1, encode(&payload))
            }
            MsgValue::Ext(t, b) => Msg::Ext(*t, b.clone()),
        }
    }
}

/// The node a path leads to (each step picks a map entry's value or an array element); with
/// `to_leaf` the path repeats until it reaches a leaf.
fn msg_node<'a>(mut node: &'a mut Msg, path: &[Index], to_leaf: bool) -> &'a mut Msg {
    let steps: Box<dyn Iterator<Item = &Index>> =
        if to_leaf { Box::new(path.iter().cycle()) } else { Box::new(path.iter()) };
    for step in steps {
        let len = match &*node {
            Msg::Map(entries) => entries.len(),
            Msg::Array(items) => items.len(),
            _ => 0,
        };
        if len == 0 {
            break;
        }
        let i = step.index(len);
        node = match node {
            Msg::Map(entries) => &mut entries[i].1,
            Msg::Array(items) => &mut items[i],
            _ => unreachable!("only containers have a length"),
        };
    }
    node
}

fn mutate_msgpack(original: &[u8], m: &MsgMutation) -> Vec<u8> {
    let (path, edit) = match m {
        MsgMutation::Anywhere(edits) => {
            let mut bytes = original.to_vec();
            mutate(&mut bytes, edits);
            return bytes;
        }
        MsgMutation::LeafHead(path, _) | MsgMutation::Replace(path, _) => (path, m),
    };
    let mut root = rmpv::decode::read_value(&mut &original[..]).expect("fixture is msgpack");
    let to_leaf = matches!(edit, MsgMutation::LeafHead(..));
    match (edit, msg_node(&mut root, path, to_leaf)) {
        (MsgMutation::LeafHead(_, edits), Msg::Ext(_, payload)) => {
            // The head is the array marker, the shape, the dtype name and the bin length.
            let head = payload.len().min(40);
            mutate_within(payload, 0..head, edits);
        }
        (MsgMutation::Replace(_, v), node) => *node = v.to_msg(),
        _ => {}
    }
    encode(&root)
}

proptest! {
    #![proptest_config(config(fuzzing::DEFAULT_CASES, REGRESSIONS))]

    #[test]
    fn flax_msgpack(m in msg_mutation()) {
        let original = std::fs::read(fixtures().join(OCTO_CHECKPOINT)).expect("fixture");
        let _ = flax::decode_tensors(&mutate_msgpack(&original, &m), &Device::Cpu);
    }
}

// ---------------------------------------------------------------- PyTorch .pt

const PT_FILES: &[&str] =
    &["openvla/oft_tiny/proprio_projector--5_checkpoint.pt", "openvla/oft_tiny/action_head--5_checkpoint.pt"];

/// The entries of a zip archive, in order.
fn unzip(bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
    let mut zip = zip::ZipArchive::new(std::io::Cursor::new(bytes)).expect("fixture is a zip");
    (0..zip.len())
        .map(|i| {
            let mut f = zip.by_index(i).expect("entry");
            let mut data = Vec::new();
            f.read_to_end(&mut data).expect("readable");
            (f.name().expect("UTF-8 entry name").to_string(), data)
        })
        .collect()
}

/// A stored (uncompressed) zip archive, as `torch.save` writes.
fn zip_stored(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, data) in entries {
        w.start_file(name.as_str(), opts).expect("zip entry");
        w.write_all(data).expect("zip write");
    }
    w.finish().expect("zip").into_inner()
}

/// Opcodes with operands as `torch.save` writes them in tensor records.
const PICKLE_SNIPPETS: &[&[u8]] = &[
    b"ctorch._utils\n_rebuild_tensor_v2\n",
    b"ctorch._utils\n_rebuild_parameter\n",
    b"ctorch._tensor\n_rebuild_from_type_v2\n",
    b"ctorch\nFloatStorage\n",
    b"ccollections\nOrderedDict\n",
    b"X\x07\x00\x00\x00storage",
    b"X\x01\x00\x00\x000",
    b"X\x03\x00\x00\x00cpu",
    b"X\x01\x00\x00\x00w",
];

/// One opcode of a generated pickle (the ones candle's reader knows, with edge-case operands).
fn pickle_op() -> impl Strategy<Value = Vec<u8>> {
    let simple = prop::sample::select(
        &[
            b'(', b')', b']', b'}', b'd', b'N', 0x88, 0x89, b't', 0x85, 0x86, 0x87, b'R', b'b', 0x81, b'a', b'e', b's',
            b'u', b'Q',
        ][..],
    );
    prop_oneof![
        4 => simple.prop_map(|op| vec![op]),
        2 => (prop::sample::select(&[b'h', b'q'][..]), 0u8..4).prop_map(|(op, id)| vec![op, id]),
        1 => any::<u32>().prop_map(|n| { let mut v = vec![b'J']; v.extend_from_slice(&n.to_le_bytes()); v }),
        1 => prop::sample::select(&[0u32, 3, 1 << 31, u32::MAX][..]).prop_map(|n| { let mut v = vec![b'X']; v.extend_from_slice(&n.to_le_bytes()); v.extend_from_slice(b"abc"); v }),
        1 => prop::sample::select(PICKLE_SNIPPETS).prop_map(<[u8]>::to_vec),
        1 => Just(vec![0x8a, 8, 0, 0, 0, 0, 0, 0, 0, 0x40]),
    ]
}

/// How a `.pt` file is damaged: its bytes, its pickle (re-zipped, so the archive stays valid),
/// or its pickle replaced by a generated opcode stream.
#[derive(Debug, Clone)]
enum PtMutation {
    FileBytes(Vec<Mutation>),
    PickleBytes(Vec<Mutation>),
    Pickle(Vec<Vec<u8>>),
    StorageBytes(Index, Vec<Mutation>),
}

fn pt_mutation() -> impl Strategy<Value = PtMutation> {
    prop_oneof![
        1 => fuzzing::mutations().prop_map(PtMutation::FileBytes),
        4 => fuzzing::mutations().prop_map(PtMutation::PickleBytes),
        3 => prop::collection::vec(pickle_op(), 0..64).prop_map(PtMutation::Pickle),
        1 => (any::<Index>(), fuzzing::mutations()).prop_map(|(i, m)| PtMutation::StorageBytes(i, m)),
    ]
}

fn mutate_pt(original: &[u8], m: &PtMutation) -> Vec<u8> {
    if let PtMutation::FileBytes(edits) = m {
        let mut bytes = original.to_vec();
        mutate(&mut bytes, edits);
        return bytes;
    }
    let mut entries = unzip(original);
    let pickle = entries.iter().position(|(n, _)| n.ends_with("data.pkl")).expect("a data.pkl");
    match m {
        PtMutation::PickleBytes(edits) => mutate(&mut entries[pickle].1, edits),
        PtMutation::Pickle(ops) => {
            let mut p = vec![0x80, 2];
            p.extend(ops.iter().flatten());
            p.push(b'.');
            entries[pickle].1 = p;
        }
        PtMutation::StorageBytes(i, edits) => {
            let storages: Vec<usize> = (0..entries.len()).filter(|&k| entries[k].0.contains("/data/")).collect();
            let k = storages[i.index(storages.len())];
            mutate(&mut entries[k].1, edits);
        }
        PtMutation::FileBytes(_) => unreachable!("handled above"),
    }
    zip_stored(&entries)
}

proptest! {
    #![proptest_config(config(fuzzing::DEFAULT_CASES, REGRESSIONS))]

    #[test]
    fn pytorch_state_dicts(file in prop::sample::select(PT_FILES), m in pt_mutation()) {
        let original = std::fs::read(fixtures().join(file)).expect("fixture");
        let dir = Scratch::new("pt");
        let path = dir.0.join("head--1_checkpoint.pt");
        std::fs::write(&path, mutate_pt(&original, &m)).expect("write");
        let _ = pt::read_state_dict(&path);
    }
}

// ---------------------------------------------------------------- directories

/// Checkpoint directories and the JSON files (and tokenizer) of each that a load reads.
const DIRS: &[(&str, &[&str])] = &[
    ("pi0/pi0_tiny", &["config.json", "policy_preprocessor.json", "policy_postprocessor.json", "tokenizer.json"]),
    ("affordance/pi05_stage1", &["config.json", "policy_preprocessor.json", "tokenizer.json"]),
    (
        "openvla/openvla_tiny",
        &["config.json", "preprocessor_config.json", "model.safetensors.index.json", "tokenizer.json"],
    ),
    ("openvla/oft_tiny", &["config.json", "dataset_statistics.json", "preprocessor_config.json"]),
    ("octo/octo_tiny", &["config.json", "dataset_statistics.json"]),
    ("affordance/octo_stage1", &["config.json", "tokenizer.json"]),
];

/// A well-formed request for a loaded policy, built from its spec alone.
fn request_for(spec: &a4a_models::PolicySpec) -> Request {
    let images = spec
        .cameras
        .iter()
        .map(|c| {
            let (w, h) = (c.width.clamp(1, 256), c.height.clamp(1, 256));
            (c.name.clone(), Image::rgb8(h, w, vec![100; w * h * 3]).expect("valid image"))
        })
        .collect();
    let state = spec.state_dim.filter(|_| spec.stage == Stage::Action).map(|d| vec![0.1; d.min(1024)]);
    let points = spec.affordance.as_ref().map(|a| PointQuery {
        num_points: a.num_points,
        frames: a.context_frames,
        xyz: vec![0.5; (a.num_points * a.context_frames * 3).min(1 << 16)],
        valid: vec![true; a.num_points.min(1 << 16)],
        horizon: a.horizon,
    });
    Request {
        observation: Observation {
            images,
            state,
            instruction: Instruction::Text("pick up the red cup".into()),
            ..Default::default()
        },
        points,
        unnorm_key: spec.default_unnorm_key.clone().or_else(|| spec.unnorm_keys.first().cloned()),
        ..Default::default()
    }
}

fn load_and_prepare(dir: &Path) {
    let Ok(policy) = policies::load(dir, &LoadOptions::default()) else { return };
    let req = request_for(policy.spec());
    if policy.spec().validate(&req).is_ok() {
        let _ = policy.prepare(&req);
    }
}

proptest! {
    #![proptest_config(config(fuzzing::DEFAULT_CASES, REGRESSIONS))]

    #[test]
    fn checkpoint_directories(
        which in any::<Index>(),
        file in any::<Index>(),
        m in json_mutation(),
    ) {
        let (dir, files) = DIRS[which.index(DIRS.len())];
        let file = files[file.index(files.len())];
        let scratch = Scratch::copy_of(&fixtures().join(dir), "dir");
        let path = scratch.0.join(file);
        let original = std::fs::read(&path).expect("fixture file");
        std::fs::write(&path, fuzzing::apply_json(&original, &m)).expect("write");
        load_and_prepare(&scratch.0);
    }
}

// ---------------------------------------------------------------- fixed cases

/// The reader of the OFT heads gives exactly what candle's reader gives on released files.
#[test]
fn state_dicts_read_like_candle() {
    for file in PT_FILES {
        let path = fixtures().join(file);
        let ours: HashMap<String, Tensor> = pt::read_state_dict(&path).expect("readable").into_iter().collect();
        let theirs: HashMap<String, Tensor> =
            candle_core::pickle::read_all_with_key(&path, None).expect("readable").into_iter().collect();
        assert_eq!(ours.len(), theirs.len(), "{file}");
        for (k, t) in &theirs {
            let o = &ours[k];
            assert_eq!((o.dims(), o.dtype()), (t.dims(), t.dtype()), "{file}: {k}");
            let diff = (o.to_dtype(DType::F32).unwrap() - t.to_dtype(DType::F32).unwrap()).unwrap();
            assert_eq!(diff.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap(), 0.0, "{file}: {k}");
        }
    }
}

/// `torch.save`'s pickles stay well inside the scan's object budget.
#[test]
fn released_pickles_pass_the_scan() {
    for file in PT_FILES {
        let entries = unzip(&std::fs::read(fixtures().join(file)).unwrap());
        let (_, pickle) = entries.iter().find(|(n, _)| n.ends_with("data.pkl")).unwrap();
        pt::scan(pickle).unwrap();
    }
}

/// The fixture's pickle with its first tensor record edited: `edit` gets the bytes from the
/// `_rebuild_tensor_v2` global on.
fn pt_with_edited_pickle(edit: impl Fn(&mut Vec<u8>)) -> (Scratch, std::path::PathBuf) {
    let original = std::fs::read(fixtures().join(PT_FILES[0])).unwrap();
    let mut entries = unzip(&original);
    let pickle = entries.iter().position(|(n, _)| n.ends_with("data.pkl")).unwrap();
    edit(&mut entries[pickle].1);
    let dir = Scratch::new("pt-case");
    let path = dir.0.join("proprio_projector--1_checkpoint.pt");
    std::fs::write(&path, zip_stored(&entries)).unwrap();
    (dir, path)
}

fn pt_error(path: &Path) -> String {
    match pt::read_state_dict(path) {
        Err(e @ PolicyError::Checkpoint { .. }) => e.to_string(),
        Err(other) => panic!("not a checkpoint error: {other}"),
        Ok(t) => panic!("loaded {} tensors", t.len()),
    }
}

/// A tensor whose size tuple claims 2^40 elements: candle's reader allocates it as stated (an
/// abort, not a panic); ours compares it with the storage first.
#[test]
fn pt_shape_larger_than_its_storage_is_an_error() {
    // Protocol-2 `torch.save` writes small sizes as BININT1/2 inside a TUPLE1/2: replace the
    // first size tuple's leading dim with a LONG1 of 2^40.
    let (_dir, path) = pt_with_edited_pickle(|p| {
        let at = find(p, b"_rebuild_tensor_v2").expect("a tensor record");
        // After the storage persistent id: `K <offset>` then the size: `K <d0>`.
        let q = at + find(&p[at..], b"QK").expect("storage then offset") + 3;
        let int_len = match p[q] {
            b'K' => 2,
            b'M' => 3,
            other => panic!("the size starts with opcode {other:#x}"),
        };
        p.splice(q..q + int_len, [0x8a, 6, 0, 0, 0, 0, 0, 1]);
    });
    let err = pt_error(&path);
    assert!(err.contains("does not fit storage") && err.contains("1099511627776"), "{err}");
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}

/// A `_rebuild_tensor_v2` with two arguments: candle's reader indexes past the tuple (a panic).
#[test]
fn pt_short_rebuild_arguments_are_an_error() {
    let mut p = vec![0x80, 2, b'}', b'(', b'X', 1, 0, 0, 0, b'w'];
    p.extend_from_slice(b"ctorch._utils\n_rebuild_tensor_v2\n");
    p.extend_from_slice(&[b'K', 0, b'K', 1, 0x86, b'R', b'u', b'.']);
    let (_dir, path) = pt_with_edited_pickle(|pickle| *pickle = p.clone());
    let err = pt_error(&path);
    assert!(err.contains("w: _rebuild_tensor_v2 needs"), "{err}");
}

/// A memo copy per opcode doubles an object: 40 rounds would be 2^40 objects.
#[test]
fn pt_memo_bomb_is_an_error() {
    let mut p = vec![0x80, 2, b']', b'q', 0];
    for _ in 0..40 {
        p.extend_from_slice(&[b'h', 0, b'h', 0, 0x86, b'q', 0]);
    }
    p.push(b'.');
    let (_dir, path) = pt_with_edited_pickle(|pickle| *pickle = p.clone());
    assert!(pt_error(&path).contains("builds more than"));
}

/// Lists nested 100k deep: dropping them recursively would overflow the stack.
#[test]
fn pt_deep_nesting_is_an_error() {
    let mut p = vec![0x80, 2];
    p.extend(std::iter::repeat_n(b']', 100_000));
    p.extend(std::iter::repeat_n(b'a', 99_999));
    p.push(b'.');
    let (_dir, path) = pt_with_edited_pickle(|pickle| *pickle = p.clone());
    assert!(pt_error(&path).contains("nested deeper"));
}

/// A leaf whose shape multiplies past 2^64: the byte count used to be computed unchecked
/// (a panic in debug builds; in release it wrapped to 0 and an empty leaf was accepted with a
/// shape of 2^68 elements).
#[test]
fn flax_leaf_shape_overflow_is_an_error() {
    let leaf = MsgValue::Leaf { shape: vec![1 << 32, 1 << 32, 16], dtype: "float32".into(), data_len: 0 };
    let file = encode(&Msg::Map(vec![(Msg::from("kernel"), leaf.to_msg())]));
    let err = flax::decode_tensors(&file, &Device::Cpu).unwrap_err();
    assert!(err.starts_with("kernel: shape [4294967296, 4294967296, 16]"), "{err}");
}

/// The unmutated directories load and prepare the request the target builds: the mutations
/// start from inputs that reach every stage of a load.
#[test]
fn fixture_directories_load_and_prepare() {
    for (dir, _) in DIRS {
        let policy = policies::load(&fixtures().join(dir), &LoadOptions::default()).expect(dir);
        let req = request_for(policy.spec());
        policy.spec().validate(&req).expect(dir);
        policy.prepare(&req).expect(dir);
    }
}

/// A tokenizer.json damaged inside its `decoder` block (a byte flipped in transfer, a file
/// edited by hand): the tokenizers parser panics there instead of returning its syntax error.
/// Each family's load answers a checkpoint error naming the file.
#[test]
fn tokenizer_with_a_broken_decoder_is_an_error() {
    for dir in ["pi0/pi0_tiny", "openvla/openvla_tiny", "affordance/octo_stage1"] {
        let scratch = Scratch::copy_of(&fixtures().join(dir), "tok");
        let path = scratch.0.join("tokenizer.json");
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("\"decoder\": {"), "{dir}");
        std::fs::write(&path, text.replacen("\"decoder\": {", "\"decoder\": {,", 1)).unwrap();
        let err = policies::load(&scratch.0, &LoadOptions::default()).err().expect("refused");
        assert!(matches!(err, PolicyError::Checkpoint { .. }), "{dir}: {err}");
        assert!(err.to_string().contains("tokenizer.json"), "{dir}: {err}");
    }
}
