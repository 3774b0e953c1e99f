//! `ntr train`: the training loop. One step, scheduled by the host: Omega; the teacher on
//! the clean images (no tape); the online encoder on the masked images, the planner, the PDM
//! scorer's targets for every proposal (host, in parallel), the losses; backward through the
//! trainable tensors; optional clip; AdamW with warm-up + cosine; EMA of the teacher.
//!
//! A run directory holds `config.toml` (the resolved config), `log.jsonl` (one line per step
//! and per validation) and `checkpoints/`. Resuming continues from the newest checkpoint and
//! gives the same losses step for step as an uninterrupted run on the same adapter.
use super::optimizer::{ema, lr_at, Optimizer};
use super::state;
use crate::autodiff::{DropSeed, Graph};
use crate::checkpoint::Checkpoint;
use crate::data::loader::{Batch, HostBatch};
use crate::device::gpu;
use crate::metrics::ade::mean_displacement;
use crate::model::data::{data_root, loader};
use crate::model::{
    planner, targets, Arm, Config, LossTerms, Losses, Model, Omega, OmegaTensors, LOSS_TERMS,
    SUBSCORES,
};
use crate::rng::Rng;
use crate::tensor::{Packed, Tensor};
use crate::{Error, Result};
use serde_json::json;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

/// How a run is driven (the CLI, `ablate` and tests).
#[derive(Clone, Default)]
pub struct RunOptions {
    pub data: Option<PathBuf>,
    pub resume: bool,
    pub progress: bool,
    /// Set by Ctrl-C: save a checkpoint at the next step boundary and return.
    pub stop: Option<Arc<AtomicBool>>,
    /// Stop after this many steps of this invocation (tests of interruption).
    pub stop_after: Option<usize>,
    /// Tests: poison the batch of this step with a NaN pixel.
    pub inject_nan_at: Option<usize>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct RunSummary {
    pub steps_done: usize,
    pub interrupted: bool,
    /// The last step's loss terms (all 0 when no step ran).
    pub last_losses: LossTerms,
    pub checkpoint: Option<PathBuf>,
}

/// The newest checkpoint of a run directory that loads (warning about newer ones that do not).
pub fn latest_checkpoint(run_dir: &Path) -> Option<PathBuf> {
    state::newest_loadable(&run_dir.join("checkpoints"))
}

/// Check the first batch against the config before the first step: the samples' cameras and
/// horizon, and the masks the arm needs.
fn check_first_batch(cfg: &Config, hb: &HostBatch, arm: Arm, origin: &str) -> Result<()> {
    let first = &hb.samples[0];
    cfg.model.check_fits(first, origin)?;
    if arm.semantic() && hb.mask_valid.iter().all(|&v| v == 0.0) {
        return Err(Error::Data(format!(
            "{origin}: arm {} needs semantic masks; the data (scene {}) has none on any camera",
            arm.name(),
            first.scene
        )));
    }
    if hb.samples.iter().all(|s| s.geometry.is_none()) {
        eprintln!("ntr: warning: the data has no scene geometry; the score heads get no targets");
    }
    Ok(())
}

/// The step's scalars gathered into one buffer, read back once.
struct StepScalars {
    packed: Packed,
}

impl StepScalars {
    fn new() -> Result<StepScalars> {
        let shapes: Vec<&[usize]> = vec![&[1]; LOSS_TERMS.len() + 1];
        Ok(StepScalars {
            packed: Packed::zeros(&shapes)?,
        })
    }
    /// (loss terms, grad norm) on the host.
    fn read(&self, terms: &[(&str, Tensor)], grad_norm: &Tensor) -> Result<(LossTerms, f32)> {
        // the terms first (at most LOSS_TERMS of them), the gradient norm in the last slot
        let mut src: Vec<Option<&Tensor>> = vec![None; LOSS_TERMS.len() + 1];
        for (slot, (_, t)) in src.iter_mut().zip(terms) {
            *slot = Some(t);
        }
        src[LOSS_TERMS.len()] = Some(grad_norm);
        self.packed.gather(&src)?;
        let all = self.packed.whole.to_vec();
        let align = (crate::device::gpu().view_align() / 4) as usize;
        let at = |i: usize| all[i * align];
        let named: Vec<(&str, f32)> = terms
            .iter()
            .enumerate()
            .map(|(i, (n, _))| (*n, at(i)))
            .collect();
        Ok((LossTerms::from_named(&named), at(LOSS_TERMS.len())))
    }
}

/// Train `cfg` into `run_dir`.
pub fn train(cfg: &Config, run_dir: &Path, opts: &RunOptions) -> Result<RunSummary> {
    let arm = cfg.train.arm;
    let total = cfg.train.steps;
    let ck_dir = run_dir.join("checkpoints");
    std::fs::create_dir_all(run_dir).map_err(Error::io(run_dir))?;
    let model = Model::new(&cfg.model, arm, cfg.train.seed)?;
    super::backbone::load_configured(&cfg.model, &model)?;
    let mut opt = Optimizer::new(&cfg.train, &model.trainable())?;
    let mut step = 0;
    let mut position = (0usize, 0usize); // (epoch, batch within the epoch)
    if opts.resume {
        if let Some(path) = latest_checkpoint(run_dir) {
            let ck = Checkpoint::load(&path)?;
            let stored = crate::model::saved::config_of(&ck)?;
            if stored.model != cfg.model
                || stored.train.arm != cfg.train.arm
                || stored.train.seed != cfg.train.seed
            {
                return Err(Error::Config(format!(
                    "--resume: {} was trained with another model, arm or seed than this config",
                    path.display()
                )));
            }
            step = state::load(&ck, &model, &mut opt)?;
            let get = |k: &str| ck.metadata.get(k).and_then(|v| v.parse().ok()).unwrap_or(0);
            position = (get("epoch"), get("epoch_batch"));
            eprintln!("ntr: resuming {} at step {step}", path.display());
        }
    }
    let config_file = run_dir.join("config.toml");
    std::fs::write(&config_file, cfg.to_toml()).map_err(Error::io(&config_file))?;
    let root = data_root(cfg, opts.data.as_deref())?;
    let origin = format!("{} (train)", root.display());
    let train_loader = loader(cfg, &root, "train", cfg.train.batch_size, true)?;
    let val_loader = loader(cfg, &root, "val", cfg.train.batch_size, false).ok();
    let log_file = run_dir.join("log.jsonl");
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_file)
        .map_err(Error::io(&log_file))?;
    let bar = opts.progress.then(|| progress_bar(total, step));
    let scalars = StepScalars::new()?;
    let save = |step: usize, pos: (usize, usize), opt: &Optimizer| -> Result<PathBuf> {
        let extra = [
            ("epoch", pos.0.to_string()),
            ("epoch_batch", pos.1.to_string()),
        ];
        state::save(
            &ck_dir,
            step,
            cfg,
            &model,
            opt,
            cfg.train.keep_checkpoints,
            &extra,
        )
    };
    let mut last_losses = LossTerms::default();
    let mut done_here = 0;
    let started = Instant::now();
    let mut checked = false;
    'epochs: while step < total {
        let (epoch, skip) = position;
        let mut batches = train_loader.epoch(epoch).skip(skip);
        let mut index = skip;
        loop {
            if step >= total {
                break 'epochs;
            }
            let stop = opts.stop.as_ref().is_some_and(|s| s.load(Ordering::SeqCst))
                || opts.stop_after.is_some_and(|n| done_here >= n);
            if stop {
                let p = save(step, (epoch, index), &opt)?;
                if let Some(b) = &bar {
                    b.abandon_with_message(format!(
                        "stopped at step {step}; saved {}",
                        p.display()
                    ));
                }
                return Ok(RunSummary {
                    steps_done: step,
                    interrupted: true,
                    last_losses,
                    checkpoint: Some(p),
                });
            }
            let t_data = Instant::now();
            let Some(hb) = batches.next() else { break };
            let mut hb = hb?;
            index += 1;
            if !checked {
                check_first_batch(cfg, &hb, arm, &origin)?;
                checked = true;
            }
            if opts.inject_nan_at == Some(step) {
                hb.images[0] = f32::NAN;
            }
            let data_ms = t_data.elapsed().as_secs_f64() * 1e3;
            let t0 = Instant::now();
            crate::device::gpu().reset_peak_memory();
            let lr = lr_at(cfg.train.lr, step, total);
            let out = train_step(cfg, &model, &mut opt, &hb, step, lr)?;
            let (losses, gn) = scalars.read(&out.terms, &out.grad_norm)?;
            let step_ms = t0.elapsed().as_secs_f64() * 1e3;
            if let Some((name, v)) = losses.named().find(|(_, v)| !v.is_finite()) {
                let last = latest_checkpoint(run_dir);
                return Err(Error::NonFinite(format!(
                    "step {step}: loss term `{name}` is {v} (the update was skipped); last good checkpoint: {}",
                    last.map_or("none".into(), |p| p.display().to_string())
                )));
            }
            if !gn.is_finite() {
                return Err(Error::NonFinite(format!(
                    "step {step}: the gradient norm is {gn} with finite losses {:?} (the update was skipped); last good checkpoint: {}",
                    losses.values(),
                    latest_checkpoint(run_dir).map_or("none".into(), |p| p.display().to_string())
                )));
            }
            step += 1;
            done_here += 1;
            let (_, peak) = crate::device::gpu().tensor_memory();
            let (tm, pl) = (&out.times, &out.planning);
            let mut line = json!({
                "kind": "train", "step": step, "epoch": epoch, "lr": lr, "grad_norm": gn,
                "samples": hb.batch, "step_ms": step_ms, "data_ms": data_ms,
                "forward_ms": tm.forward_ms, "targets_ms": tm.targets_ms,
                "backward_ms": tm.backward_ms, "optimizer_ms": tm.optimizer_ms,
                "peak_tensor_mib": peak as f64 / (1 << 20) as f64,
                "selected_ade": pl.selected_ade, "min_ade": pl.min_ade,
            });
            for (n, v) in losses.named() {
                line[n] = json!(v);
            }
            for (n, a) in SUBSCORES.iter().zip(&pl.auc) {
                line[format!("auc_{n}")] = json!(a);
            }
            writeln!(log, "{line}").map_err(Error::io(&log_file))?;
            if let Some(b) = &bar {
                let rate = done_here as f64 * hb.batch as f64 / started.elapsed().as_secs_f64();
                b.set_position(step as u64);
                b.set_message(format!(
                    "traj {:.3} score {:.3} rec {:.3} total {:.3} lr {lr:.2e} {rate:.2} samples/s",
                    losses.traj, losses.score, losses.rec, losses.total
                ));
            }
            last_losses = losses;
            if cfg.train.val_every > 0 && step % cfg.train.val_every == 0 {
                if let Some(vl) = &val_loader {
                    let v = super::validate::validate(&model, vl, cfg.train.val_samples)?;
                    writeln!(log, "{}", super::validate::log_line(&v, step))
                        .map_err(Error::io(&log_file))?;
                }
            }
            if cfg.train.checkpoint_every > 0
                && step % cfg.train.checkpoint_every == 0
                && step < total
            {
                save(step, (epoch, index), &opt)?;
            }
        }
        position = (epoch + 1, 0);
    }
    let checkpoint = Some(save(step, position, &opt)?);
    if let Some(b) = &bar {
        b.finish_with_message(format!("done: {step} steps"));
    }
    Ok(RunSummary {
        steps_done: step,
        interrupted: false,
        last_losses,
        checkpoint,
    })
}

