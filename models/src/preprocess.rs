//! Image preprocessing shared by the families: layout changes and PyTorch-exact resizing.
//!
//! The bilinear resize reproduces `torch.nn.functional.interpolate(mode="bilinear",
//! align_corners=False, antialias=False)` on CPU float32 (source index `(dst + 0.5) * in/out - 0.5`
//! clamped at 0, upper neighbour clamped to the last pixel, F32 weights) to within one F32 ulp,
//! which is what the LeRobot / openpi `resize_with_pad` builds on.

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
