//! Image preprocessing shared by the families: layout changes and byte-/ulp-exact clones of the
//! resizes the reference pipelines run, so that a server fed raw camera frames sees the pixels
//! the model was trained on.
//!
//! - [`resize_bilinear`] / [`resize_with_pad`]: `torch.nn.functional.interpolate(mode="bilinear",
//!   align_corners=False, antialias=False)` on CPU float32 (source index `(dst + 0.5) * in/out - 0.5`
//!   clamped at 0, upper neighbour clamped to the last pixel, F32 weights) to within one F32 ulp,
//!   which is what the LeRobot / openpi `resize_with_pad` builds on (π0, π0.5).
//! - [`resize_bicubic_pil`]: Pillow's `Image.resize(..., BICUBIC)` on RGB8 (antialiased, a = -0.5,
//!   22-bit fixed-point coefficients, horizontal pass then vertical), which is what torchvision's
//!   `resize` does on PIL images (OpenVLA's `PrismaticImageProcessor`).
//! - [`center_crop_tf`]: OpenVLA's evaluation-time centre crop, TF `crop_and_resize` (bilinear,
//!   float32) over the centred box of a given area, then `convert_image_dtype(uint8, saturate)`.

use crate::policy::{Image, Pixels};

/// Fixed-point fraction bits of Pillow's 8-bit resampling (`PRECISION_BITS` in `Resample.c`).
const PIL_PRECISION_BITS: u32 = 32 - 8 - 2;
/// Support of Pillow's bicubic filter.
const PIL_BICUBIC_SUPPORT: f64 = 2.0;

/// RGB8 HWC pixels of an image; float pixels in [0, 1] are rounded to the nearest byte.
pub fn rgb8(img: &Image) -> Vec<u8> {
    match &img.pixels {
        Pixels::Rgb8(v) => v.clone(),
        Pixels::F32(v) => v.iter().map(|&x| (x * 255.0).round().clamp(0.0, 255.0) as u8).collect(),
    }
}

fn pil_bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Per output pixel: first input index and fixed-point weights (`precompute_coeffs` +
/// `normalize_coeffs_8bpc`).
fn pil_coeffs(in_size: usize, out_size: usize) -> Vec<(usize, Vec<i32>)> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = PIL_BICUBIC_SUPPORT * filterscale;
    let one = f64::from(1u32 << PIL_PRECISION_BITS);
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            let ss = 1.0 / filterscale;
            // C's (int) cast truncates toward zero.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let w: Vec<f64> = (xmin..xmax).map(|x| pil_bicubic((x as f64 - center + 0.5) * ss)).collect();
            let ww: f64 = w.iter().sum();
            let k = w
                .iter()
                .map(|&v| {
                    let v = if ww != 0.0 { v / ww } else { v };
                    if v < 0.0 { (-0.5 + v * one) as i32 } else { (0.5 + v * one) as i32 }
                })
                .collect();
            (xmin, k)
        })
        .collect()
}

fn pil_clip8(acc: i64) -> u8 {
    (acc >> PIL_PRECISION_BITS).clamp(0, 255) as u8
}

/// Pillow's `Image.resize((out_w, out_h), Image.BICUBIC)` of an RGB8 HWC image.
pub fn resize_bicubic_pil(src: &[u8], h: usize, w: usize, out_h: usize, out_w: usize) -> Vec<u8> {
    if (h, w) == (out_h, out_w) {
        return src.to_vec();
    }
    let half = 1i64 << (PIL_PRECISION_BITS - 1);
    let horizontal = if w != out_w {
        let coeffs = pil_coeffs(w, out_w);
        let mut out = vec![0u8; h * out_w * 3];
        for y in 0..h {
            for (xx, (xmin, k)) in coeffs.iter().enumerate() {
                for c in 0..3 {
                    let acc = k
                        .iter()
                        .enumerate()
                        .fold(half, |acc, (i, &kv)| acc + i64::from(src[(y * w + xmin + i) * 3 + c]) * i64::from(kv));
                    out[(y * out_w + xx) * 3 + c] = pil_clip8(acc);
                }
            }
        }
        out
    } else {
        src.to_vec()
    };
    if h == out_h {
        return horizontal;
    }
    let coeffs = pil_coeffs(h, out_h);
    let mut out = vec![0u8; out_h * out_w * 3];
    for (yy, (ymin, k)) in coeffs.iter().enumerate() {
        for x in 0..out_w {
            for c in 0..3 {
                let acc = k.iter().enumerate().fold(half, |acc, (i, &kv)| {
                    acc + i64::from(horizontal[((ymin + i) * out_w + x) * 3 + c]) * i64::from(kv)
                });
                out[(yy * out_w + x) * 3 + c] = pil_clip8(acc);
            }
        }
    }
    out
}

