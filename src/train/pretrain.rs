//! `ntr pretrain`: a backbone for presets without downloadable weights. Every ViT tensor of
//! the config's encoder (built with `train_base = true`, no LoRA) is trained on the synthetic
//! images with a dense per-patch target: a Linear D -> K head on the patch outputs predicts
//! the K semantic mask fractions of each patch, BCE-with-logits against the fractions.
//! The backbone tensors (timm names, `is_backbone`) are then written as a safetensors file
//! that `ntr train` loads through `model.backbone` like DINOv2 weights.
use super::optimizer::{lr_at, Optimizer};
use crate::autodiff::{Graph, Param, Var};
use crate::data::loader::{HostBatch, Loader};
use crate::model::data::{data_root, loader};
use crate::model::encoder::Encoder;
use crate::model::pretrained::{is_backbone, write_f32_safetensors, Loaded, POS_EMBED_GRID_KEY};
use crate::model::{Config, ModelConfig};
use crate::nn::{Linear, Module};
use crate::rng::Rng;
use crate::tensor::Tensor;
use crate::{Error, Result};
use serde_json::json;
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Steps of `ntr pretrain` when `--steps` is not given (about 4 minutes of the small preset
/// on 2 CPU cores; see docs/training.md#pretrained-backbone-for-the-cpu-preset).
pub const DEFAULT_STEPS: usize = 60;
/// Peak learning rate of `ntr pretrain` when `--lr` is not given: every tensor trains from
/// scratch here, faster than the config's `train.lr` (meant for LoRA adaptation) allows.
pub const DEFAULT_LR: f32 = 2e-3;

#[derive(Debug, Clone, PartialEq)]
pub struct PretrainSummary {
    pub steps: usize,
    /// Training loss (mean BCE per patch and category) of the first and last step.
    pub first_loss: f32,
    pub last_loss: f32,
    /// Stopped early (Ctrl-C): `steps` were done, the backbone written, no validation run.
    pub interrupted: bool,
    /// Validation loss of the pretrained predictor and of the constant predictor that says
    /// every category's mean training fraction everywhere, over the val split's first
    /// `cfg.train.val_samples` samples (0: all; None without a val split or when
    /// interrupted).
    pub val_loss: Option<f32>,
    pub baseline_val_loss: Option<f32>,
    pub ms_per_step: f64,
    /// Backbone tensors written.
    pub tensors: usize,
    pub log: PathBuf,
}

/// The encoder being pretrained and its per-patch head.
struct Pretrainer {
    encoder: Encoder,
    head: Linear,
}

impl Pretrainer {
    fn new(cfg: &ModelConfig, seed: u64) -> Pretrainer {
        let mc = ModelConfig {
            train_base: true,
            lora_rank: 0,
            ..cfg.clone()
        };
        let rng = Rng::new(seed);
        let categories = crate::data::CATEGORIES.len();
        Pretrainer {
            encoder: Encoder::new(&mc, &rng),
            head: Linear::new(
                "pretrain_head",
                mc.dim,
                categories,
                true,
                &rng.fork("pretrain"),
                true,
            ),
        }
    }

    fn params(&self) -> Vec<&Param> {
        let mut p = self.encoder.params();
        p.extend(self.head.params());
        p
    }

    /// Start the head at the constant predictor: bias = logit of each category's mean
    /// fraction (of the first batch), so training starts at the baseline it has to beat.
    fn start_at_means(&self, means: &[f64]) -> Result<()> {
        let Some(b) = &self.head.bias else {
            return Ok(());
        };
        let logits: Vec<f32> = means
            .iter()
            .map(|&m| {
                let m = m.clamp(1e-4, 1.0 - 1e-4);
                (m / (1.0 - m)).ln() as f32
            })
            .collect();
        b.value.write(&logits)
    }

    /// Logits [B*V, Np, K] of a batch's images.
    fn logits(&self, g: &Graph, images: &Tensor) -> Result<Var> {
        let out = self.encoder.forward(g, images, None)?;
        self.head.forward(g, &out.patches)
    }

    /// The mean BCE of a batch against its mask fractions over the cameras with masks
    /// (the others weigh 0 and do not count).
    fn loss(&self, g: &Graph, hb: &HostBatch) -> Result<Var> {
        let gb = hb.upload()?;
        let logits = self.logits(g, &gb.images)?;
        let (targets, weight) = patch_targets(hb)?;
        g.bce_with_logits(&logits, &targets, weight.as_ref())
    }
}

/// The batch's mask fractions as [B*V, Np, K] (from [B, V, K, Hp, Wp]) and, when some camera
/// has no mask, a weight of the same shape that is 0 on those cameras.
fn patch_targets(hb: &HostBatch) -> Result<(Tensor, Option<Tensor>)> {
    let (n, k, np) = (hb.batch * hb.views, hb.categories, hb.hp * hb.wp);
    let mut t = vec![0f32; n * np * k];
    for s in 0..n {
        for c in 0..k {
            for p in 0..np {
                t[(s * np + p) * k + c] = hb.masks[(s * k + c) * np + p];
            }
        }
    }
    let shape = [n, np, k];
    let weight = if hb.mask_valid.iter().all(|&v| v == 1.0) {
        None
    } else {
        let w: Vec<f32> = (0..n * np * k)
            .map(|i| hb.mask_valid[i / (np * k)])
            .collect();
        Some(Tensor::from_slice(&w, &shape)?)
    };
    Ok((Tensor::from_slice(&t, &shape)?, weight))
}

/// BCE of probability `p` (clamped away from 0 and 1) against fraction `y`.
fn bce(p: f64, y: f64) -> f64 {
    let p = p.clamp(1e-7, 1.0 - 1e-7);
    -(y * p.ln() + (1.0 - y) * (1.0 - p).ln())
}

/// Mean fraction of each category over the patches of the cameras with masks.
#[derive(Default)]
struct MeanFractions {
    sums: Vec<f64>,
    count: f64,
}

impl MeanFractions {
    fn add(&mut self, hb: &HostBatch) {
        let (n, k, np) = (hb.batch * hb.views, hb.categories, hb.hp * hb.wp);
        self.sums.resize(k, 0.0);
        for s in (0..n).filter(|&s| hb.mask_valid[s] == 1.0) {
            for c in 0..k {
                self.sums[c] += hb.masks[(s * k + c) * np..][..np]
                    .iter()
                    .map(|&v| v as f64)
                    .sum::<f64>();
            }
            self.count += np as f64;
        }
    }
    fn means(&self) -> Vec<f64> {
        self.sums.iter().map(|s| s / self.count.max(1.0)).collect()
    }
}

/// (pretrained, constant-baseline) mean BCE over a split, per patch and category of the
/// cameras with masks.
fn validate(pt: &Pretrainer, vl: &Loader, means: &[f64], max_samples: usize) -> Result<(f32, f32)> {
    let (mut ours, mut base, mut count) = (0f64, 0f64, 0f64);
    let mut seen = 0;
    for hb in vl.epoch(0) {
        if max_samples > 0 && seen >= max_samples {
            break;
        }
        let hb = hb?;
        seen += hb.batch;
        let g = Graph::new();
        let loss = pt.loss(&g, &hb)?.value.item() as f64;
        let (n, k, np) = (hb.batch * hb.views, hb.categories, hb.hp * hb.wp);
        // the loss is the mean over the cameras with masks (a weighted mean)
        let valid = hb.mask_valid.iter().filter(|&&v| v == 1.0).count();
        ours += loss * (valid * np * k) as f64;
        for s in (0..n).filter(|&s| hb.mask_valid[s] == 1.0) {
            for (c, &m) in means.iter().enumerate().take(k) {
                for &y in &hb.masks[(s * k + c) * np..][..np] {
                    base += bce(m, y as f64);
                }
            }
            count += (np * k) as f64;
        }
    }
    let count = count.max(1.0);
    Ok(((ours / count) as f32, (base / count) as f32))
}

/// The backbone tensors (timm names) of the encoder, as host data.
fn backbone_tensors(encoder: &Encoder) -> Vec<Loaded> {
    encoder
        .params()
        .into_iter()
        .filter(|p| is_backbone(&p.name))
        .map(|p| (p.name.clone(), p.value.to_vec(), p.value.shape().to_vec()))
        .collect()
}

/// The JSONL log written beside a backbone file: `BACKBONE.log.jsonl`.
pub fn log_path(out: &Path) -> PathBuf {
    out.with_extension("log.jsonl")
}

/// Pretrain `cfg`'s backbone for `steps` steps (batch `cfg.train.batch_size`, AdamW with
/// `cfg.train`'s hyper-parameters and warm-up + cosine schedule, seed `cfg.train.seed`) on
/// the train split of `data` (else the config's, else the embedded dataset) and write it to
/// `out`. Once `stop` is set (Ctrl-C in `ntr pretrain`) the step under way finishes, the
/// backbone of the steps done is written and validation is skipped.
pub fn pretrain(
    cfg: &Config,
    out: &Path,
    steps: usize,
    data: Option<&Path>,
    progress: bool,
    stop: Option<&AtomicBool>,
) -> Result<PretrainSummary> {
    if steps == 0 {
        return Err(Error::Config("pretrain: --steps must be at least 1".into()));
    }
    cfg.model.validate()?;
    let root = data_root(cfg, data)?;
    let train = loader(cfg, &root, "train", cfg.train.batch_size, true)?;
    let val = loader(cfg, &root, "val", cfg.train.batch_size, false).ok();
    let pt = Pretrainer::new(&cfg.model, cfg.train.seed);
    let params: Vec<&Param> = pt.params().into_iter().filter(|p| p.trainable).collect();
    let mut opt = Optimizer::new(&cfg.train, &params)?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(Error::io(dir))?;
    }
    let log_file = log_path(out);
    let mut log = std::fs::File::create(&log_file).map_err(Error::io(&log_file))?;
    let bar = progress.then(|| crate::progress::bar(Some(steps as u64), "pretrain"));
    let mut means = MeanFractions::default();
    let (mut first_loss, mut last_loss) = (f32::NAN, f32::NAN);
    let (mut step, mut epoch, mut samples) = (0, 0, 0usize);
    let started = Instant::now();
    let stopped = || stop.is_some_and(|s| s.load(Ordering::SeqCst));
    'epochs: while step < steps {
        let mut any = false;
        for hb in train.epoch(epoch) {
            if step >= steps {
                break;
            }
            if stopped() {
                break 'epochs;
            }
            let hb = hb?;
            any = true;
            if hb.mask_valid.iter().all(|&v| v == 0.0) {
                return Err(Error::Data(format!(
                    "pretrain: the data under {} has no semantic masks (scene {}); the per-patch target needs them",
                    root.display(),
                    hb.samples[0].scene
                )));
            }
            means.add(&hb);
            if step == 0 {
                pt.start_at_means(&means.means())?;
            }
            let t0 = Instant::now();
            let g = Graph::new();
            let loss = pt.loss(&g, &hb)?;
            let grads = g.backward(&loss)?;
            let lr = lr_at(cfg.train.lr, step, steps);
            let report = opt.step(&params, &grads, lr)?;
            let l = loss.value.item();
            let gn = report.grad_norm.item();
            if !l.is_finite() || !gn.is_finite() {
                return Err(Error::NonFinite(format!(
                    "pretrain step {step}: loss {l}, gradient norm {gn}"
                )));
            }
            let step_ms = t0.elapsed().as_secs_f64() * 1e3;
            if step == 0 {
                first_loss = l;
            }
            last_loss = l;
            step += 1;
            samples += hb.batch;
            writeln!(
                log,
                "{}",
                json!({"kind": "train", "step": step, "epoch": epoch, "loss": l, "lr": lr,
                       "grad_norm": gn, "samples": hb.batch, "step_ms": step_ms})
            )
            .map_err(Error::io(&log_file))?;
            if let Some(b) = &bar {
                let rate = samples as f64 / started.elapsed().as_secs_f64();
                b.set_position(step as u64);
                b.set_message(format!("loss {l:.4} lr {lr:.2e} {rate:.2} samples/s"));
            }
        }
        if !any {
            return Err(Error::Data(format!(
                "pretrain: the train split under {} has no samples",
                root.display()
            )));
        }
        epoch += 1;
    }
    let interrupted = step < steps;
    let ms_per_step = started.elapsed().as_secs_f64() * 1e3 / step.max(1) as f64;
    let (val_loss, baseline_val_loss) = match &val {
        Some(vl) if !interrupted => {
            let (o, b) = validate(&pt, vl, &means.means(), cfg.train.val_samples)?;
            writeln!(
                log,
                "{}",
                json!({"kind": "val", "step": step, "loss": o, "baseline_loss": b})
            )
            .map_err(Error::io(&log_file))?;
            (Some(o), Some(b))
        }
        _ => (None, None),
    };
    let tensors = backbone_tensors(&pt.encoder);
    let (hp, wp) = cfg.model.grid();
    // one metadata entry, so the same seed writes the same bytes
    let meta = HashMap::from([(POS_EMBED_GRID_KEY.to_string(), format!("{hp}x{wp}"))]);
    write_f32_safetensors(out, &tensors, &meta)?;
    if let Some(b) = &bar {
        if interrupted {
            b.abandon_with_message(format!("stopped at step {step}; wrote {}", out.display()));
        } else {
            b.finish_with_message(format!("done: loss {first_loss:.4} -> {last_loss:.4}"));
        }
    }
    Ok(PretrainSummary {
        steps: step,
        interrupted,
        first_loss,
        last_loss,
        val_loss,
        baseline_val_loss,
        ms_per_step,
        tensors: tensors.len(),
        log: log_file,
    })
}
