//! The CPU GEMM behind every BF16 [`Linear`](super::linear::Linear): `y = x · Wᵀ (+ b)` with the
//! weight packed once at load time and the kernel chosen at run time from `cpuid`.
//!
//! candle 0.11 has no BF16 GEMM on the CPU: it widens both whole operands to F32 on every call
//! (for a 7B decoder that is the whole model, per generated token) and rounds the product back.
//! Here the packed weight stays BF16 (no F32 copy): panels of [`NR`] output columns, each a run of
//! K/2 blocks of `NR × 2` values, the two consecutive K values of one column side by side. That
//! is the operand layout of `vdpbf16ps` (one 512-bit register holds 16 columns × one K pair), and
//! it widens to F32 in registers with one shift and one mask, so both kernels read the same bytes:
//! - [`GemmPath::Avx512Bf16`]: BF16 × BF16 products accumulated in F32 (`vdpbf16ps`);
//! - [`GemmPath::Avx512`]: the weight widened per register tile, the activations once per cache
//!   block, F32 FMAs (AVX-512F hosts without BF16 arithmetic);
//! - [`GemmPath::Mkl`]: oneMKL's `cblas_gemm_bf16bf16f32` on the row-major weight, opened at run
//!   time (`mkl.rs`); chosen on AMX hosts when the library is there (`tests/install_mkl.sh`);
//! - [`GemmPath::Portable`]: candle's own matmul (any other CPU, and every non-BF16 weight).
//!
//! Sums stay F32 through K and are rounded to BF16 once; the bias is then added in BF16 (a second
//! rounding), which is what the references' BF16 `nn.Linear` computes: fusing it before the one
//! rounding moved OpenVLA's tiny BF16 fixture further from its reference (14 of 21 action tokens
//! agreed instead of 18). Blocking: each thread owns a range of column panels; over it, row blocks of
//! [`MC`] rows, groups of [`PG`] panels and K blocks of [`KC`] values keep the activation block
//! and the group's partial sums in L2 and the panel slice in L1; the register tile is [`MR`]
//! rows × [`NR`] columns (16 accumulators). Measured on the CPUs here in `docs/benchmarks.md`
//! (`cargo run --release -p a4a-models --example gemm_bench`).
//!
//! `A4A_GEMM=auto|mkl|avx512bf16|avx512|portable` overrides the choice (a path the CPU cannot run is
//! refused with a warning and `auto` is used).

use std::sync::{Arc, OnceLock};

mod mkl;
#[cfg(target_arch = "x86_64")]
mod x86;

/// Output columns per packed panel (two 512-bit registers of F32).
pub const NR: usize = 32;
/// Rows per register tile.
pub const MR: usize = 8;
/// Rows per cache block.
const MC: usize = 128;
/// K values per cache block (even).
const KC: usize = 512;
/// Column panels per group: the F32 partial sums of a row block over a group (MC × PG × NR,
/// 256 KB) stay in L2 between its K blocks, as do the activation block and the panels' slices.
const PG: usize = 16;

/// The kernel BF16 linear layers run on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GemmPath {
    /// oneMKL's BF16 GEMM (AMX tiles on Sapphire Rapids and later), loaded at run time.
    Mkl,
    /// `vdpbf16ps`: AVX-512 with the BF16 extension (Zen 4 and later, Cooper Lake, Sapphire
    /// Rapids and later).
    Avx512Bf16,
    /// AVX-512F: BF16 weights widened to F32 per register tile (Skylake-SP, Ice Lake).
    Avx512,
    /// candle's matmul: both operands widened whole to F32 on every call.
    Portable,
}

