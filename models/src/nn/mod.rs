//! Building blocks shared by the families (transformer layers, attention with explicit masks,
//! rotary embeddings, norms, vision towers).

pub mod llama;
pub mod timm_vit;
