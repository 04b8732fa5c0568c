//! Shared pieces of the fuzz targets (docs/fuzzing.md): the case count, byte and JSON mutations
//! of real fixture files, and an allocator that turns an unbounded allocation into a failure.
//! Included by the fuzz test files of both crates.
#![allow(dead_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};

use proptest::prelude::*;
use proptest::sample::Index;
use proptest::test_runner::{Config, FileFailurePersistence};
use serde_json::Value;

/// Cases per target when `PROPTEST_CASES` is not set: enough to exercise every mutation kind
/// on every file in a CI run, small enough for all targets together to stay under a minute.
pub const DEFAULT_CASES: u32 = 64;

/// The proptest configuration of a target: `PROPTEST_CASES` (or `default_cases`), shrinking
/// bounded so that a failure found late still reports promptly, failures recorded in
/// `regressions` (relative to the crate, `proptest-regressions/<test file>.txt`) and replayed
/// first on every run.
pub fn config(default_cases: u32, regressions: &'static str) -> Config {
    let cases = std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(default_cases);
    Config {
        cases,
        max_shrink_iters: 256,
        failure_persistence: Some(Box::new(FileFailurePersistence::Direct(regressions))),
        ..Config::default()
    }
}

/// A global allocator that refuses any single allocation over `max` bytes. The refusal is
/// `handle_alloc_error`, which aborts the test binary with "memory allocation of N bytes
/// failed": what an unchecked size from a file or a request would do to the server.
pub struct CappedAlloc {
    /// Largest allocation allowed, in bytes.
    pub max: usize,
}

// SAFETY: forwards to the system allocator; a refused allocation returns null as the trait allows.
unsafe impl GlobalAlloc for CappedAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() > self.max { std::ptr::null_mut() } else { unsafe { System.alloc(layout) } }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if layout.size() > self.max { std::ptr::null_mut() } else { unsafe { System.alloc_zeroed(layout) } }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > self.max { std::ptr::null_mut() } else { unsafe { System.realloc(ptr, layout, new_size) } }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// The repository's fixtures directory.
pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures")
}

/// Integers that sit on the edges parsers get wrong: zero, sign bits, widths, lengths of 2^32
/// and 2^60.
const INTERESTING: &[u64] = &[
    0,
    1,
    0x7f,
    0x80,
    0xff,
    0x7fff,
    0x8000,
    0xffff,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_ffff,
    1 << 32,
    1 << 40,
    1 << 60,
    i64::MAX as u64,
    u64::MAX,
];

/// One edit of a byte string; positions are relative to its length.
#[derive(Debug, Clone)]
pub enum Mutation {
    /// Flips one bit.
    Flip(Index, u8),
    /// Overwrites one byte.
    Set(Index, u8),
    /// Overwrites `width` bytes with an edge-case integer, little- or big-endian.
    Integer { at: Index, value: u64, width: usize, big_endian: bool },
    /// Cuts the tail off.
    Truncate(Index),
    /// Inserts bytes.
    Insert(Index, Vec<u8>),
    /// Removes up to `len` bytes.
    Remove(Index, usize),
    /// Repeats a chunk `times` times in place.
    Repeat { at: Index, len: usize, times: usize },
}

/// Strategy of one [`Mutation`].
pub fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        3 => (any::<Index>(), 0u8..8).prop_map(|(i, b)| Mutation::Flip(i, b)),
        2 => (any::<Index>(), any::<u8>()).prop_map(|(i, b)| Mutation::Set(i, b)),
        3 => (any::<Index>(), prop::sample::select(INTERESTING), prop::sample::select(&[1usize, 2, 4, 8][..]), any::<bool>())
            .prop_map(|(at, value, width, big_endian)| Mutation::Integer { at, value, width, big_endian }),
        1 => any::<Index>().prop_map(Mutation::Truncate),
        1 => (any::<Index>(), prop::collection::vec(any::<u8>(), 1..16)).prop_map(|(i, b)| Mutation::Insert(i, b)),
        1 => (any::<Index>(), 1usize..64).prop_map(|(i, n)| Mutation::Remove(i, n)),
        1 => (any::<Index>(), 1usize..32, 1usize..8).prop_map(|(at, len, times)| Mutation::Repeat { at, len, times }),
    ]
}

