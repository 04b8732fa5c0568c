//! Writes the JSON request of the grpcurl walk-through (`docs/examples/predict_pi0_tiny.json`):
//! a small JPEG scene (a red cube on a table) in base64 for the `image` camera, an 8-value
//! state, an instruction and a seed, in the protobuf JSON mapping grpcurl reads.
//!
//! ```sh
//! cargo run -p a4a-client --example grpcurl_request > docs/examples/predict_pi0_tiny.json
//! ```

use std::io::Cursor;

/// Scene size, pixels.
const WIDTH: u32 = 64;
const HEIGHT: u32 = 48;
/// Side of the cube, pixels.
const CUBE: u32 = 14;
const JPEG_QUALITY: u8 = 85;

fn scene() -> image::RgbImage {
    image::RgbImage::from_fn(WIDTH, HEIGHT, |x, y| {
        let (cx, cy) = (WIDTH / 2, HEIGHT / 2 + 4);
        if x.abs_diff(cx) < CUBE / 2 && y.abs_diff(cy) < CUBE / 2 {
            image::Rgb([200, 30, 30])
        } else if y < HEIGHT / 3 {
            image::Rgb([180, 190, 200])
        } else {
            image::Rgb([120 + (x % 8) as u8, 90 + (y % 5) as u8, 60])
        }
    })
}

/// Standard base64 with padding (RFC 4648 §4), as the protobuf JSON mapping writes bytes.
fn base64(bytes: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [chunk[0], chunk.get(1).copied().unwrap_or(0), chunk.get(2).copied().unwrap_or(0)];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for (i, shift) in [18, 12, 6, 0].into_iter().enumerate() {
            if i <= chunk.len() {
                out.push(ALPHABET[((n >> shift) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

fn main() -> anyhow::Result<()> {
    let mut jpeg = Cursor::new(Vec::new());
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, JPEG_QUALITY).encode_image(&scene())?;
    let request = serde_json::json!({
        "model": "pi0_tiny",
        "observation": {
            "images": {
                "image": {
                    "data": base64(jpeg.get_ref()),
                    "encoding": "IMAGE_ENCODING_JPEG"
                }
            },
            "state": [0.0, 0.1, -0.1, 0.2, -0.2, 0.3, -0.3, 1.0],
            "instruction": "pick up the red cube"
        },
        "sampling": { "seed": "7" }
    });
    println!("{}", serde_json::to_string_pretty(&request)?);
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn base64_matches_rfc_4648_vectors() {
        for (plain, encoded) in
            [("", ""), ("f", "Zg=="), ("fo", "Zm8="), ("foo", "Zm9v"), ("foob", "Zm9vYg=="), ("foobar", "Zm9vYmFy")]
        {
            assert_eq!(super::base64(plain.as_bytes()), encoded);
        }
    }
}