/// OpenVLA's `crop_and_resize`: the centred square box of `area` (side `sqrt(area)` in
/// normalised coordinates) of an RGB8 HWC image, bilinearly resampled to `out x out` the way TF's
/// CPU kernel does in float32, clipped to [0, 1] and cast back with `x * 255.5` truncated.
pub fn center_crop_tf(src: &[u8], h: usize, w: usize, area: f32, out: usize) -> Vec<u8> {
    let side = area.sqrt().clamp(0.0, 1.0);
    let lo = (1.0 - side) / 2.0;
    let hi = lo + side;
    let axis = |size: usize| -> Vec<(usize, usize, f32)> {
        let scale = if out > 1 { (hi - lo) * (size - 1) as f32 / (out - 1) as f32 } else { 0.0 };
        (0..out)
            .map(|i| {
                let pos = if out > 1 {
                    lo * (size - 1) as f32 + i as f32 * scale
                } else {
                    0.5 * (lo + hi) * (size - 1) as f32
                };
                // The box lies inside the image, so TF's extrapolation branch never applies.
                let pos = pos.clamp(0.0, (size - 1) as f32);
                let a = pos.floor();
                (a as usize, pos.ceil() as usize, pos - a)
            })
            .collect()
    };
    let (ys, xs) = (axis(h), axis(w));
    let px = |y: usize, x: usize, c: usize| f32::from(src[(y * w + x) * 3 + c]) * (1.0 / 255.0);
    let mut dst = Vec::with_capacity(out * out * 3);
    for &(top, bottom, y_lerp) in &ys {
        for &(left, right, x_lerp) in &xs {
            for c in 0..3 {
                let (tl, tr) = (px(top, left, c), px(top, right, c));
                let (bl, br) = (px(bottom, left, c), px(bottom, right, c));
                let t = tl + (tr - tl) * x_lerp;
                let b = bl + (br - bl) * x_lerp;
                let v = (t + (b - t) * y_lerp).clamp(0.0, 1.0) * 255.5;
                dst.push(v.clamp(0.0, 255.0) as u8);
            }
        }
    }
    dst
}
/// HWC (interleaved RGB) → CHW (planar), any channel count.
pub fn hwc_to_chw(hwc: &[f32], height: usize, width: usize, channels: usize) -> Vec<f32> {
    let mut chw = vec![0f32; hwc.len()];
    for p in 0..height * width {
        for c in 0..channels {
            chw[c * height * width + p] = hwc[p * channels + c];
        }
    }
    chw
}

/// Source taps of one output coordinate: `(i0, i1, w0, w1)`.
fn taps(in_size: usize, out_size: usize) -> Vec<(usize, usize, f32, f32)> {
    if in_size == out_size {
        return (0..out_size).map(|i| (i, i, 1.0, 0.0)).collect();
    }
    let scale = in_size as f32 / out_size as f32;
    (0..out_size)
        .map(|i| {
            // One rounding, as PyTorch's compiled kernel (a fused multiply-add): two roundings move
            // the source coordinate by an ulp, which shifts upsampled pixels by up to 1e-5.
            let src = scale.mul_add(i as f32 + 0.5, -0.5).max(0.0);
            let i0 = (src.floor() as usize).min(in_size - 1);
            let lambda1 = (src - i0 as f32).clamp(0.0, 1.0);
            let i1 = if i0 < in_size - 1 { i0 + 1 } else { i0 };
            (i0, i1, 1.0 - lambda1, lambda1)
        })
        .collect()
}

