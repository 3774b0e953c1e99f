//! The optimizer step of `ntr-model.md` "Optimisation" with PyTorch semantics: optional
//! global gradient-norm clipping, AdamW with bias correction, the warm-up + cosine schedule,
//! and the teacher's EMA, all on the GPU.
use crate::autodiff::{Gradients, Param};
use crate::kernels::optim::{self, AdamW};
use crate::model::TrainConfig;
use crate::tensor::{Packed, Tensor};
use crate::{Error, Result};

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

/// AdamW moments of the trainable parameters, in their order, laid out like the parameters
/// where those share one `Packed` buffer (a `Model`'s do), so that the gradient norm, AdamW
/// and the EMA take one dispatch each per step.
pub struct Optimizer {
    pub hyper: AdamW,
    pub clip: Option<f32>,
    /// (m, v) per trainable parameter: views of `m` and `v`.
    pub moments: Vec<(Tensor, Tensor)>,
    /// Steps taken (AdamW's t after the next step is `steps + 1`).
    pub steps: u32,
    m: Packed,
    v: Packed,
    /// The step's gradients, gathered into the moments' layout (padding stays zero).
    grads: Packed,
}

/// What a step reports: the gradient norm before clipping and whether it was finite, as GPU
/// scalars (read them with the step's other logged values).
pub struct StepReport {
    pub grad_norm: Tensor,
    pub nonfinite: Tensor,
}

impl Optimizer {
    pub fn new(train: &TrainConfig, params: &[&Param]) -> Result<Optimizer> {
        let values: Vec<&Tensor> = params.iter().map(|p| &p.value).collect();
        let shapes: Vec<&[usize]> = values.iter().map(|t| t.shape()).collect();
        let layout = match Packed::of(&values) {
            Some(p) => p,
            None => Packed::zeros(&shapes)?,
        };
        let (m, v, grads) = (
            layout.zeros_like()?,
            layout.zeros_like()?,
            layout.zeros_like()?,
        );
        Ok(Optimizer {
            hyper: AdamW {
                lr: train.lr,
                beta1: train.beta1,
                beta2: train.beta2,
                eps: train.eps,
                weight_decay: train.weight_decay,
            },
            clip: train.grad_clip,
            moments: m
                .parts
                .iter()
                .cloned()
                .zip(v.parts.iter().cloned())
                .collect(),
            steps: 0,
            m,
            v,
            grads,
        })
    }

    /// One AdamW step at learning rate `lr` over `params` (the trainable list this
    /// optimizer was made for). As in PyTorch, a parameter without a gradient this step is
    /// skipped (no decay, no moment update). A non-finite gradient norm skips the whole
    /// update on the GPU. Packed parameters with every gradient present take one AdamW
    /// dispatch; otherwise one per parameter that has a gradient.
    pub fn step(&mut self, params: &[&Param], grads: &Gradients, lr: f32) -> Result<StepReport> {
        if params.len() != self.moments.len() {
            return Err(Error::Config(format!(
                "Optimizer::step: {} parameters for an optimizer made for {}",
                params.len(),
                self.moments.len()
            )));
        }
        let sources: Vec<Option<&Tensor>> = params.iter().map(|p| grads.param(p)).collect();
        self.grads.gather(&sources)?;
        let gn = optim::grad_norm(&[&self.grads.whole], self.clip.unwrap_or(f32::MAX))?;
        self.steps += 1;
        let adam = AdamW { lr, ..self.hyper };
        let values: Vec<&Tensor> = params.iter().map(|p| &p.value).collect();
        let packed = Packed::of(&values).filter(|p| p.same_layout(&self.m));
        match packed {
            Some(p) if sources.iter().all(Option::is_some) => {
                let (g, m, v) = (&self.grads.whole, &self.m.whole, &self.v.whole);
                adam.step(self.steps, &[(&p.whole, g, m, v)], Some(&gn.scale))?
            }
            _ => {
                let live: Vec<_> = (0..params.len())
                    .filter(|&i| sources[i].is_some())
                    .map(|i| {
                        let (m, v) = &self.moments[i];
                        (values[i], &self.grads.parts[i], m, v)
                    })
                    .collect();
                adam.step(self.steps, &live, Some(&gn.scale))?
            }
        }
        Ok(StepReport {
            grad_norm: gn.norm,
            nonfinite: gn.nonfinite,
        })
    }
}

/// teacher = mu teacher + (1 - mu) online for every pair: one dispatch when both sides are
/// packed alike (a `Model`'s encoder and teacher), else one per pair.
pub fn ema(pairs: &[(&Param, &Param)], mu: f32) -> Result<()> {
    let t: Vec<&Tensor> = pairs.iter().map(|(t, _)| &t.value).collect();
    let o: Vec<&Tensor> = pairs.iter().map(|(_, o)| &o.value).collect();
    match (Packed::of(&t), Packed::of(&o)) {
        (Some(tp), Some(op)) if tp.same_layout(&op) => {
            optim::ema_update(&[&tp.whole], &[&op.whole], mu)
        }
        _ => optim::ema_update(&t, &o, mu),
    }
}
