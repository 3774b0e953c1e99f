//! Driving data: the sample type, MCAP reading and writing, the synthetic world and the loader.
pub mod gen;
pub mod sample;
pub mod world;
pub use sample::*;
pub mod info;
pub mod loader;
pub mod mcap;