/// Host ms of a step until the proposals' readback, in the score targets, recording the
/// backward and recording the optimizer (with periodic submits on lavapipe they include
/// waits for the GPU).
#[derive(Clone, Copy, Debug, Default)]
pub struct StepTimes {
    pub forward_ms: f64,
    pub targets_ms: f64,
    pub backward_ms: f64,
    pub optimizer_ms: f64,
}

/// How the step's planner did on its own batch (train mode): the selected proposal's and
/// the best proposal's ADE against the expert (m, all poses), and the scorer's AUC per
/// sub-score against the step's targets.
#[derive(Clone, Debug, Default)]
pub struct StepPlanning {
    pub selected_ade: f64,
    pub min_ade: f64,
    pub auc: Vec<Option<f64>>,
}

impl StepPlanning {
    fn of(cfg: &crate::model::ModelConfig, hb: &HostBatch, l: &crate::model::Losses) -> Self {
        let n = cfg.proposals;
        let sets = targets::proposal_sets(&l.scorer_input, cfg);
        let batch = hb.batch.max(1);
        let (mut selected_ade, mut min_ade) = (0.0, 0.0);
        for (b, (set, s)) in sets.iter().zip(&hb.samples).enumerate() {
            let ade = |j: usize| mean_displacement(&set[j].poses, &s.expert.poses);
            let im = l.imitation.as_ref().map(|im| &im[b * n..(b + 1) * n]);
            let sel = planner::select(&l.logits[b * n * 6..(b + 1) * n * 6], im, cfg);
            selected_ade += ade(sel);
            min_ade += (0..n).map(ade).fold(f64::INFINITY, f64::min);
        }
        let k = crate::model::SUBSCORES.len();
        let auc = (0..k)
            .map(|j| {
                let (mut s, mut y) = (vec![], vec![]);
                for (i, w) in l.targets.weights.iter().enumerate().skip(j).step_by(k) {
                    if *w > 0.0 {
                        s.push(l.logits[i]);
                        y.push(l.targets.targets[i] >= 0.5);
                    }
                }
                crate::metrics::auc::auc(&s, &y)
            })
            .collect();
        StepPlanning {
            selected_ade: selected_ade / batch as f64,
            min_ade: min_ade / batch as f64,
            auc,
        }
    }
}