impl GemmPath {
    /// The name `A4A_GEMM` takes and the logs print.
    pub fn name(self) -> &'static str {
        match self {
            GemmPath::Mkl => "mkl",
            GemmPath::Avx512Bf16 => "avx512bf16",
            GemmPath::Avx512 => "avx512",
            GemmPath::Portable => "portable",
        }
    }

    /// Whether this CPU can run the path.
    pub fn supported(self) -> bool {
        match self {
            GemmPath::Portable => true,
            GemmPath::Mkl => mkl::get().is_some(),
            #[cfg(target_arch = "x86_64")]
            GemmPath::Avx512Bf16 => {
                std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512bf16")
            }
            #[cfg(target_arch = "x86_64")]
            GemmPath::Avx512 => std::is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The fastest path this CPU can run: MKL where AMX is there to run it, else the packed
    /// kernels, else candle's.
    pub fn detect() -> GemmPath {
        if amx_bf16() && GemmPath::Mkl.supported() {
            return GemmPath::Mkl;
        }
        [GemmPath::Avx512Bf16, GemmPath::Avx512].into_iter().find(|p| p.supported()).unwrap_or(GemmPath::Portable)
    }

    /// Every path this host can run (MKL where the library opens, whatever the CPU).
    pub fn available() -> Vec<GemmPath> {
        [GemmPath::Mkl, GemmPath::Avx512Bf16, GemmPath::Avx512, GemmPath::Portable]
            .into_iter()
            .filter(|p| p.supported())
            .collect()
    }
}

/// The path of this process: `A4A_GEMM` if set and runnable, else [`GemmPath::detect`]. Read
/// once.
pub fn path() -> GemmPath {
    static PATH: OnceLock<GemmPath> = OnceLock::new();
    *PATH.get_or_init(|| {
        let detected = GemmPath::detect();
        let Ok(asked) = std::env::var("A4A_GEMM") else { return detected };
        let chosen = match asked.trim().to_ascii_lowercase().as_str() {
            "" | "auto" => return detected,
            "mkl" => GemmPath::Mkl,
            "avx512bf16" => GemmPath::Avx512Bf16,
            "avx512" => GemmPath::Avx512,
            "portable" => GemmPath::Portable,
            other => {
                tracing::warn!(
                    A4A_GEMM = other,
                    "unknown GEMM path (auto, mkl, avx512bf16, avx512, portable); using auto"
                );
                return detected;
            }
        };
        if chosen.supported() {
            chosen
        } else {
            tracing::warn!(A4A_GEMM = chosen.name(), "this CPU cannot run the GEMM path asked for; using auto");
            detected
        }
    })
}

/// The CPU model, the features that decide the path, and the path taken, in one line for the
/// startup log and every benchmark (hosts of one machine kind differ).
pub fn describe() -> String {
    let lib = match mkl::get() {
        Some(m) if path() == GemmPath::Mkl => format!(" ({})", m.path),
        _ => String::new(),
    };
    format!("cpu: {}; features: {}; gemm: {}{lib}", cpu_model(), cpu_features(), path().name())
}

/// Whether the CPU has AMX BF16 tiles, from the kernel's flags (the OS must grant the tile
/// state, which it only advertises when it does).
fn amx_bf16() -> bool {
    static AMX: OnceLock<bool> = OnceLock::new();
    *AMX.get_or_init(|| {
        std::fs::read_to_string("/proc/cpuinfo")
            .map(|s| s.lines().any(|l| l.starts_with("flags") && l.split_whitespace().any(|f| f == "amx_bf16")))
            .unwrap_or(false)
    })
}

/// The packed path that products of two BF16 activations (attention's `Q·Kᵀ` and `P·V`, whose
/// right operand is packed per call) run on, or `None` where they stay candle's: the process
/// path, except that MKL hosts use the packed AVX-512 kernels (MKL reads the row-major operand
/// and would gain nothing at attention's sizes).
pub fn activation_path() -> Option<GemmPath> {
    match path() {
        GemmPath::Portable => None,
        GemmPath::Mkl if GemmPath::Avx512Bf16.supported() => Some(GemmPath::Avx512Bf16),
        GemmPath::Mkl => GemmPath::Avx512.supported().then_some(GemmPath::Avx512),
        p => Some(p),
    }
}

/// The CPU's brand string (`cpuid` leaves 0x8000_0002..4), or the architecture's name.
pub fn cpu_model() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::__cpuid;
        #[allow(unused_unsafe)]
        let max = unsafe { __cpuid(0x8000_0000) }.eax;
        if max >= 0x8000_0004 {
            let mut bytes = Vec::with_capacity(48);
            for leaf in 0x8000_0002u32..=0x8000_0004 {
                #[allow(unused_unsafe)]
                let r = unsafe { __cpuid(leaf) };
                for v in [r.eax, r.ebx, r.ecx, r.edx] {
                    bytes.extend_from_slice(&v.to_le_bytes());
                }
            }
            let s = String::from_utf8_lossy(&bytes).trim_matches(char::from(0)).trim().to_string();
            if !s.is_empty() {
                return s;
            }
        }
    }
    std::env::consts::ARCH.to_string()
}

