//! Rotary position embeddings (rotate-half layout, as HF Llama/Gemma) from explicit per-token
//! positions, so that each sequence of a batch can have its own position ids.

use candle_core::{DType, Device, Result, Tensor};

/// The inverse frequencies of one head size and base.
#[derive(Debug, Clone)]
pub struct RotaryEmbedding {
    inv_freq: Vec<f32>,
}

impl RotaryEmbedding {
    /// `inv_freq[i] = 1 / theta^(2i / head_dim)`, computed in F32 like the reference buffer.
    pub fn new(head_dim: usize, theta: f64) -> Self {
        let inv_freq = (0..head_dim / 2).map(|i| 1.0 / (theta as f32).powf((2 * i) as f32 / head_dim as f32)).collect();
        RotaryEmbedding { inv_freq }
    }

    /// The same frequencies rounded to `dtype`, as a reference whose whole module was cast to
    /// `dtype` holds its `inv_freq` buffer (LeRobot's `.to(bfloat16)`; widened again to F32 for
    /// the tables). A no-op for F32.
    pub fn rounded_to(self, dtype: DType) -> Result<Self> {
        if dtype == DType::F32 {
            return Ok(self);
        }
        let n = self.inv_freq.len();
        let rounded = Tensor::from_vec(self.inv_freq, n, &Device::Cpu)?.to_dtype(dtype)?.to_dtype(DType::F32)?;
        Ok(RotaryEmbedding { inv_freq: rounded.to_vec1()? })
    }

    /// Cos/sin tables `[B, L, head_dim / 2]` for `positions[b][l]`, computed in F32 and cast to
    /// `dtype` (the activations' dtype, which candle's `rope` requires).
    pub fn tables(&self, positions: &[Vec<i64>], dtype: DType, dev: &Device) -> Result<(Tensor, Tensor)> {
        let b_sz = positions.len();
        let seq_len = positions.first().map_or(0, Vec::len);
        let half = self.inv_freq.len();
        let mut cos = Vec::with_capacity(b_sz * seq_len * half);
        let mut sin = Vec::with_capacity(b_sz * seq_len * half);
        for row in positions {
            if row.len() != seq_len {
                candle_core::bail!("position rows of different lengths in one batch");
            }
            for &p in row {
                for &f in &self.inv_freq {
                    let a = p as f32 * f;
                    cos.push(a.cos());
                    sin.push(a.sin());
                }
            }
        }
        let table = |v: Vec<f32>| Tensor::from_vec(v, (b_sz, seq_len, half), dev)?.to_dtype(dtype);
        Ok((table(cos)?, table(sin)?))
    }
}

/// Applies the tables of [`RotaryEmbedding::tables`] to `xs` `[B, H, L, D]`.
pub fn apply(xs: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    candle_nn::rotary_emb::rope(&xs.contiguous()?, cos, sin)
}
