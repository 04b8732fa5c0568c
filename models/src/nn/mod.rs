//! Building blocks shared by the families (transformer layers, attention with explicit masks,
//! rotary embeddings, norms, vision towers).

pub mod octo;
pub mod t5;
