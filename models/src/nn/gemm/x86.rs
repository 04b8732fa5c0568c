//! The register tiles of the packed BF16 GEMM (see the parent module for the layout).

use super::{MR, NR};
use std::arch::x86_64::*;

/// Calls `kernel::<R>(args)` with the row count `rows` (1..=MR) as a constant, so that each tile
/// height gets its accumulators in registers.
macro_rules! by_rows {
    ($rows:expr, $kernel:ident, $($arg:expr),*) => {
        match $rows {
            8 => $kernel::<8>($($arg),*),
            7 => $kernel::<7>($($arg),*),
            6 => $kernel::<6>($($arg),*),
            5 => $kernel::<5>($($arg),*),
            4 => $kernel::<4>($($arg),*),
            3 => $kernel::<3>($($arg),*),
            2 => $kernel::<2>($($arg),*),
            _ => $kernel::<1>($($arg),*),
        }
    };
}

/// `tile[i][..] += Σ_p a[i][2p..2p+2] · panel[p]` for the first `rows ≤ MR` rows, BF16 products
/// accumulated in F32.
///
/// # Safety
/// The CPU has AVX-512F and AVX-512 BF16; `a` holds `rows` rows `lda` apart of `2·pairs` values;
/// `panel` holds `pairs` blocks of `2·NR` values.
pub(super) unsafe fn dot_tile(
    rows: usize,
    a: *const u16,
    lda: usize,
    panel: *const u16,
    pairs: usize,
    tile: &mut [[f32; NR]; MR],
) {
    // SAFETY: forwarded from the caller.
    unsafe { by_rows!(rows, dot, a, lda, panel, pairs, tile) }
}

#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn dot<const R: usize>(a: *const u16, lda: usize, panel: *const u16, pairs: usize, tile: &mut [[f32; NR]; MR]) {
    let mut acc = [[_mm512_setzero_ps(); 2]; R];
    for (acc, row) in acc.iter_mut().zip(tile.iter()) {
        // SAFETY: a row of the tile holds NR = 32 values.
        unsafe {
            acc[0] = _mm512_loadu_ps(row.as_ptr());
            acc[1] = _mm512_loadu_ps(row.as_ptr().add(16));
        }
    }
    for p in 0..pairs {
        // SAFETY: pair block p of the panel holds 2·NR values; row i of `a` holds 2·pairs values.
        unsafe {
            let b = panel.add(p * 2 * NR);
            let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.cast()));
            let b1: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.add(NR).cast()));
            for (i, acc) in acc.iter_mut().enumerate() {
                let pair = a.add(i * lda + 2 * p).cast::<i32>().read_unaligned();
                let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair));
                acc[0] = _mm512_dpbf16_ps(acc[0], av, b0);
                acc[1] = _mm512_dpbf16_ps(acc[1], av, b1);
            }
        }
    }
    for (acc, row) in acc.iter().zip(tile.iter_mut()) {
        // SAFETY: as above.
        unsafe {
            _mm512_storeu_ps(row.as_mut_ptr(), acc[0]);
            _mm512_storeu_ps(row.as_mut_ptr().add(16), acc[1]);
        }
    }
}

/// As [`dot_tile`] with `a` already widened to F32 and the panel widened in registers.
///
/// # Safety
/// The CPU has AVX-512F; `a` holds `rows` rows `lda` apart of `2·pairs` values; `panel` holds
/// `pairs` blocks of `2·NR` values.
pub(super) unsafe fn widen_tile(
    rows: usize,
    a: *const f32,
    lda: usize,
    panel: *const u16,
    pairs: usize,
    tile: &mut [[f32; NR]; MR],
) {
    // SAFETY: forwarded from the caller.
    unsafe { by_rows!(rows, widen, a, lda, panel, pairs, tile) }
}

#[target_feature(enable = "avx512f")]
unsafe fn widen<const R: usize>(
    a: *const f32,
    lda: usize,
    panel: *const u16,
    pairs: usize,
    tile: &mut [[f32; NR]; MR],
) {
    let mut acc = [[_mm512_setzero_ps(); 2]; R];
    for (acc, row) in acc.iter_mut().zip(tile.iter()) {
        // SAFETY: a row of the tile holds NR = 32 values.
        unsafe {
            acc[0] = _mm512_loadu_ps(row.as_ptr());
            acc[1] = _mm512_loadu_ps(row.as_ptr().add(16));
        }
    }
    // A 32-bit lane holds one column's (even, odd) K pair: the even value widens by a shift, the
    // odd one by masking off the even one.
    let high = _mm512_set1_epi32(0xffff_0000u32 as i32);
    for p in 0..pairs {
        // SAFETY: as in `dot`.
        unsafe {
            let b = panel.add(p * 2 * NR);
            let v0 = _mm512_loadu_si512(b.cast());
            let v1 = _mm512_loadu_si512(b.add(NR).cast());
            let b0e = _mm512_castsi512_ps(_mm512_slli_epi32::<16>(v0));
            let b0o = _mm512_castsi512_ps(_mm512_and_si512(v0, high));
            let b1e = _mm512_castsi512_ps(_mm512_slli_epi32::<16>(v1));
            let b1o = _mm512_castsi512_ps(_mm512_and_si512(v1, high));
            for (i, acc) in acc.iter_mut().enumerate() {
                let ae = _mm512_set1_ps(*a.add(i * lda + 2 * p));
                let ao = _mm512_set1_ps(*a.add(i * lda + 2 * p + 1));
                acc[0] = _mm512_fmadd_ps(ae, b0e, acc[0]);
                acc[1] = _mm512_fmadd_ps(ae, b1e, acc[1]);
                acc[0] = _mm512_fmadd_ps(ao, b0o, acc[0]);
                acc[1] = _mm512_fmadd_ps(ao, b1o, acc[1]);
            }
        }
    }
    for (acc, row) in acc.iter().zip(tile.iter_mut()) {
        // SAFETY: as above.
        unsafe {
            _mm512_storeu_ps(row.as_mut_ptr(), acc[0]);
            _mm512_storeu_ps(row.as_mut_ptr().add(16), acc[1]);
        }
    }
}
