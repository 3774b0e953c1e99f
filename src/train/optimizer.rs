//! The optimizer step of `ntr-model.md` "Optimisation" with PyTorch semantics: optional
//! global gradient-norm clipping, AdamW with bias correction, the warm-up + cosine schedule,
//! and the teacher's EMA, all on the GPU.
use crate::autodiff::{Gradients, Param};
use crate::kernels::optim::{self, AdamW};
use crate::model::TrainConfig;
use crate::tensor::Tensor;
use crate::Result;

/// lr of 0-based step s of S: W = max(1, round(0.1 S)); base (s+1)/W for s < W, then
/// base * 0.5 (1 + cos(pi (s - W) / max(1, S - W))).
pub fn lr_at(base: f32, step: usize, total: usize) -> f32 {
    let w = ((0.1 * total as f64).round() as usize).max(1);
    let f = if step < w {
        (step + 1) as f64 / w as f64
    } else {
        let span = total.saturating_sub(w).max(1) as f64;
        0.5 * (1.0 + (std::f64::consts::PI * (step - w) as f64 / span).cos())
    };
    (base as f64 * f) as f32
}

/// AdamW moments of the trainable parameters, in their order.
pub struct Optimizer {
    pub hyper: AdamW,
    pub clip: Option<f32>,
    /// (m, v) per trainable parameter.
    pub moments: Vec<(Tensor, Tensor)>,
    /// Steps taken (AdamW's t after the next step is `steps + 1`).
    pub steps: u32,
}

/// What a step reports: the gradient norm before clipping and whether it was finite, as GPU
/// scalars (read them with the step's other logged values).
pub struct StepReport {
    pub grad_norm: Tensor,
    pub nonfinite: Tensor,
}

impl Optimizer {
    pub fn new(train: &TrainConfig, params: &[&Param]) -> Optimizer {
        Optimizer {
            hyper: AdamW {
                lr: train.lr,
                beta1: train.beta1,
                beta2: train.beta2,
                eps: train.eps,
                weight_decay: train.weight_decay,
            },
            clip: train.grad_clip,
            moments: params
                .iter()
                .map(|p| {
                    (
                        Tensor::zeros(p.value.shape()),
                        Tensor::zeros(p.value.shape()),
                    )
                })
                .collect(),
            steps: 0,
        }
    }

    /// One AdamW step at learning rate `lr` over `params` (the trainable list this
    /// optimizer was made for). As in PyTorch, a parameter without a gradient this step is
    /// skipped (no decay, no moment update). A non-finite gradient norm skips the whole
    /// update on the GPU.
    pub fn step(&mut self, params: &[&Param], grads: &Gradients, lr: f32) -> Result<StepReport> {
        let live: Vec<(&Tensor, &Tensor, &Tensor, &Tensor)> = params
            .iter()
            .zip(&self.moments)
            .filter_map(|(p, (m, v))| grads.param(p).map(|g| (&p.value, g, m, v)))
            .collect();
        let gs: Vec<&Tensor> = live.iter().map(|q| q.1).collect();
        let gn = optim::grad_norm(&gs, self.clip.unwrap_or(f32::MAX))?;
        self.steps += 1;
        AdamW { lr, ..self.hyper }.step(self.steps, &live, Some(&gn.scale))?;
        Ok(StepReport {
            grad_norm: gn.norm,
            nonfinite: gn.nonfinite,
        })
    }
}

/// teacher = mu teacher + (1 - mu) online for every pair.
pub fn ema(pairs: &[(&Param, &Param)], mu: f32) -> Result<()> {
    let t: Vec<&Tensor> = pairs.iter().map(|(t, _)| &t.value).collect();
    let o: Vec<&Tensor> = pairs.iter().map(|(_, o)| &o.value).collect();
    optim::ema_update(&t, &o, mu)
}
