//! The BF16 linear layers of the real-size checkpoints, on every GEMM path this CPU can run,
//! one after the other in one run: candle's own BF16 matmul (`portable`: both operands widened
//! whole to F32 per call), the packed AVX-512F kernel (`avx512`: weights widened per register
//! tile) and the packed `vdpbf16ps` kernel (`avx512bf16`), and candle's F32 matmul on the same
//! values for the F32 GEMM's rate, and F32 activations against the packed weight (`f32×bf16`,
//! the layers a reference keeps in F32 on a BF16 checkpoint). Prints the CPU model, its features and the path the server
//! would take, then one line per shape: milliseconds (best of `ITERS`) and GFLOP/s per path.
//!
//!     cargo run --release -p a4a-models --example gemm_bench -- [ITERS]
//!
//! Shapes (M tokens × K inputs → N outputs): π0's PaliGemma prefix over two cameras and a prompt
//! (~560 tokens: q/o, gate/up, down), its action expert over a 50-step chunk, SigLIP-So400m over
//! one camera (256 patches), and one generated token of OpenVLA's Llama-2 7B.

// The server's allocator (server/src/main.rs), so that this times what is served.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::time::Instant;

use a4a_models::nn::gemm::{self, GemmPath, PackedBf16};
use candle_core::{DType, Device, Tensor};
use half::slice::{HalfBitsSliceExt, HalfFloatSliceExt};

const SHAPES: &[(&str, usize, usize, usize)] = &[
    ("pi0 prefix q_proj", 560, 2048, 2048),
    ("pi0 prefix gate_proj", 560, 2048, 16384),
    ("pi0 prefix down_proj", 560, 16384, 2048),
    ("pi0 expert gate_proj", 51, 1024, 4096),
    ("siglip fc1 (1 camera)", 256, 1152, 4304),
    ("openvla-7b token gate_proj", 1, 4096, 11008),
];

fn best_of(iters: usize, mut f: impl FnMut()) -> f64 {
    (0..iters)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() -> anyhow::Result<()> {
    let iters: usize = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(3).max(1);
    let threads = candle_core::utils::get_num_threads();
    println!("{}; threads: {threads}", gemm::describe());
    let paths = GemmPath::available();
    let dev = Device::Cpu;
    for &(name, m, k, n) in SHAPES {
        let x = Tensor::randn(0f32, 1.0, (m, k), &dev)?.to_dtype(DType::BF16)?;
        let w = Tensor::randn(0f32, 0.02, (n, k), &dev)?.to_dtype(DType::BF16)?;
        let gflop = 2.0 * (m * n * k) as f64 / 1e9;
        let mut line = format!("{name:<28} {m:>4}×{k:>5}→{n:>5}:");
        let (x32, w32) = (x.to_dtype(DType::F32)?, w.to_dtype(DType::F32)?);
        let f32_s = best_of(iters, || drop(x32.matmul(&w32.t().unwrap()).unwrap()));
        line += &format!(" f32 {:>7.1} ms {:>5.0} GF/s |", f32_s * 1e3, gflop / f32_s);
        let xv = x.to_vec2::<half::bf16>()?.concat();
        let wv = w.to_vec2::<half::bf16>()?.concat();
        if GemmPath::Avx512.supported() {
            // F32 activations against the packed BF16 weight (the layers a reference keeps F32 on
            // a BF16 checkpoint): the same products as the F32 column, from half the bytes.
            let packed = PackedBf16::pack(wv.reinterpret_cast(), n, k, None);
            let xf = x32.to_vec2::<f32>()?.concat();
            let mut out32 = vec![0f32; m * n];
            let s = best_of(iters, || packed.matmul_f32(&xf, m, &mut out32, threads));
            line += &format!(" f32×bf16 {:>7.1} ms {:>5.0} GF/s |", s * 1e3, gflop / s);
        }
        let mut out = vec![0u16; m * n];
        for &path in &paths {
            let s = match path {
                GemmPath::Portable => best_of(iters, || drop(x.matmul(&w.t().unwrap()).unwrap())),
                p => {
                    let packed = PackedBf16::for_path(p, wv.reinterpret_cast(), n, k, None);
                    best_of(iters, || packed.matmul(p, xv.reinterpret_cast(), m, &mut out, threads))
                }
            };
            line += &format!(" bf16 {} {:>7.1} ms {:>5.0} GF/s |", path.name(), s * 1e3, gflop / s);
        }
        println!("{line}");
        let _ = out.reinterpret_cast::<half::bf16>();
    }
    Ok(())
}