/// The SIMD features that decide the GEMM path, present or absent.
pub fn cpu_features() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        let mut out = Vec::new();
        macro_rules! feature {
            ($f:tt) => {
                out.push(if std::is_x86_feature_detected!($f) { $f.to_string() } else { format!("no-{}", $f) });
            };
        }
        feature!("avx2");
        feature!("fma");
        feature!("avx512f");
        feature!("avx512bf16");
        out.push(if amx_bf16() { "amx-bf16".into() } else { "no-amx-bf16".into() });
        out.push(if mkl::get().is_some() { "mkl".into() } else { "no-mkl".into() });
        out.join(" ")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        String::from("(not x86-64)")
    }
}

/// A `(n, k)` BF16 weight (`nn.Linear` layout) packed for [`PackedBf16::matmul`], with its bias
/// in F32.
pub struct PackedBf16 {
    n: usize,
    k: usize,
    /// K rounded up to even.
    kp2: usize,
    data: Vec<u16>,
    bias: Option<Vec<f32>>,
    /// `data` is the weight as given (`(n, k)` row-major, for MKL), not panels.
    row_major: bool,
}

impl std::fmt::Debug for PackedBf16 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PackedBf16({}×{}, bias: {})", self.n, self.k, self.bias.is_some())
    }
}

impl PackedBf16 {
    /// Packs the row-major `(n, k)` BF16 bits of `w`; `bias` (n values, BF16-exact) is added to
    /// each rounded output and rounded again. Panels are packed in parallel (a 3B model packs in a
    /// few seconds).
    pub fn pack(w: &[u16], n: usize, k: usize, bias: Option<Vec<f32>>) -> Arc<PackedBf16> {
        assert_eq!(w.len(), n * k, "a weight of {n}×{k} needs {} values", n * k);
        Arc::new(PackedBf16::pack_with(n, k, bias, |p, panel| {
            for j in 0..NR.min(n - p * NR) {
                let row = &w[(p * NR + j) * k..(p * NR + j + 1) * k];
                for (kk, &v) in row.iter().enumerate() {
                    panel[(kk / 2) * 2 * NR + j * 2 + (kk & 1)] = v;
                }
            }
        }))
    }

    /// Packs the row-major `(k, n)` BF16 bits of `w` (the transposed layout: `V` of attention,
    /// whose product `P · V` is `P · (Vᵀ)ᵀ`).
    pub fn pack_kn(w: &[u16], k: usize, n: usize) -> PackedBf16 {
        assert_eq!(w.len(), n * k, "a {k}×{n} operand needs {} values", n * k);
        PackedBf16::pack_with(n, k, None, |p, panel| {
            let cols = NR.min(n - p * NR);
            for (kk, row) in w.chunks_exact(n).enumerate() {
                let block = &mut panel[(kk / 2) * 2 * NR + (kk & 1)..];
                for (j, &v) in row[p * NR..p * NR + cols].iter().enumerate() {
                    block[j * 2] = v;
                }
            }
        })
    }

    /// The panels filled by `pack_panel(p, panel)` (zeros where it writes nothing), in parallel
    /// for large weights.
    fn pack_with(n: usize, k: usize, bias: Option<Vec<f32>>, pack_panel: impl Fn(usize, &mut [u16]) + Sync) -> Self {
        if let Some(b) = &bias {
            assert_eq!(b.len(), n, "a bias of {n} outputs");
        }
        let kp2 = k.next_multiple_of(2);
        let panels = n.div_ceil(NR);
        let mut data = vec![0u16; panels * kp2 * NR];
        if panels > 0 && kp2 > 0 {
            // Small operands (attention's, packed per call) are not worth a thread.
            let threads = if n * k < 1 << 18 { 1 } else { candle_core::utils::get_num_threads().clamp(1, panels) };
            let per = panels.div_ceil(threads);
            if threads == 1 {
                for (p, panel) in data.chunks_mut(kp2 * NR).enumerate() {
                    pack_panel(p, panel);
                }
            } else {
                std::thread::scope(|s| {
                    for (c, chunk) in data.chunks_mut(per * kp2 * NR).enumerate() {
                        let pack_panel = &pack_panel;
                        s.spawn(move || {
                            for (i, panel) in chunk.chunks_mut(kp2 * NR).enumerate() {
                                pack_panel(c * per + i, panel);
                            }
                        });
                    }
                });
            }
        }
        PackedBf16 { n, k, kp2, data, bias, row_major: false }
    }

