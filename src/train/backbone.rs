//! Loading the configured backbone (`model.backbone`, a safetensors file with timm names)
//! into the online encoder, then re-copying the teacher from it.
use crate::checkpoint::Checkpoint;
use crate::model::{Model, ModelConfig};
use crate::nn::Module;
use crate::{Error, Result};
use std::path::Path;

/// Load `cfg.backbone` when set.
pub fn load_configured(cfg: &ModelConfig, model: &Model) -> Result<()> {
    let Some(path) = &cfg.backbone else {
        return Ok(());
    };
    let ck = Checkpoint::load(Path::new(path))?;
    let mut missing = Vec::new();
    for p in model.encoder.params() {
        if p.name == "scene_embeds" || p.name.contains("lora") {
            continue; // ours, not the backbone's
        }
        match ck.shape(&p.name) {
            Some(_) => ck.load_into(&p.name, &p.value)?,
            None => missing.push(p.name.clone()),
        }
    }
    if !missing.is_empty() {
        return Err(Error::Config(format!(
            "backbone {path}: missing {} tensors: {}",
            missing.len(),
            missing.join(", ")
        )));
    }
    model.reset_teacher()
}
