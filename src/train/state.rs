//! Training checkpoints: the online and teacher tensors, the AdamW moments, the step and the
//! config, in one safetensors file written atomically. The RNG and loader state need not be
//! stored: Omega and dropout are drawn from (seed, step) and the loader's order from (seed,
//! epoch), so the step number restores them exactly.
use super::optimizer::Optimizer;
use crate::checkpoint::{self, Checkpoint};
use crate::model::{Config, Model};
use crate::tensor::Tensor;
use crate::{Error, Result};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::model::saved::{config_of, FORMAT};

/// Checkpoint file of `step` in `dir`.
pub fn path_of(dir: &Path, step: usize) -> PathBuf {
    dir.join(format!("step-{step:07}.safetensors"))
}

/// Checkpoints in `dir`, by step, oldest first.
pub fn list(dir: &Path) -> Vec<(usize, PathBuf)> {
    let mut out: Vec<(usize, PathBuf)> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            let step = name.strip_prefix("step-")?.strip_suffix(".safetensors")?;
            Some((step.parse().ok()?, e.path()))
        })
        .collect();
    out.sort();
    out
}

/// Why the training checkpoint at `path` cannot be resumed from (it does not load, or is not
/// an ntr training checkpoint), or None when it can.
pub fn unloadable(path: &Path) -> Option<String> {
    match Checkpoint::load(path).and_then(|ck| config_of(&ck)) {
        Ok(_) => None,
        Err(e) => Some(e.to_string()),
    }
}

/// The newest checkpoint in `dir` that loads, and a warning naming each newer one that does
/// not (a save cut short by a crash or a full disk before saves were atomic, a file damaged
/// or truncated since) and why.
pub fn newest_loadable_report(dir: &Path) -> (Option<PathBuf>, Vec<String>) {
    let mut warnings = Vec::new();
    for (_, path) in list(dir).into_iter().rev() {
        match unloadable(&path) {
            None => return (Some(path), warnings),
            Some(why) => warnings.push(format!(
                "checkpoint {} does not load, skipped ({why})",
                path.display()
            )),
        }
    }
    (None, warnings)
}

/// `newest_loadable_report`, its warnings on stderr.
pub fn newest_loadable(dir: &Path) -> Option<PathBuf> {
    let (path, warnings) = newest_loadable_report(dir);
    for w in warnings {
        eprintln!("ntr: warning: {w}");
    }
    path
}

/// Save after `step` steps; keep the newest `keep`.
pub fn save(
    dir: &Path,
    step: usize,
    cfg: &Config,
    model: &Model,
    opt: &Optimizer,
    keep: usize,
    extra: &[(&str, String)],
) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).map_err(Error::io(dir))?;
    let mut tensors: Vec<(String, &Tensor)> = Vec::new();
    for p in model.params() {
        tensors.push((format!("online.{}", p.name), &p.value));
    }
    for (t, _) in model.teacher_pairs() {
        tensors.push((format!("teacher.{}", t.name), &t.value));
    }
    for (p, (m, v)) in model.trainable().iter().zip(&opt.moments) {
        tensors.push((format!("adam_m.{}", p.name), m));
        tensors.push((format!("adam_v.{}", p.name), v));
    }
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), FORMAT.to_string());
    meta.insert("step".to_string(), step.to_string());
    meta.insert("adam_steps".to_string(), opt.steps.to_string());
    meta.insert("arm".to_string(), cfg.train.arm.name().to_string());
    meta.insert("config".to_string(), cfg.to_toml());
    for (k, v) in extra {
        meta.insert(k.to_string(), v.clone());
    }
    let path = path_of(dir, step);
    let refs: Vec<(&str, &Tensor)> = tensors.iter().map(|(n, t)| (n.as_str(), *t)).collect();
    checkpoint::save(&path, &refs, &meta)?;
    let all = list(dir);
    for (_, old) in all.iter().take(all.len().saturating_sub(keep.max(1))) {
        let _ = std::fs::remove_file(old);
    }
    Ok(path)
}

/// Restore model, teacher and moments; returns the step the checkpoint was taken after.
pub fn load(ck: &Checkpoint, model: &Model, opt: &mut Optimizer) -> Result<usize> {
    let meta = |k: &str| -> Result<usize> {
        ck.metadata
            .get(k)
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| Error::Checkpoint(format!("{}: no `{k}`", ck.path.display())))
    };
    for p in model.params() {
        ck.load_into(&format!("online.{}", p.name), &p.value)?;
    }
    for (t, _) in model.teacher_pairs() {
        ck.load_into(&format!("teacher.{}", t.name), &t.value)?;
    }
    for (p, (m, v)) in model.trainable().iter().zip(&opt.moments) {
        ck.load_into(&format!("adam_m.{}", p.name), m)?;
        ck.load_into(&format!("adam_v.{}", p.name), v)?;
    }
    opt.steps = meta("adam_steps")? as u32;
    meta("step")
}
