//! A mapped checkpoint does not stay resident twice: once a tensor is copied out of the map, its
//! file pages leave the process's resident set (own test binary, so that no other test moves
//! the process's memory meanwhile).

use std::collections::HashMap;

use a4a_models::checkpoint::{Weights, memory_usage};
use candle_core::{DType, Device, Tensor};

/// 128 MiB of BF16, far above allocator and page-table noise.
const ELEMS: usize = 64 << 20;

#[test]
fn loaded_tensors_leave_no_file_pages_resident() -> anyhow::Result<()> {
    let dir = std::env::temp_dir().join(format!("a4a-ckpt-mem-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("model.safetensors");
    {
        let t = Tensor::arange(0u32, ELEMS as u32, &Device::Cpu)?.to_dtype(DType::BF16)?;
        candle_core::safetensors::save(&HashMap::from([("w".to_string(), t)]), &path)?;
    }
    let bytes = (ELEMS * 2) as f64;
    let (before, _) = memory_usage().expect("/proc/self/status");
    let weights = Weights::open(std::slice::from_ref(&path))?;
    let t = weights.load("w", DType::BF16, &Device::Cpu)?;
    let (after, _) = memory_usage().expect("/proc/self/status");
    assert_eq!(t.dtype(), DType::BF16, "stored BF16 requested as BF16 is not converted");
    let grown = after.saturating_sub(before) as f64;
    // The copy itself is `bytes`; the mapped file pages, had they stayed, would double it.
    assert!(
        grown < 1.25 * bytes,
        "resident memory grew {:.0} MiB for a {:.0} MiB tensor",
        grown / 1048576.0,
        bytes / 1048576.0
    );
    // The pages come back on demand: the weights are still readable.
    let again = weights.load("w", DType::F32, &Device::Cpu)?;
    assert_eq!(
        again.get(ELEMS - 1)?.to_scalar::<f32>()?,
        Tensor::new(&[(ELEMS - 1) as f32], &Device::Cpu)?
            .to_dtype(DType::BF16)?
            .to_dtype(DType::F32)?
            .get(0)?
            .to_scalar::<f32>()?
    );
    drop((t, again, weights));
    std::fs::remove_dir_all(&dir).ok();
    Ok(())
}