    /// The weight as `path` reads it: panels for the packed kernels, the row-major weight itself
    /// for MKL (which packs for itself).
    pub fn for_path(path: GemmPath, w: &[u16], n: usize, k: usize, bias: Option<Vec<f32>>) -> Arc<PackedBf16> {
        if path != GemmPath::Mkl {
            return PackedBf16::pack(w, n, k, bias);
        }
        assert_eq!(w.len(), n * k, "a weight of {n}×{k} needs {} values", n * k);
        if let Some(b) = &bias {
            assert_eq!(b.len(), n, "a bias of {n} outputs");
        }
        Arc::new(PackedBf16 { n, k, kp2: k, data: w.to_vec(), bias, row_major: true })
    }

    /// The weights of `parts` stacked along the outputs (`[W₁; W₂; …]`, one product for q/k/v or
    /// gate/up), or `None` unless they share K and every part but the last fills whole panels
    /// (then the stacked weight's panels are the parts' panels one after the other, and nothing
    /// is re-packed). Biases are all there or all absent.
    pub fn concat(parts: &[&PackedBf16]) -> Option<PackedBf16> {
        let (first, init) = (parts.first()?, &parts[..parts.len() - 1]);
        let whole = init.iter().all(|p| p.n.is_multiple_of(NR));
        if !whole || parts.iter().any(|p| p.k != first.k || p.row_major || p.bias.is_some() != first.bias.is_some()) {
            return None;
        }
        let mut data = Vec::with_capacity(parts.iter().map(|p| p.data.len()).sum());
        for p in parts {
            data.extend_from_slice(&p.data);
        }
        let bias = first.bias.as_ref().map(|_| parts.iter().flat_map(|p| p.bias.iter().flatten().copied()).collect());
        let n = parts.iter().map(|p| p.n).sum();
        Some(PackedBf16 { n, k: first.k, kp2: first.kp2, data, bias, row_major: false })
    }

    /// Output features.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Input features.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Bytes held (the packed weight, padded to whole panels, and the bias).
    pub fn bytes(&self) -> usize {
        self.data.len() * 2 + self.bias.as_ref().map_or(0, |b| b.len() * 4)
    }

    /// The row-major `(n, k)` BF16 bits back.
    pub fn unpack(&self) -> Vec<u16> {
        if self.row_major {
            return self.data.clone();
        }
        let (n, k, kp2) = (self.n, self.k, self.kp2);
        let mut w = vec![0u16; n * k];
        for r in 0..n {
            let panel = &self.data[(r / NR) * kp2 * NR..];
            let j = r % NR;
            for kk in 0..k {
                w[r * k + kk] = panel[(kk / 2) * 2 * NR + j * 2 + (kk & 1)];
            }
        }
        w
    }

    /// The bias, if any.
    pub fn bias(&self) -> Option<&[f32]> {
        self.bias.as_deref()
    }

