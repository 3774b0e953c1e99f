//! `ntr grad-dump`: one training step on one batch (the embedded data unless `--data`), written as one
//! safetensors file with the names of docs/model.md#gradient-dump, so that an
//! independent implementation can recompute every loss term, gradient, the AdamW step and
//! the EMA. Dropout and drop-path are off.
use super::optimizer::{ema, lr_at, Optimizer};
use crate::autodiff::Graph;
use crate::checkpoint;
use crate::data::loader::HostBatch;
use crate::model::{Config, Model};
use crate::rng::Rng;
use crate::tensor::Tensor;
use crate::Result;
use std::collections::HashMap;
use std::path::Path;

/// Run one step of `model` on `hb` and write the dump to `out`.
pub fn write_dump(cfg: &Config, model: &Model, hb: &HostBatch, out: &Path) -> Result<()> {
    let (mc, arm) = (&model.cfg, model.arm);
    let g = Graph::new();
    // the dump holds every teacher patch output (batch.teacher_z)
    model.full_teacher_latents.set(true);
    let (n, t) = (mc.proposals, mc.poses);
    let mut omega_rng = Rng::new(cfg.train.seed).fork("omega");
    let fwd = super::run::step_forward(model, hb, &mut omega_rng, None, &g)?;
    let (gb, om, losses) = (fwd.batch, fwd.omega, fwd.losses);
    let grads = g.backward(&losses.total)?;

    // everything before the step, read now (the step updates parameters in place)
    let mut tensors: Vec<(String, Tensor)> = Vec::new();
    let snapshot = |t: &Tensor| -> Result<Tensor> {
        let c = Tensor::empty(t.shape())?;
        c.copy_from(t)?;
        Ok(c)
    };
    for p in model.params() {
        tensors.push((format!("param.{}", p.name), snapshot(&p.value)?));
    }
    let trainable = model.trainable();
    // a trainable tensor the loss does not reach (the intermediate trajectory heads: the
    // loss is on the last head only) has gradient zero; AdamW skips it as PyTorch does
    // for a parameter whose .grad is None (listed in the metadata)
    let skipped: Vec<&str> = trainable
        .iter()
        .filter(|p| grads.param(p).is_none())
        .map(|p| p.name.as_str())
        .collect();
    for p in &trainable {
        let gr = match grads.param(p) {
            Some(gr) => gr.clone(),
            None => Tensor::zeros(p.value.shape())?,
        };
        tensors.push((format!("grad.{}", p.name), gr));
    }
    for (tp, _) in model.teacher_pairs() {
        tensors.push((format!("teacher.{}", tp.name), snapshot(&tp.value)?));
    }
    let (b, v) = (hb.batch, hb.views);
    tensors.push(("batch.images".into(), gb.images.clone()));
    tensors.push(("batch.ego".into(), gb.ego.clone()));
    tensors.push(("batch.traj_gt".into(), gb.expert.clone()));
    let st_shape = [b, n, 6];
    tensors.push((
        "batch.score_targets".into(),
        Tensor::from_slice(&losses.targets.targets, &st_shape)?,
    ));
    tensors.push((
        "batch.score_weights".into(),
        Tensor::from_slice(&losses.targets.weights, &st_shape)?,
    ));
    if mc.imitates() {
        tensors.push((
            "batch.imitation_targets".into(),
            Tensor::from_slice(&losses.targets.imitation, &[b, n, 1])?,
        ));
    }
    tensors.push((
        "batch.scorer_input".into(),
        Tensor::from_slice(&losses.scorer_input, &[b, n, t, 3])?,
    ));
    if let (Some(o), Some(z)) = (&om, &losses.teacher_z) {
        tensors.push((
            "batch.omega".into(),
            Tensor::from_u32(&o.indices, &[b, v, o.m])?,
        ));
        tensors.push((
            "batch.teacher_z".into(),
            z.reshape(&[b, v, mc.patches(), mc.dim])?,
        ));
    }
    for (name, val) in &losses.terms {
        tensors.push((format!("loss.{name}"), val.clone()));
    }

    // one optimizer step (step 0 of the configured schedule) and the EMA
    let lr = lr_at(cfg.train.lr, 0, cfg.train.steps);
    let mut opt = Optimizer::new(&cfg.train, &trainable)?;
    opt.step(&trainable, &grads, lr)?;
    if arm.ema() {
        ema(&model.teacher_pairs(), cfg.train.ema_momentum)?;
    }
    for p in model.params() {
        tensors.push((format!("next.{}", p.name), p.value.clone()));
    }
    for (tp, _) in model.teacher_pairs() {
        tensors.push((format!("teacher_next.{}", tp.name), tp.value.clone()));
    }

    let mut meta = HashMap::new();
    meta.insert(
        "config".to_string(),
        serde_json::to_string(cfg).expect("config serialises"),
    );
    meta.insert("arm".to_string(), arm.name().to_string());
    meta.insert("lr".to_string(), format!("{lr:e}"));
    meta.insert(
        "ema_momentum".to_string(),
        cfg.train.ema_momentum.to_string(),
    );
    meta.insert("format".to_string(), "ntr-grad-dump-1".to_string());
    meta.insert("no_grad".to_string(), skipped.join(","));
    let refs: Vec<(&str, &Tensor)> = tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
    checkpoint::save(out, &refs, &meta)
}
