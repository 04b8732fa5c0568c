//! Helpers of the hand-written CPU kernels (`CustomOp`s): the input as a contiguous F32 slice,
//! and a row split over candle's thread count.

use candle_core::{CpuStorage, Layout, Result};

/// The contiguous F32 values of a custom op's input, or an error naming the op.
pub(crate) fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("{op}: needs a contiguous f32 tensor"),
    }
}

/// Runs `f(row_index, row)` over the rows of `data` (the last one may be shorter) on candle's
/// thread count (`RAYON_NUM_THREADS` or the cores), so that an operator's per-model thread
/// budget holds for these kernels too; inline when that count, or the row count, is one.
pub(crate) fn par_rows(data: &mut [f32], row: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    par_chunks(data, row, f)
}

/// [`par_rows`] for any element type, on rayon's pool (the one candle's kernels and the packed
/// GEMM use: no thread start per call).
pub(crate) fn par_chunks<T: Send>(data: &mut [T], row: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    let row = row.max(1);
    let rows = data.len().div_ceil(row);
    let threads = candle_core::utils::get_num_threads().min(rows.max(1));
    if threads <= 1 {
        for (k, r) in data.chunks_mut(row).enumerate() {
            f(k, r);
        }
        return;
    }
    let per = rows.div_ceil(threads).max(1);
    rayon::scope(|s| {
        for (c, chunk) in data.chunks_mut(per * row).enumerate() {
            let f = &f;
            s.spawn(move |_| {
                for (k, r) in chunk.chunks_mut(row).enumerate() {
                    f(c * per + k, r);
                }
            });
        }
    });
}

/// BF16 bits to F32 (exact).
#[inline(always)]
pub(crate) fn widen(bits: u16) -> f32 {
    f32::from_bits((bits as u32) << 16)
}

/// F32 to BF16 bits, round to nearest even; NaN stays a (quiet) NaN: `half::bf16::from_f32`
/// without its branches, so that loops over it vectorise.
#[inline(always)]
pub(crate) fn round_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    let rounded = (b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16) as u16;
    if x.is_nan() { ((b >> 16) | 0x40) as u16 } else { rounded }
}
