//! Driving data: the sample type, MCAP reading and writing, `data-info` and the loader
//! (the synthetic world that generates it is `src/world/`, a layer above).
pub mod sample;
pub use sample::*;
pub mod info;
pub mod loader;
pub mod mcap;
