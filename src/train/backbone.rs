//! Loading the configured backbone (`model.backbone`: a safetensors file with timm names,
//! such as DINOv2 ViT-S/14-reg4 or the output of `ntr pretrain`) into the online encoder
//! through `model::pretrained` (checked names and shapes, pos_embed resized to the training
//! grid), then re-copying the teacher from it.
use crate::model::pretrained::{load_backbone, Expected, LoadOptions};
use crate::model::{Model, ModelConfig};
use crate::nn::Module;
use crate::Result;
use std::path::Path;

/// Load `cfg.backbone` when set; returns how many tensors were loaded.
pub fn load_configured(cfg: &ModelConfig, model: &Model) -> Result<usize> {
    let Some(path) = &cfg.backbone else {
        return Ok(0);
    };
    let params = model.encoder.params();
    let expected: Vec<Expected> = params
        .iter()
        .map(|p| Expected::new(p.name.clone(), p.value.shape()))
        .collect();
    let loaded = load_backbone(Path::new(path), &expected, cfg.grid(), &LoadOptions::timm())?;
    for (name, data, _) in &loaded {
        let p = params
            .iter()
            .find(|p| &p.name == name)
            .expect("an expected name");
        p.value.write(data)?;
    }
    model.reset_teacher()?;
    Ok(loaded.len())
}
