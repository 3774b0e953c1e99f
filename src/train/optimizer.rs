//! The optimizer step (docs/training.md#training) with PyTorch semantics: optional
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
/// where those sit in `Packed` buffers (a `Model`'s do: one, or a few when the model passes
/// the adapter's binding limit), so that the gradient norm and AdamW take a dispatch or two
/// per buffer per step instead of one per tensor.
pub struct Optimizer {
    pub hyper: AdamW,
    pub clip: Option<f32>,
    /// (m, v) per trainable parameter: views of the segments' buffers.
    pub moments: Vec<(Tensor, Tensor)>,
    /// Steps taken (AdamW's t after the next step is `steps + 1`).
    pub steps: u32,
    segments: Vec<Segment>,
}

/// The moments and gathered gradients of the parameters `range` (one packed buffer of
/// parameters, or all of them in their own buffers).
struct Segment {
    range: std::ops::Range<usize>,
    m: Packed,
    v: Packed,
    /// The step's gradients in the moments' layout (padding stays zero).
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
        // a run of parameters in one packed buffer keeps its layout; neighbouring unpacked
        // parameters (a tensor alone in its buffer counts as one) share a new one
        let mut runs: Vec<(std::ops::Range<usize>, Option<Packed>)> = Vec::new();
        for (range, packed) in Packed::segments(&values) {
            let packed = packed.filter(|_| range.len() > 1);
            match (runs.last_mut(), packed) {
                (Some((r, None)), None) => r.end = range.end,
                (_, p) => runs.push((range, p)),
            }
        }
        if runs.is_empty() {
            runs.push((0..0, None));
        }
        let mut segments = Vec::new();
        let mut moments = Vec::new();
        for (range, packed) in runs {
            let layout = match packed {
                Some(p) => p,
                None => {
                    let shapes: Vec<&[usize]> =
                        values[range.clone()].iter().map(|t| t.shape()).collect();
                    Packed::zeros(&shapes)?
                }
            };
            let (m, v, grads) = (
                layout.zeros_like()?,
                layout.zeros_like()?,
                layout.zeros_like()?,
            );
            moments.extend(m.parts.iter().cloned().zip(v.parts.iter().cloned()));
            segments.push(Segment { range, m, v, grads });
        }
        Ok(Optimizer {
            hyper: AdamW {
                lr: train.lr,
                beta1: train.beta1,
                beta2: train.beta2,
                eps: train.eps,
                weight_decay: train.weight_decay,
            },
            clip: train.grad_clip,
            moments,
            steps: 0,
            segments,
        })
    }

    /// One AdamW step at learning rate `lr` over `params` (the trainable list this
    /// optimizer was made for). As in PyTorch, a parameter without a gradient this step is
    /// skipped (no decay, no moment update). A non-finite gradient norm skips the whole
    /// update on the GPU. Packed parameters take one AdamW dispatch per run of neighbours
    /// that have a gradient; unpacked ones one per parameter that has one.
    pub fn step(&mut self, params: &[&Param], grads: &Gradients, lr: f32) -> Result<StepReport> {
        if params.len() != self.moments.len() {
            return Err(Error::Misuse(format!(
                "Optimizer::step: {} parameters for an optimizer made for {}",
                params.len(),
                self.moments.len()
            )));
        }
        let sources: Vec<Option<&Tensor>> = params.iter().map(|p| grads.param(p)).collect();
        for s in &self.segments {
            s.grads.gather(&sources[s.range.clone()])?;
        }
        let wholes: Vec<&Tensor> = self.segments.iter().map(|s| &s.grads.whole).collect();
        let gn = optim::grad_norm(&wholes, self.clip.unwrap_or(f32::MAX))?;
        self.steps += 1;
        let adam = AdamW { lr, ..self.hyper };
        let values: Vec<&Tensor> = params.iter().map(|p| &p.value).collect();
        // (param, grad, m, v) per dispatch: packed runs as views, or single tensors
        let mut updates: Vec<[Tensor; 4]> = Vec::new();
        for s in &self.segments {
            let r = s.range.clone();
            let live: Vec<bool> = sources[r.clone()].iter().map(Option::is_some).collect();
            match Packed::of(&values[r.clone()]).filter(|p| p.same_layout(&s.m)) {
                Some(p) => {
                    for run in p.live_ranges(&live) {
                        let view = |t: &Tensor| t.view(run.start, &[run.len()]);
                        updates.push([
                            view(&p.whole)?,
                            view(&s.grads.whole)?,
                            view(&s.m.whole)?,
                            view(&s.v.whole)?,
                        ]);
                    }
                }
                None => {
                    for (j, i) in r.enumerate().filter(|(j, _)| live[*j]) {
                        updates.push([
                            values[i].clone(),
                            s.grads.parts[j].clone(),
                            s.m.parts[j].clone(),
                            s.v.parts[j].clone(),
                        ]);
                    }
                }
            }
        }
        let refs: Vec<_> = updates.iter().map(|[p, g, m, v]| (p, g, m, v)).collect();
        adam.step(self.steps, &refs, Some(&gn.scale))?;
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
