//! Building blocks shared by the families (transformer layers, attention with explicit masks,
//! rotary embeddings, norms, vision towers).

pub mod activation;
pub mod attention;
mod cpu;
pub mod gemm;
pub mod gemma;
pub mod linear;
pub mod llama;
pub mod octo;
pub mod rope;
pub mod siglip;
pub mod softmax;
pub mod t5;
pub mod timm_vit;
