//! Fuzz target for the JPEG/PNG decoding of `api::image` under a small pixel limit: mutations
//! of valid files (bytes anywhere, and PNG chunks edited with their CRC recomputed so the
//! decoder gets past the checksum) must decode within the limit or fail with an
//! INVALID_ARGUMENT on the image's field; never panic, never allocate past [`MAX_ALLOC`].
//! Cases per run: `PROPTEST_CASES` (docs/fuzzing.md).

#[path = "../../models/tests/fuzzing/mod.rs"]
mod fuzzing;

use std::io::Cursor;

use a4a_models::{Pixels, PolicyError};
use a4a_proto::v1 as pb;
use a4a_server::ServeError;
use a4a_server::api::{self, RequestLimits};
use fuzzing::{CappedAlloc, Mutation, config, mutate, mutate_within};
use image::{DynamicImage, ImageFormat};
use proptest::prelude::*;
use proptest::sample::Index;

/// Pixel limit of the target: 64 × 64.
const MAX_PIXELS: u64 = 64 * 64;
/// Largest single allocation allowed while decoding under [`MAX_PIXELS`]: far above what a
/// 64 × 64 image needs (the decoders' own limit is 4 bytes per output byte), far below what
/// a header claiming 60000 × 60000 would ask for.
const MAX_ALLOC: usize = 8 << 20;

/// Where proptest records failing cases (committed; replayed first).
const REGRESSIONS: &str = "proptest-regressions/fuzz_images.txt";

#[global_allocator]
static ALLOC: CappedAlloc = CappedAlloc { max: MAX_ALLOC };

const FIELD: &str = "observation.images[\"cam\"]";

// Written with `..` so that limits added later keep their defaults here.
#[allow(clippy::needless_update)]
fn limits() -> RequestLimits {
    RequestLimits { max_image_pixels: MAX_PIXELS, ..RequestLimits::default() }
}

/// A valid file the way a client's imaging library writes it.
#[derive(Debug, Clone)]
struct Original {
    format: ImageFormat,
    width: u32,
    height: u32,
    color: u8,
}

impl Original {
    fn encode(&self) -> Vec<u8> {
        let (w, h) = (self.width, self.height);
        let rgb = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 9) as u8, (y * 7) as u8, (x ^ y) as u8]));
        let img = match (self.format, self.color) {
            (_, 0) => DynamicImage::ImageRgb8(rgb),
            (_, 1) => DynamicImage::ImageLuma8(DynamicImage::ImageRgb8(rgb).into_luma8()),
            (ImageFormat::Png, 2) => DynamicImage::ImageRgba8(DynamicImage::ImageRgb8(rgb).into_rgba8()),
            (ImageFormat::Png, _) => DynamicImage::ImageRgb16(DynamicImage::ImageRgb8(rgb).into_rgb16()),
            _ => DynamicImage::ImageRgb8(rgb),
        };
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, self.format).expect("encodable");
        out.into_inner()
    }
}

fn original() -> impl Strategy<Value = Original> {
    (prop::sample::select(&[ImageFormat::Png, ImageFormat::Jpeg][..]), 1u32..=64, 1u32..=64, 0u8..4)
        .prop_map(|(format, width, height, color)| Original { format, width, height, color })
}

/// How the file is damaged.
#[derive(Debug, Clone)]
enum ImageMutation {
    /// Byte edits anywhere.
    Bytes(Vec<Mutation>),
    /// Byte edits of the first 64 bytes (signature, IHDR / SOI, APP0, the first tables).
    Head(Vec<Mutation>),
    /// PNG: byte edits inside one chunk's data, CRC recomputed.
    PngChunk(Index, Vec<Mutation>),
    /// PNG: IHDR width and height replaced, CRC recomputed.
    PngSize(u32, u32),
}

fn dimension() -> impl Strategy<Value = u32> {
    prop::sample::select(&[0u32, 1, 63, 64, 65, 4096, 60_000, 0x7fff_ffff, 0x8000_0000, u32::MAX][..])
}

fn image_mutation() -> impl Strategy<Value = ImageMutation> {
    prop_oneof![
        3 => fuzzing::mutations().prop_map(ImageMutation::Bytes),
        2 => fuzzing::mutations().prop_map(ImageMutation::Head),
        3 => (any::<Index>(), fuzzing::mutations()).prop_map(|(i, m)| ImageMutation::PngChunk(i, m)),
        1 => (dimension(), dimension()).prop_map(|(w, h)| ImageMutation::PngSize(w, h)),
    ]
}