/// Strategy of a short list of mutations.
pub fn mutations() -> impl Strategy<Value = Vec<Mutation>> {
    prop::collection::vec(mutation(), 1..6)
}

/// Applies `edits` to `bytes[window]` (positions fall inside the window; the bytes after it
/// move with insertions and removals). An empty window gets insertions only.
pub fn mutate_within(bytes: &mut Vec<u8>, window: std::ops::Range<usize>, edits: &[Mutation]) {
    let (start, mut end) = (window.start.min(bytes.len()), window.end.min(bytes.len()));
    for m in edits {
        let len = end - start;
        let pos = |i: &Index| if len == 0 { start } else { start + i.index(len) };
        match m {
            Mutation::Flip(i, bit) if len > 0 => bytes[pos(i)] ^= 1 << bit,
            Mutation::Set(i, b) if len > 0 => bytes[pos(i)] = *b,
            Mutation::Integer { at, value, width, big_endian } if len > 0 => {
                let p = pos(at);
                let raw = if *big_endian { value.to_be_bytes() } else { value.to_le_bytes() };
                let raw = if *big_endian { &raw[8 - width..] } else { &raw[..*width] };
                for (k, b) in raw.iter().enumerate().take(end - p) {
                    bytes[p + k] = *b;
                }
            }
            Mutation::Truncate(i) if len > 0 => {
                let p = pos(i);
                bytes.drain(p..end);
                end = p;
            }
            Mutation::Insert(i, ins) => {
                let p = pos(i);
                bytes.splice(p..p, ins.iter().copied());
                end += ins.len();
            }
            Mutation::Remove(i, n) if len > 0 => {
                let p = pos(i);
                let q = (p + n).min(end);
                bytes.drain(p..q);
                end -= q - p;
            }
            Mutation::Repeat { at, len: n, times } if len > 0 => {
                let p = pos(at);
                let chunk: Vec<u8> = bytes[p..(p + n).min(end)].to_vec();
                let copies: Vec<u8> = chunk.iter().copied().cycle().take(chunk.len() * times).collect();
                end += copies.len();
                bytes.splice(p..p, copies);
            }
            _ => {}
        }
    }
}

/// Applies `edits` anywhere in `bytes`.
pub fn mutate(bytes: &mut Vec<u8>, edits: &[Mutation]) {
    let n = bytes.len();
    mutate_within(bytes, 0..n, edits);
}

/// A value a JSON edit writes: edge-case numbers, wrong types, empty and large containers.
pub fn json_value() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        prop::sample::select(INTERESTING).prop_map(Value::from),
        prop::sample::select(&[-1i64, -2, i64::MIN, -(1 << 31)][..]).prop_map(Value::from),
        prop::sample::select(&[0.5f64, -0.0, 1e-45, 3.4e38, -3.4e38, 1e308, -1e308][..]).prop_map(Value::from),
        "[a-z_.]{0,12}".prop_map(Value::from),
        Just(Value::from("x".repeat(1 << 16))),
        Just(Value::Array(vec![])),
        Just(Value::Object(Default::default())),
        (1usize..2048).prop_map(|n| Value::Array((0..n).map(|i| Value::from(i as f64 * 0.5)).collect())),
    ]
}

/// One structural edit of a JSON document: a path of child choices from the root, then a
/// replacement, a removal or a duplication at that node.
#[derive(Debug, Clone)]
pub enum JsonEdit {
    /// Replaces the node with a value.
    Replace(Vec<Index>, Value),
    /// Removes the node from its parent.
    Remove(Vec<Index>),
    /// Appends a copy of the node to its parent array, or repeats an object's first entry
    /// under a new key.
    Duplicate(Vec<Index>),
}

/// Strategy of a short list of JSON edits.
pub fn json_edits() -> impl Strategy<Value = Vec<JsonEdit>> {
    let path = || prop::collection::vec(any::<Index>(), 0..7);
    let edit = prop_oneof![
        4 => (path(), json_value()).prop_map(|(p, v)| JsonEdit::Replace(p, v)),
        2 => path().prop_map(JsonEdit::Remove),
        1 => path().prop_map(JsonEdit::Duplicate),
    ];
    prop::collection::vec(edit, 1..4)
}

