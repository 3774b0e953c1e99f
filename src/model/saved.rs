//! A model from a training checkpoint (`ntr train` writes them, `train::state`): the config it
//! stores and the online tensors, what evaluation, planning and diagnostics need.
use super::{Config, Model};
use crate::checkpoint::Checkpoint;
use crate::{Error, Result};

/// The `format` metadata of a training checkpoint.
pub const FORMAT: &str = "ntr-train-1";

/// The config stored in a training checkpoint.
pub fn config_of(ck: &Checkpoint) -> Result<Config> {
    let origin = ck.path.display().to_string();
    match (ck.metadata.get("format"), ck.metadata.get("config")) {
        (Some(f), Some(c)) if f == FORMAT => Config::from_toml(c, &origin),
        _ => Err(Error::Checkpoint(format!(
            "{origin}: not an ntr training checkpoint (no `{FORMAT}` metadata)"
        ))),
    }
}

/// Load only the online model's tensors (evaluation, planning).
pub fn load_model(ck: &Checkpoint, model: &Model) -> Result<()> {
    for p in model.params() {
        ck.load_into(&format!("online.{}", p.name), &p.value)?;
    }
    Ok(())
}
