//! A T5 encoder whose attention width `num_heads × d_kv` (3 × 6) differs from `d_model` (16)
//! against transformers' `T5EncoderModel`: `fixtures/octo/t5_wide_heads.safetensors`, made by
//! `tests/parity/octo/make_t5_fixture.py`. The dimensions come from the weights alone.

use std::path::Path;

use a4a_models::nn::t5::T5Encoder;
use anyhow::{Context, Result};
use candle_core::{DType, Device};
use candle_nn::VarBuilder;

/// Last hidden state, float32 on both sides.
const TOL: f32 = 1e-5;

#[test]
fn attention_width_is_read_from_the_weights() -> Result<()> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/octo/t5_wide_heads.safetensors");
    let tensors = candle_core::safetensors::load(&path, &Device::Cpu)?;
    let case = |k: &str| tensors.get(&format!("case.{k}")).cloned().with_context(|| format!("no case.{k}"));
    let (ids, mask, want) = (case("input_ids")?, case("attention_mask")?, case("last_hidden_state")?);
    let vb = VarBuilder::from_tensors(tensors.clone(), DType::F32, &Device::Cpu);
    let t5 = T5Encoder::load(vb)?;
    let cfg = t5.config();
    assert_eq!((cfg.d_model, cfg.num_heads, cfg.d_kv, cfg.d_ff, cfg.num_layers), (16, 3, 6, 24, 2));
    assert_eq!((cfg.vocab_size, cfg.relative_attention_num_buckets), (48, 8));
    let got = Device::Cpu.with_context(|| t5.forward(&ids.to_dtype(DType::U32)?, &mask))?;
    // Every position, the masked padding of the second sequence included.
    let d = (got - &want)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
    assert!(d < TOL, "last hidden state differs from transformers by {d}");
    Ok(())
}