/// Bilinear resize of planar `chw` (`channels × height × width`) to `out_h × out_w`.
pub fn resize_bilinear(
    chw: &[f32],
    channels: usize,
    height: usize,
    width: usize,
    out_h: usize,
    out_w: usize,
) -> Vec<f32> {
    let (th, tw) = (taps(height, out_h), taps(width, out_w));
    let mut out = Vec::with_capacity(channels * out_h * out_w);
    for c in 0..channels {
        let plane = &chw[c * height * width..(c + 1) * height * width];
        for &(y0, y1, wy0, wy1) in &th {
            let (r0, r1) = (&plane[y0 * width..(y0 + 1) * width], &plane[y1 * width..(y1 + 1) * width]);
            for &(x0, x1, wx0, wx1) in &tw {
                let t0 = r0[x0] * wx0 + r0[x1] * wx1;
                let t1 = r1[x0] * wx0 + r1[x1] * wx1;
                out.push(t0 * wy0 + t1 * wy1);
            }
        }
    }
    out
}

/// Size of the resized content and the (top, left) padding of [`resize_with_pad`].
pub fn resize_with_pad_geometry(
    height: usize,
    width: usize,
    out_h: usize,
    out_w: usize,
) -> (usize, usize, usize, usize) {
    // Python float division and `int()` truncation, as the reference computes them.
    let ratio = f64::max(width as f64 / out_w as f64, height as f64 / out_h as f64);
    let (rh, rw) = ((height as f64 / ratio) as usize, (width as f64 / ratio) as usize);
    (rh, rw, (out_h - rh.min(out_h)) / 2, (out_w - rw.min(out_w)) / 2)
}

/// Resizes planar `chw` in [0, 1] to fit `out_h × out_w` without distortion (bilinear, clamped to
/// [0, 1]) and centres it on a zero (black) canvas, the openpi `resize_with_pad`.
pub fn resize_with_pad(
    chw: &[f32],
    channels: usize,
    height: usize,
    width: usize,
    out_h: usize,
    out_w: usize,
) -> Vec<f32> {
    let (rh, rw, top, left) = resize_with_pad_geometry(height, width, out_h, out_w);
    let resized = resize_bilinear(chw, channels, height, width, rh, rw);
    let mut out = vec![0f32; channels * out_h * out_w];
    for c in 0..channels {
        for y in 0..rh.min(out_h) {
            let src = &resized[(c * rh + y) * rw..(c * rh + y) * rw + rw.min(out_w)];
            let start = (c * out_h + top + y) * out_w + left;
            for (o, &v) in out[start..start + src.len()].iter_mut().zip(src) {
                *o = v.clamp(0.0, 1.0);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_sizes_are_returned_unchanged() {
        let img: Vec<u8> = (0..4 * 5 * 3).map(|i| (i * 7 % 256) as u8).collect();
        assert_eq!(resize_bicubic_pil(&img, 4, 5, 4, 5), img);
    }

    #[test]
    fn constant_images_stay_constant() {
        let img = vec![77u8; 9 * 13 * 3];
        assert!(resize_bicubic_pil(&img, 9, 13, 5, 20).iter().all(|&v| v == 77));
        // 77/255 * 255.5 truncates back to 77.
        assert!(center_crop_tf(&img, 9, 13, 0.9, 6).iter().all(|&v| v == 77));
    }

    #[test]
    fn float_pixels_round_to_bytes() {
        let img = Image::f32(1, 1, vec![0.0, 0.5, 1.0]).unwrap();
        assert_eq!(rgb8(&img), vec![0, 128, 255]);
    }

    #[test]
    fn geometry_matches_the_reference_examples() {
        assert_eq!(resize_with_pad_geometry(480, 640, 224, 224), (168, 224, 28, 0));
        assert_eq!(resize_with_pad_geometry(240, 320, 224, 224), (168, 224, 28, 0));
        assert_eq!(resize_with_pad_geometry(256, 256, 224, 224), (224, 224, 0, 0));
    }

    #[test]
    fn same_size_is_identity_and_upsampling_interpolates() {
        let img: Vec<f32> = (0..6).map(|v| v as f32 / 10.0).collect();
        assert_eq!(resize_bilinear(&img, 1, 2, 3, 2, 3), img);
        // 1×2 → 1×4: src = 0.5*(i+0.5)-0.5 = [-0.25→0, 0.25, 0.75, 1.25→clamped tap].
        let up = resize_bilinear(&[0.0, 1.0], 1, 1, 2, 1, 4);
        assert_eq!(up, vec![0.0, 0.25, 0.75, 1.0]);
    }
}
