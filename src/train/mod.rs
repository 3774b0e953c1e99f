//! Training: the optimizer step and schedule, checkpoints of a run, the training loop
//! (`ntr train`), validation, backbone loading, backbone pretraining (`ntr pretrain`) and the
//! gradient dump.
pub mod backbone;
pub mod dump;
pub mod optimizer;
pub mod pretrain;
pub mod run;
pub mod state;
pub mod validate;
