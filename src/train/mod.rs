//! Training: the optimizer step and schedule, the gradient dump, and (next) `ntr train`.
pub mod data;
pub mod dump;
pub mod optimizer;
