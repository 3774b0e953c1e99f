//! ntr: a GPU compute engine on wgpu for end-to-end driving planners trained with
//! Neural Token Reconstruction.
//!
//! Layers, bottom up: `device` (adapter, pool, recorder), `tensor`, `kernels` (host wrappers
//! over `shaders/*.wgsl`), `autodiff`, `nn`, then the model, training and the commands. Beside
//! them, bottom up: `geom` and `rng`, `data` (the sample, MCAP), `metrics` (which scores
//! samples), `world` (the synthetic world, which writes samples and scores its expert).
pub mod ablate;
pub mod autodiff;
pub mod checkpoint;
pub mod data;
pub mod device;
pub mod diagnose;
pub mod error;
pub mod eval;
pub mod geom;
pub mod kernels;
pub mod metrics;
pub mod model;
pub mod nn;
pub mod plan;
pub mod progress;
pub mod refine;
pub mod report;
pub mod rng;
pub mod selftest;
pub mod tensor;
pub mod train;
pub mod world;

pub use error::{Error, Result};
pub use tensor::Tensor;
