//! oneMKL's BF16 GEMM (`cblas_gemm_bf16bf16f32`), loaded at run time: on AMX hosts it runs the
//! tile units, which no hand-written AVX-512 kernel reaches. Nothing links against it: the
//! library is opened on first use from `A4A_MKL_LIB`, then the prefix `tests/install_mkl.sh`
//! fills (`~/.cache/a4a/mkl/lib`), then the loader path, and a host without it keeps the other
//! paths. MKL runs sequential (its threading layer is set once): the product is split over
//! columns on rayon's pool, as the other kernels are.

use std::path::PathBuf;
use std::sync::OnceLock;

type GemmBf16 = unsafe extern "C" fn(
    layout: i32,
    transa: i32,
    transb: i32,
    m: i32,
    n: i32,
    k: i32,
    alpha: f32,
    a: *const u16,
    lda: i32,
    b: *const u16,
    ldb: i32,
    beta: f32,
    c: *mut f32,
    ldc: i32,
);
type SetThreadingLayer = unsafe extern "C" fn(layer: i32) -> i32;

const CBLAS_ROW_MAJOR: i32 = 101;
const CBLAS_NO_TRANS: i32 = 111;
const CBLAS_TRANS: i32 = 112;
const MKL_THREADING_SEQUENTIAL: i32 = 1;

/// The opened library and its GEMM.
pub(super) struct Mkl {
    gemm: GemmBf16,
    /// Where it was opened from, for the logs.
    pub(super) path: String,
    _lib: libloading::Library,
}

/// The library, opened once; `None` when no candidate opens.
pub(super) fn get() -> Option<&'static Mkl> {
    static MKL: OnceLock<Option<Mkl>> = OnceLock::new();
    MKL.get_or_init(|| {
        let mut candidates: Vec<PathBuf> = Vec::new();
        if let Some(p) = std::env::var_os("A4A_MKL_LIB") {
            candidates.push(p.into());
        }
        if let Some(home) = std::env::var_os("HOME") {
            candidates.push(PathBuf::from(home).join(".cache/a4a/mkl/lib/libmkl_rt.so.3"));
        }
        candidates.extend(["libmkl_rt.so.3", "libmkl_rt.so.2", "libmkl_rt.so"].map(PathBuf::from));
        candidates.into_iter().find_map(|p| open(&p))
    })
    .as_ref()
}

fn open(path: &std::path::Path) -> Option<Mkl> {
    // SAFETY: opening a shared library runs its initialisers; libmkl_rt's are MKL's own, and the
    // two symbols are read with the signatures of MKL's C API (mkl_cblas.h, mkl_service.h).
    unsafe {
        let lib = libloading::Library::new(path).ok()?;
        let gemm: GemmBf16 = *lib.get::<GemmBf16>(b"cblas_gemm_bf16bf16f32\0").ok()?;
        let layer: SetThreadingLayer = *lib.get::<SetThreadingLayer>(b"MKL_Set_Threading_Layer\0").ok()?;
        layer(MKL_THREADING_SEQUENTIAL);
        Some(Mkl { gemm, path: path.display().to_string(), _lib: lib })
    }
}

impl Mkl {
    /// `c (m, n) = a (m, k) · w[rows]ᵀ` in F32, `w` row-major `(n, k)` BF16 bits, `c` with row
    /// stride `n`.
    pub(super) fn gemm(&self, a: &[u16], m: usize, w: &[u16], n: usize, k: usize, c: &mut [f32]) {
        assert!(a.len() >= m * k && w.len() >= n * k && c.len() >= m * n, "mkl gemm: operand sizes");
        let (mi, ni, ki) = (to_i32(m), to_i32(n), to_i32(k));
        // SAFETY: the slices hold the extents just checked; MKL reads a and w and writes c only.
        unsafe {
            (self.gemm)(
                CBLAS_ROW_MAJOR,
                CBLAS_NO_TRANS,
                CBLAS_TRANS,
                mi,
                ni,
                ki,
                1.0,
                a.as_ptr(),
                ki,
                w.as_ptr(),
                ki,
                0.0,
                c.as_mut_ptr(),
                ni,
            )
        }
    }
}

fn to_i32(v: usize) -> i32 {
    i32::try_from(v).expect("a GEMM extent beyond i32 (MKL's LP64 interface)")
}