/// What `train_step` returns: the loss terms by name and the gradient norm (GPU scalars),
/// the host time split and the planner's diagnostics.
pub struct StepOutput {
    pub terms: Vec<(&'static str, Tensor)>,
    pub grad_norm: Tensor,
    pub times: StepTimes,
    pub planning: StepPlanning,
}

/// The forward of a training step on `hb`, what `train_step` and the gradient dump share: the
/// batch uploaded, Omega drawn from `omega_rng` (arms with reconstruction) and the losses, the
/// score targets computed from the model's own proposals.
pub struct StepForward {
    pub batch: Batch,
    pub omega: Option<Omega>,
    pub losses: Losses,
    /// The host time of the score targets (inside the forward).
    pub targets_ms: f64,
}

pub fn step_forward(
    model: &Model,
    hb: &HostBatch,
    omega_rng: &mut Rng,
    drop: Option<DropSeed>,
    g: &Graph,
) -> Result<StepForward> {
    let omega = model.omega_for(hb, omega_rng);
    let om_t = omega.as_ref().map(OmegaTensors::upload).transpose()?;
    let batch = hb.upload()?;
    let mut targets_ms = 0.0;
    let losses = model.losses(g, &batch, None, om_t.as_ref(), drop, &mut |p| {
        let clock = Instant::now();
        let st = targets::pdm_targets(&hb.samples, p, &model.cfg);
        targets_ms = clock.elapsed().as_secs_f64() * 1e3;
        Ok(st)
    })?;
    Ok(StepForward {
        batch,
        omega,
        losses,
        targets_ms,
    })
}

/// One training step.
pub fn train_step(
    cfg: &Config,
    model: &Model,
    opt: &mut Optimizer,
    hb: &HostBatch,
    step: usize,
    lr: f32,
) -> Result<StepOutput> {
    let arm = model.arm;
    let mc = &model.cfg;
    let drop = DropSeed {
        seed: Rng::new(cfg.train.seed).fork("dropout").next_u64(),
        step: step as u32,
    };
    let g = Graph::new();
    let t0 = Instant::now();
    let mut omega_rng = Rng::new(cfg.train.seed).fork(&format!("omega/{step}"));
    let fwd = step_forward(model, hb, &mut omega_rng, Some(drop), &g)?;
    let (losses, targets_ms) = (fwd.losses, fwd.targets_ms);
    let forward_ms = t0.elapsed().as_secs_f64() * 1e3 - targets_ms;
    let planning = StepPlanning::of(mc, hb, &losses);
    let t1 = Instant::now();
    let grads = {
        let _phase = gpu().phase("backward");
        g.backward(&losses.total)?
    };
    let backward_ms = t1.elapsed().as_secs_f64() * 1e3;
    let t2 = Instant::now();
    let report = {
        let _phase = gpu().phase("optimizer");
        opt.step(&model.trainable(), &grads, lr)?
    };
    if arm.ema() {
        let _phase = gpu().phase("ema");
        ema(&model.teacher_pairs(), cfg.train.ema_momentum)?;
    }
    let optimizer_ms = t2.elapsed().as_secs_f64() * 1e3;
    Ok(StepOutput {
        terms: losses.terms,
        grad_norm: report.grad_norm,
        times: StepTimes {
            forward_ms,
            targets_ms,
            backward_ms,
            optimizer_ms,
        },
        planning,
    })
}

fn progress_bar(total: usize, at: usize) -> indicatif::ProgressBar {
    let b = crate::progress::bar(Some(total as u64), "step");
    b.set_position(at as u64);
    b.reset_eta();
    b
}
