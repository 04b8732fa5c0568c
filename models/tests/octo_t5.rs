//! The T5 encoder's padding mask: padded inputs give the unpadded outputs at the real positions
//! (the relative position bias depends only on distances), and dropping the mask changes them.
//! The padded positions themselves are checked against the reference in octo_parity.

use std::path::Path;

use a4a_models::LoadOptions;
use a4a_models::policies::octo;
use anyhow::Result;
use candle_core::{DType, Device, Tensor};

#[test]
fn padding_mask_reproduces_the_unpadded_sequence() -> Result<()> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/octo/octo_tiny");
    let policy = octo::load(&dir, &LoadOptions::default())?;
    let (ids, mask) = policy.tokenize("put the spoon on the plate")?;
    let n = mask.iter().filter(|&&m| m == 1).count();
    assert!(n > 2 && n < ids.len(), "want a padded instruction, got {n} tokens");
    let dev = Device::Cpu;
    let model = policy.model();
    let padded = model.encode_text(
        &Tensor::from_vec(ids.clone(), (1, ids.len()), &dev)?,
        &Tensor::from_vec(mask.clone(), (1, ids.len()), &dev)?,
    )?;
    let unpadded = model
        .encode_text(&Tensor::from_vec(ids[..n].to_vec(), (1, n), &dev)?, &Tensor::ones((1, n), DType::U8, &dev)?)?;
    let diff = (padded.narrow(1, 0, n)? - &unpadded)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
    assert!(diff < 1e-5, "masked padded vs unpadded differ by {diff}");
    let unmasked = model.encode_text(
        &Tensor::from_vec(ids.clone(), (1, ids.len()), &dev)?,
        &Tensor::ones((1, ids.len()), DType::U8, &dev)?,
    )?;
    let diff = (unmasked.narrow(1, 0, n)? - &unpadded)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
    assert!(diff > 1e-3, "without the mask the padding must leak into the real tokens ({diff})");
    Ok(())
}