    /// `out (m, n) = a (m, k) · Wᵀ + b`, BF16 bits in and out, split over `threads` threads.
    ///
    /// # Panics
    /// When `path` is [`GemmPath::Portable`] or not supported by this CPU (callers check
    /// [`GemmPath::supported`]), or on a length mismatch.
    pub fn matmul(&self, path: GemmPath, a: &[u16], m: usize, out: &mut [u16], threads: usize) {
        assert!(path != GemmPath::Portable && path.supported(), "the {} GEMM cannot run here", path.name());
        assert_eq!(self.row_major, path == GemmPath::Mkl, "a weight packed for another path than {}", path.name());
        let (n, k) = (self.n, self.k);
        assert_eq!(a.len(), m * k, "an input of {m}×{k}");
        assert_eq!(out.len(), m * n, "an output of {m}×{n}");
        if m == 0 || n == 0 {
            return;
        }
        if path == GemmPath::Mkl {
            return self.matmul_mkl(a, m, out, threads);
        }
        let padded = pad_odd_k(a, m, k);
        let (a, lda) = padded.as_deref().map_or((a, k), |p| (p, k + 1));
        self.split_panels(path, Lhs::Bf16(a), lda, m, Dst::Bf16(OutPtr(out.as_mut_ptr())), threads);
    }

    /// `out (m, n) = a (m, k) · Wᵀ + b` in F32: F32 activations against the weight widened to F32
    /// in registers, F32 FMAs, nothing rounded. For layers the references run in F32 whose
    /// weights are BF16 values (a BF16 checkpoint loaded into an F32 module): the same products
    /// as an F32 GEMM (up to summation order) from half the memory.
    ///
    /// # Panics
    /// When the CPU lacks AVX-512F (callers check [`GemmPath::Avx512`]`.supported()`), when the
    /// weight was packed for MKL, or on a length mismatch.
    pub fn matmul_f32(&self, a: &[f32], m: usize, out: &mut [f32], threads: usize) {
        assert!(GemmPath::Avx512.supported(), "the F32 × BF16 GEMM needs AVX-512F");
        assert!(!self.row_major, "a weight packed for MKL has no panels");
        let (n, k) = (self.n, self.k);
        assert_eq!(a.len(), m * k, "an input of {m}×{k}");
        assert_eq!(out.len(), m * n, "an output of {m}×{n}");
        if m == 0 || n == 0 {
            return;
        }
        let padded = pad_odd_k(a, m, k);
        let (a, lda) = padded.as_deref().map_or((a, k), |p| (p, k + 1));
        self.split_panels(GemmPath::Avx512, Lhs::F32(a), lda, m, Dst::F32(OutPtr(out.as_mut_ptr())), threads);
    }

    /// Splits the column panels over `threads` and runs each range.
    fn split_panels(&self, path: GemmPath, a: Lhs, lda: usize, m: usize, out: Dst, threads: usize) {
        let panels = self.n.div_ceil(NR);
        let threads = threads.clamp(1, panels);
        let per = panels.div_ceil(threads);
        let run = |t: usize| {
            let (p0, p1) = (t * per, ((t + 1) * per).min(panels));
            if p0 < p1 {
                // SAFETY: the thread writes only the columns of its own panels, the path is
                // supported (asserted by the callers), and `out` holds m × n values.
                unsafe { self.run_panels(path, a, lda, m, p0..p1, out) }
            }
        };
        on_threads(threads, run);
    }

    /// The MKL product: column ranges over `threads`, each an F32 GEMM then the rounding.
    fn matmul_mkl(&self, a: &[u16], m: usize, out: &mut [u16], threads: usize) {
        let Some(lib) = mkl::get() else { unreachable!("checked by matmul") };
        let (n, k) = (self.n, self.k);
        let threads = threads.clamp(1, n.div_ceil(NR));
        let per = n.div_ceil(threads).next_multiple_of(NR).min(n);
        let out = OutPtr(out.as_mut_ptr());
        let run = |t: usize| {
            let (c0, c1) = (t * per, ((t + 1) * per).min(n));
            if c0 >= c1 {
                return;
            }
            let width = c1 - c0;
            let mut sums = vec![0f32; m * width];
            lib.gemm(a, m, &self.data[c0 * k..c1 * k], width, k, &mut sums);
            for (r, row) in sums.chunks(width).enumerate() {
                // SAFETY: row r < m, columns c0..c1 < n are this thread's alone.
                let dst = unsafe { out.slice(r * n + c0, width) };
                round_into(dst, row, self.bias.as_ref().map(|b| &b[c0..c1]));
            }
        };
        on_threads(threads, run);
    }