/// CRC-32 (ISO-HDLC) as PNG chunks carry it.
fn crc32(parts: &[&[u8]]) -> u32 {
    let mut crc = !0u32;
    for &b in parts.iter().flat_map(|p| p.iter()) {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

/// The chunks of a PNG file: `(type, data)` after the 8-byte signature.
fn png_chunks(bytes: &[u8]) -> Vec<([u8; 4], Vec<u8>)> {
    let mut chunks = Vec::new();
    let mut at = 8;
    while at + 12 <= bytes.len() {
        let len = u32::from_be_bytes(bytes[at..at + 4].try_into().unwrap()) as usize;
        let kind: [u8; 4] = bytes[at + 4..at + 8].try_into().unwrap();
        chunks.push((kind, bytes[at + 8..at + 8 + len].to_vec()));
        at += 12 + len;
    }
    chunks
}

fn png_file(chunks: &[([u8; 4], Vec<u8>)]) -> Vec<u8> {
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    for (kind, data) in chunks {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        out.extend_from_slice(&crc32(&[kind, data]).to_be_bytes());
    }
    out
}

fn damaged(original: &Original, m: &ImageMutation) -> Vec<u8> {
    let mut bytes = original.encode();
    match m {
        ImageMutation::Bytes(edits) => mutate(&mut bytes, edits),
        ImageMutation::Head(edits) => mutate_within(&mut bytes, 0..64, edits),
        ImageMutation::PngChunk(i, edits) if original.format == ImageFormat::Png => {
            let mut chunks = png_chunks(&bytes);
            let k = i.index(chunks.len());
            mutate(&mut chunks[k].1, edits);
            bytes = png_file(&chunks);
        }
        ImageMutation::PngSize(w, h) if original.format == ImageFormat::Png => {
            let mut chunks = png_chunks(&bytes);
            chunks[0].1[..4].copy_from_slice(&w.to_be_bytes());
            chunks[0].1[4..8].copy_from_slice(&h.to_be_bytes());
            bytes = png_file(&chunks);
        }
        // JPEG has no chunk CRCs: chunk-level edits are plain byte edits.
        ImageMutation::PngChunk(_, edits) => mutate(&mut bytes, edits),
        ImageMutation::PngSize(..) => {}
    }
    bytes
}

/// Decodes as the service does and checks the outcome.
fn check(data: Vec<u8>, encoding: pb::ImageEncoding, width: u32, height: u32) {
    let img = pb::Image { data, encoding: encoding as i32, width, height };
    match api::image(img, FIELD, &limits()) {
        Ok(img) => {
            assert!((img.width * img.height) as u64 <= MAX_PIXELS, "{}x{} over the limit", img.width, img.height);
            let Pixels::Rgb8(p) = &img.pixels else { panic!("decoded images are RGB8") };
            assert_eq!(p.len(), img.width * img.height * 3);
        }
        Err(ServeError::Policy(PolicyError::InvalidInput { field, .. })) => {
            assert!(field.starts_with(FIELD), "error on {field:?}, not the image's field");
        }
        Err(other) => panic!("not INVALID_ARGUMENT: {other}"),
    }
}

proptest! {
    #![proptest_config(config(fuzzing::DEFAULT_CASES * 2, REGRESSIONS))]

    #[test]
    fn encoded_images(
        original in original(),
        m in image_mutation(),
        declared in any::<bool>(),
        guessed in any::<bool>(),
    ) {
        let data = damaged(&original, &m);
        let encoding = match (guessed, original.format) {
            (true, _) => pb::ImageEncoding::Unspecified,
            (false, ImageFormat::Png) => pb::ImageEncoding::Png,
            (false, _) => pb::ImageEncoding::Jpeg,
        };
        let (w, h) = if declared { (original.width, original.height) } else { (0, 0) };
        check(data, encoding, w, h);
    }

    #[test]
    fn raw_images(width in dimension(), height in dimension(), len in prop::sample::select(&[0usize, 1, 3, 12, 12288, 12289][..])) {
        check(vec![7; len], pb::ImageEncoding::Rgb8, width, height);
    }
}

/// A PNG whose IHDR claims 60000 × 60000 (CRC intact) is refused from its header, before the
/// decoder allocates anything for it (the decoder's memory limit or the pixel limit, whichever
/// looks first; the allocation cap of this binary proves nothing was allocated for it).
#[test]
fn huge_png_header_is_refused_before_decoding() {
    let original = Original { format: ImageFormat::Png, width: 8, height: 8, color: 0 };
    let data = damaged(&original, &ImageMutation::PngSize(60_000, 60_000));
    let img = pb::Image { data, encoding: pb::ImageEncoding::Png as i32, width: 0, height: 0 };
    let err = api::image(img, FIELD, &limits()).unwrap_err();
    let msg = err.to_string();
    assert!(msg.starts_with(FIELD), "{msg}");
    assert!(msg.contains("60000x60000") || msg.contains("Memory limit exceeded"), "{msg}");
}
