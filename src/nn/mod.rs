//! Layers built from autodiff ops. Each owns its `Param`s, has one `forward` on a `Graph`,
//! and lists its parameters with their checkpoint names (timm names for the ViT).
mod init;
mod linear;
mod mlp;
mod norm;
pub mod vit;

pub use init::Init;
pub use linear::{Linear, Lora};
pub use mlp::{Activation, Mlp};
pub use norm::LayerNorm;

use crate::autodiff::Param;

/// Everything that owns parameters.
pub trait Module {
    /// Parameters in a fixed order (checkpoints and optimizers rely on it).
    fn params(&self) -> Vec<&Param>;
}