    /// Columns of panels `panels` of the product, every row.
    ///
    /// # Safety
    /// `out` points at `m × n` values of which no other thread writes these columns; `path` is
    /// supported by the CPU and is not [`GemmPath::Portable`]; `a` holds `m` rows `lda` apart of
    /// `kp2` readable values.
    unsafe fn run_panels(
        &self,
        path: GemmPath,
        a: Lhs,
        lda: usize,
        m: usize,
        panels: std::ops::Range<usize>,
        out: Dst,
    ) {
        let (n, kp2) = (self.n, self.kp2);
        let kblocks = kp2.div_ceil(KC);
        // F32 partial sums of a row block and a panel group between K blocks, tile by tile (a
        // tile's rows side by side: rows a panel apart would each be another page).
        let block_rows = MC.min(m);
        let mut partial = if kblocks > 1 { vec![0f32; block_rows * PG.min(panels.len()) * NR] } else { Vec::new() };
        // BF16 activations for the F32 kernel, widened once per cache block.
        let widen_a = matches!(a, Lhs::Bf16(_)) && path == GemmPath::Avx512;
        let mut widened = if widen_a { vec![0f32; block_rows * KC] } else { Vec::new() };
        let mut tile = [[0f32; NR]; MR];
        let groups = panels.clone().step_by(PG).map(|g| g..(g + PG).min(panels.end));
        for (r0, group) in (0..m).step_by(MC).flat_map(|r0| groups.clone().map(move |g| (r0, g))) {
            let (rows, p0) = (MC.min(m - r0), group.start);
            for kb in 0..kblocks {
                let k0 = kb * KC;
                let kc = KC.min(kp2 - k0);
                if let (true, Lhs::Bf16(a)) = (widen_a, a) {
                    for r in 0..rows {
                        let src = &a[(r0 + r) * lda + k0..(r0 + r) * lda + k0 + kc];
                        for (d, &s) in widened[r * kc..(r + 1) * kc].iter_mut().zip(src) {
                            *d = f32::from_bits((s as u32) << 16);
                        }
                    }
                }
                for p in group.clone() {
                    let panel = &self.data[p * kp2 * NR + k0 * NR..];
                    let cols = NR.min(n - p * NR);
                    for t0 in (0..rows).step_by(MR) {
                        let tr = MR.min(rows - t0);
                        for (i, row) in tile.iter_mut().enumerate().take(tr) {
                            if kb == 0 {
                                row.fill(0.0);
                            } else {
                                let off = ((p - p0) * block_rows + t0 + i) * NR;
                                row.copy_from_slice(&partial[off..off + NR]);
                            }
                        }
                        // SAFETY: rows t0..t0+tr of the block hold kc values from k0; the panel
                        // slice holds kc/2 pair blocks; the caller vouches for the path.
                        #[cfg(target_arch = "x86_64")]
                        unsafe {
                            match (path, a) {
                                (_, Lhs::F32(a)) => {
                                    let ap = a.as_ptr().add((r0 + t0) * lda + k0);
                                    x86::widen_tile(tr, ap, lda, panel.as_ptr(), kc / 2, &mut tile)
                                }
                                (GemmPath::Avx512Bf16, Lhs::Bf16(a)) => {
                                    let ap = a.as_ptr().add((r0 + t0) * lda + k0);
                                    x86::dot_tile(tr, ap, lda, panel.as_ptr(), kc / 2, &mut tile)
                                }
                                (GemmPath::Avx512, Lhs::Bf16(_)) => {
                                    let ap = widened.as_ptr().add(t0 * kc);
                                    x86::widen_tile(tr, ap, kc, panel.as_ptr(), kc / 2, &mut tile)
                                }
                                (GemmPath::Portable | GemmPath::Mkl, _) => unreachable!("checked by matmul"),
                            }
                        }
                        #[cfg(not(target_arch = "x86_64"))]
                        unreachable!("no packed GEMM path off x86-64");
                        if kb + 1 == kblocks {
                            for (i, row) in tile.iter().enumerate().take(tr) {
                                let offset = (r0 + t0 + i) * n + p * NR;
                                let bias = self.bias.as_ref().map(|b| &b[p * NR..p * NR + cols]);
                                // SAFETY: row r0+t0+i < m, columns p·NR..p·NR+cols < n are this
                                // thread's.
                                match out {
                                    Dst::Bf16(out) => {
                                        round_into(unsafe { out.slice(offset, cols) }, &row[..cols], bias)
                                    }
                                    Dst::F32(out) => add_into(unsafe { out.slice(offset, cols) }, &row[..cols], bias),
                                }
                            }
                        } else {
                            for (i, row) in tile.iter().enumerate().take(tr) {
                                let off = ((p - p0) * block_rows + t0 + i) * NR;
                                partial[off..off + NR].copy_from_slice(row);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// The `m` rows of `a` (`k` values each) with a zero after each when `k` is odd (the kernels
/// read K in pairs), or `None` when `k` is even and `a` serves as it is.
fn pad_odd_k<T: Copy + Default>(a: &[T], m: usize, k: usize) -> Option<Vec<T>> {
    if k.is_multiple_of(2) {
        return None;
    }
    let mut p = vec![T::default(); m * (k + 1)];
    for (dst, src) in p.chunks_exact_mut(k + 1).zip(a.chunks_exact(k)) {
        dst[..k].copy_from_slice(src);
    }
    Some(p)
}

/// Runs `run(0..threads)`, `run(0)` on the calling thread and the rest on rayon's pool (the one
/// candle's own kernels use): no thread start per product, which the many small products of a
/// denoising step would feel.
fn on_threads(threads: usize, run: impl Fn(usize) + Sync) {
    if threads <= 1 {
        return run(0);
    }
    rayon::scope(|s| {
        for t in 1..threads {
            let run = &run;
            s.spawn(move |_| run(t));
        }
        run(0);
    });
}

/// F32 sums to BF16 bits, round to nearest even (NaN stays NaN), then the bias added in BF16
/// (a second rounding), as the references' BF16 `nn.Linear` does.
fn round_into(dst: &mut [u16], src: &[f32], bias: Option<&[f32]>) {
    match bias {
        None => {
            for (d, &v) in dst.iter_mut().zip(src) {
                *d = half::bf16::from_f32(v).to_bits();
            }
        }
        Some(bias) => {
            for ((d, &v), &b) in dst.iter_mut().zip(src).zip(bias) {
                *d = half::bf16::from_f32(half::bf16::from_f32(v).to_f32() + b).to_bits();
            }
        }
    }
}

/// F32 sums plus the F32 bias (the F32 `nn.Linear`).
fn add_into(dst: &mut [f32], src: &[f32], bias: Option<&[f32]>) {
    match bias {
        None => dst.copy_from_slice(src),
        Some(bias) => {
            for ((d, &v), &b) in dst.iter_mut().zip(src).zip(bias) {
                *d = v + b;
            }
        }
    }
}

/// The activations of one product: BF16 bits or F32.
#[derive(Clone, Copy)]
enum Lhs<'a> {
    Bf16(&'a [u16]),
    F32(&'a [f32]),
}

/// The output of one product: BF16 bits (rounded once, then the bias) or F32.
#[derive(Clone, Copy)]
enum Dst {
    Bf16(OutPtr<u16>),
    F32(OutPtr<f32>),
}

struct OutPtr<T>(*mut T);

impl<T> Clone for OutPtr<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for OutPtr<T> {}

impl<T> OutPtr<T> {
    /// `len` values from `offset`.
    ///
    /// # Safety
    /// They lie inside the output and no other thread touches them meanwhile.
    #[allow(clippy::mut_from_ref)]
    unsafe fn slice(&self, offset: usize, len: usize) -> &mut [T] {
        // SAFETY: forwarded from the caller.
        unsafe { std::slice::from_raw_parts_mut(self.0.add(offset), len) }
    }
}
// SAFETY: the threads of one product write disjoint columns (see `PackedBf16::matmul`).
unsafe impl<T> Send for OutPtr<T> {}
unsafe impl<T> Sync for OutPtr<T> {}

#[cfg(test)]
mod tests {
    use super::*;

    fn bf16_values(n: usize, seed: u64) -> Vec<u16> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let f = ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5;
                half::bf16::from_f32(f).to_bits()
            })
            .collect()
    }

    fn widen(v: &[u16]) -> Vec<f64> {
        v.iter().map(|&b| f32::from_bits((b as u32) << 16) as f64).collect()
    }

    #[test]
    fn pack_round_trips_and_every_path_matches_f64_within_one_rounding() {
        // Shapes cross every edge: odd K, K across several K blocks, rows across tiles and row
        // blocks, columns across partial panels, one and two threads.
        for &(m, n, k) in &[(1, 1, 1), (3, 33, 7), (9, 70, 1030), (17, 64, 2), (130, 40, 600), (2, 5, 1025)] {
            let (a, w) = (bf16_values(m * k, 1), bf16_values(n * k, 2));
            let bias: Vec<f32> = (0..n).map(|i| i as f32 * 0.01 - 0.1).collect();
            let (af, wf) = (widen(&a), widen(&w));
            for path in GemmPath::available().into_iter().filter(|&p| p != GemmPath::Portable) {
                let packed = PackedBf16::for_path(path, &w, n, k, Some(bias.clone()));
                assert_eq!(packed.unpack(), w);
                for threads in [1, 2] {
                    let mut out = vec![0u16; m * n];
                    packed.matmul(path, &a, m, &mut out, threads);
                    for i in 0..m {
                        for j in 0..n {
                            let want: f64 =
                                (0..k).map(|kk| af[i * k + kk] * wf[j * k + kk]).sum::<f64>() + bias[j] as f64;
                            let got = f32::from_bits((out[i * n + j] as u32) << 16) as f64;
                            // Two BF16 roundings (2⁻⁸ relative each) plus F32 summation.
                            let tol = (want.abs() + bias[j].abs() as f64) * 2f64.powi(-7) + 1e-5 * (k as f64).sqrt();
                            assert!(
                                (got - want).abs() <= tol,
                                "{} {m}×{n}×{k} threads {threads} at ({i},{j}): {got} vs {want}",
                                path.name()
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn f32_activations_against_a_packed_weight_match_f64_to_f32_summation() {
        if !GemmPath::Avx512.supported() {
            return;
        }
        for &(m, n, k) in &[(1, 1, 1), (3, 33, 7), (9, 70, 1030), (17, 64, 2), (130, 40, 600), (2, 5, 1025)] {
            let w = bf16_values(n * k, 2);
            let a: Vec<f32> =
                widen(&bf16_values(m * k, 1)).iter().enumerate().map(|(i, &v)| v as f32 + i as f32 * 1e-6).collect();
            let bias: Vec<f32> = (0..n).map(|i| i as f32 * 0.0137 - 0.1).collect();
            let wf = widen(&w);
            let packed = PackedBf16::pack(&w, n, k, Some(bias.clone()));
            for threads in [1, 2] {
                let mut out = vec![f32::NAN; m * n];
                packed.matmul_f32(&a, m, &mut out, threads);
                for i in 0..m {
                    for j in 0..n {
                        let terms = (0..k).map(|kk| a[i * k + kk] as f64 * wf[j * k + kk]);
                        let want = terms.clone().sum::<f64>() + bias[j] as f64;
                        let magnitude = terms.map(f64::abs).sum::<f64>() + bias[j].abs() as f64;
                        let got = out[i * n + j] as f64;
                        // F32 accumulation: a few ulps of the sum of magnitudes, nothing rounded
                        // to BF16.
                        let tol = magnitude * 2f64.powi(-20) + 1e-30;
                        assert!(
                            (got - want).abs() <= tol,
                            "{m}×{n}×{k} threads {threads} at ({i},{j}): {got} vs {want}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn a_library_named_by_a4a_mkl_lib_is_opened() {
        // tests/install_mkl.sh runs the suite with A4A_MKL_LIB set: a library that fails to open
        // must fail here, not silently leave its path untested.
        if std::env::var_os("A4A_MKL_LIB").is_some() {
            assert!(GemmPath::Mkl.supported(), "A4A_MKL_LIB is set but does not open");
            assert!(GemmPath::available().contains(&GemmPath::Mkl));
        }
    }

    #[test]
    fn a_path_the_cpu_cannot_run_is_never_chosen() {
        assert!(path().supported());
        assert!(GemmPath::detect().supported());
        assert_eq!(GemmPath::available().last(), Some(&GemmPath::Portable));
        assert!(describe().contains(path().name()));
    }
}
