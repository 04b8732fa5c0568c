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
    let row = row.max(1);
    let rows = data.len() / row;
    let threads = candle_core::utils::get_num_threads().min(rows.max(1));
    if threads <= 1 {
        for (k, r) in data.chunks_mut(row).enumerate() {
            f(k, r);
        }
        return;
    }
    let per = rows.div_ceil(threads).max(1);
    std::thread::scope(|s| {
        for (c, chunk) in data.chunks_mut(per * row).enumerate() {
            let f = &f;
            s.spawn(move || {
                for (k, r) in chunk.chunks_mut(row).enumerate() {
                    f(c * per + k, r);
                }
            });
        }
    });
}