/// Applies JSON edits; a path stops early at a leaf.
pub fn edit_json(doc: &mut Value, edits: &[JsonEdit]) {
    fn children(v: &mut Value) -> Option<usize> {
        match v {
            Value::Object(m) if !m.is_empty() => Some(m.len()),
            Value::Array(a) if !a.is_empty() => Some(a.len()),
            _ => None,
        }
    }
    fn child(v: &mut Value, i: usize) -> &mut Value {
        match v {
            Value::Object(m) => m.values_mut().nth(i).expect("index within len"),
            Value::Array(a) => &mut a[i],
            _ => unreachable!("only containers have children"),
        }
    }
    for edit in edits {
        let path = match edit {
            JsonEdit::Replace(p, _) | JsonEdit::Remove(p) | JsonEdit::Duplicate(p) => p,
        };
        // Walk to the parent of the target node.
        let mut node = &mut *doc;
        let mut steps = path.iter().peekable();
        let mut target = None;
        while let Some(step) = steps.next() {
            let Some(n) = children(node) else { break };
            let i = step.index(n);
            if steps.peek().is_none() || children(child(node, i)).is_none() {
                target = Some(i);
                break;
            }
            node = child(node, i);
        }
        let Some(i) = target else {
            if let JsonEdit::Replace(_, v) = edit {
                *node = v.clone();
            }
            continue;
        };
        match (edit, node) {
            (JsonEdit::Replace(_, v), parent) => *child(parent, i) = v.clone(),
            (JsonEdit::Remove(_), Value::Object(m)) => {
                let key = m.keys().nth(i).cloned().expect("index within len");
                m.shift_remove(&key);
            }
            (JsonEdit::Remove(_), Value::Array(a)) => {
                a.remove(i);
            }
            (JsonEdit::Duplicate(_), Value::Array(a)) => {
                let v = a[i].clone();
                a.push(v);
            }
            (JsonEdit::Duplicate(_), Value::Object(m)) => {
                let (k, v) = m.iter().nth(i).map(|(k, v)| (k.clone(), v.clone())).expect("index within len");
                m.insert(format!("{k}_copy"), v);
            }
            _ => {}
        }
    }
}

/// A JSON file edited structurally or, for a share of the cases, byte-mutated as text.
#[derive(Debug, Clone)]
pub enum JsonMutation {
    /// Structural edits, re-serialised.
    Edits(Vec<JsonEdit>),
    /// Byte mutations of the file as written.
    Bytes(Vec<Mutation>),
}

/// Strategy of a [`JsonMutation`]: mostly structural, since most byte edits only break the syntax.
pub fn json_mutation() -> impl Strategy<Value = JsonMutation> {
    prop_oneof![4 => json_edits().prop_map(JsonMutation::Edits), 1 => mutations().prop_map(JsonMutation::Bytes)]
}

/// `original` (JSON text) under `m`.
pub fn apply_json(original: &[u8], m: &JsonMutation) -> Vec<u8> {
    match m {
        JsonMutation::Edits(edits) => {
            let mut doc: Value = serde_json::from_slice(original).expect("fixture is JSON");
            edit_json(&mut doc, edits);
            serde_json::to_vec_pretty(&doc).expect("serialisable")
        }
        JsonMutation::Bytes(edits) => {
            let mut bytes = original.to_vec();
            mutate(&mut bytes, edits);
            bytes
        }
    }
}

/// A scratch directory removed on drop.
pub struct Scratch(pub PathBuf);

impl Scratch {
    /// A fresh empty directory under the system temp dir.
    pub fn new(tag: &str) -> Scratch {
        use std::sync::atomic::{AtomicUsize, Ordering};
        static NEXT: AtomicUsize = AtomicUsize::new(0);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("a4a-fuzz-{tag}-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("scratch dir");
        Scratch(dir)
    }

    /// A copy of the fixture directory `src` (recursively) in a fresh scratch directory.
    pub fn copy_of(src: &Path, tag: &str) -> Scratch {
        fn copy(src: &Path, dst: &Path) {
            std::fs::create_dir_all(dst).expect("mkdir");
            for e in std::fs::read_dir(src).expect("fixture dir") {
                let e = e.expect("entry");
                let to = dst.join(e.file_name());
                if e.file_type().expect("type").is_dir() {
                    copy(&e.path(), &to);
                } else {
                    std::fs::copy(e.path(), to).expect("copy");
                }
            }
        }
        let s = Scratch::new(tag);
        copy(src, &s.0);
        s
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        std::fs::remove_dir_all(&self.0).ok();
    }
}
