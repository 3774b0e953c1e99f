//! The optimizer step: AdamW (PyTorch semantics), EMA of a parameter set (NTR's teacher),
//! and global gradient-norm clipping with a non-finite flag, all without host readback.
//!
//! A step, after backward: `let gn = grad_norm(&grads, max_norm)?`,
//! `flag_nonfinite(&gn.nonfinite, &loss)?`, `adam.step(t, &params, Some(&gn.scale))?`
//! (clipping folded into AdamW; a step with NaN/Inf gradients is skipped on the GPU), then
//! one readback of loss, `gn.norm` and `gn.nonfinite` for the log. `clip_grad_norm` instead
//! scales the gradients in place (then step with `None`; it does not skip bad steps).
use super::reduce::{
    dispatch_groups, ChunkParams, CHUNK, FLAG_NONFINITE, NORM_FINALIZE, SUMSQ_PARTIAL,
};
use super::{launch_quads, texture_ok};
use crate::device::Params;
use crate::error::{shape_err, Error};
use crate::kernel;
use crate::tensor::{DType, Tensor};
use crate::Result;

kernel!(
    ADAMW,
    "optim",
    "adamw_step",
    [ReadWrite, Input, ReadWrite, ReadWrite, Read, Input, Input, Input],
    in_place
);
kernel!(
    EMA,
    "optim",
    "ema_update",
    [ReadWrite, Input, Read, Read, Read, Input],
    in_place
);
kernel!(SCALE_BY, "optim", "scale_by_inplace", [ReadWrite, Read]);

/// AdamW hyper-parameters; `lr` may change every step (schedule it on the host).
#[derive(Clone, Copy, Debug)]
pub struct AdamW {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub weight_decay: f32,
}

impl Default for AdamW {
    /// PyTorch's defaults.
    fn default() -> Self {
        AdamW {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-2,
        }
    }
}

fn scalar_f32(op: &'static str, what: &str, t: &Tensor) -> Result<()> {
    t.expect(op, what, &[1])
}

impl AdamW {
    /// One in-place update of every (param, grad, m, v) at step `t` (1 on the first step).
    /// With `grad_scale` ([1], e.g. `GradNorm::scale`) the gradients are multiplied by it
    /// on the GPU; a non-finite grad_scale leaves everything untouched (skipped step).
    pub fn step(
        &self,
        t: u32,
        params: &[(&Tensor, &Tensor, &Tensor, &Tensor)],
        grad_scale: Option<&Tensor>,
    ) -> Result<()> {
        const OP: &str = "AdamW::step";
        if t == 0 {
            return Err(Error::Misuse(format!("{OP}: step t starts at 1, got 0")));
        }
        if let Some(s) = grad_scale {
            scalar_f32(OP, "grad_scale", s)?;
        }
        for (i, (p, g, m, v)) in params.iter().enumerate() {
            p.expect_dtype(OP, &format!("param {i}"), DType::F32)?;
            g.expect(OP, &format!("grad {i}"), p.shape())?;
            m.expect(OP, &format!("m {i}"), p.shape())?;
            v.expect(OP, &format!("v {i}"), p.shape())?;
        }
        let (b1, b2) = (self.beta1 as f64, self.beta2 as f64);
        let bc1 = 1.0 - b1.powi(t as i32);
        let bc2 = 1.0 - b2.powi(t as i32);
        let lr = self.lr as f64;
        let words = |n: usize| {
            Params::new()
                .u(n)
                .f((1.0 - lr * self.weight_decay as f64) as f32)
                .f(self.beta1)
                .f((1.0 - b1) as f32)
                .f(self.beta2)
                .f((1.0 - b2) as f32)
                .f((lr / bc1) as f32)
                .f(bc2.sqrt() as f32)
                .f(self.eps)
                .u(grad_scale.is_some() as usize)
        };
        for (p, g, m, v) in params {
            let n = p.numel();
            let scale = grad_scale.unwrap_or(g); // not read without a scale
                                                 // old values from texture copies where inputs are textures (all four have one
                                                 // size, so `launch` decides the same for them as for g alone)
            let [pi, mi, vi] = if texture_ok(g) { [*p, *m, *v] } else { [*g; 3] };
            launch_quads(&ADAMW, n, words(n), &[p, g, m, v, scale, pi, mi, vi]);
        }
        Ok(())
    }
}

/// teacher = mu * teacher + (1 - mu) * online for every pair, in place.
pub fn ema_update(teacher: &[&Tensor], online: &[&Tensor], mu: f32) -> Result<()> {
    const OP: &str = "ema_update";
    if teacher.len() != online.len() {
        return shape_err(
            OP,
            format!(
                "{} teacher tensors for {} online tensors",
                teacher.len(),
                online.len()
            ),
        );
    }
    if !(0.0..=1.0).contains(&mu) {
        return Err(Error::Misuse(format!(
            "{OP}: mu must be in [0, 1], got {mu}"
        )));
    }
    for (i, (t, o)) in teacher.iter().zip(online).enumerate() {
        t.expect_dtype(OP, &format!("teacher {i}"), DType::F32)?;
        o.expect(OP, &format!("online {i}"), t.shape())?;
    }
    let one_minus = (1.0 - mu as f64) as f32;
    for (t, o) in teacher.iter().zip(online) {
        let n = t.numel();
        // teacher's old values from a texture copy where inputs are textures (same size)
        let ti = if texture_ok(o) { *t } else { *o };
        let p = Params::new().u(n).f(mu).f(one_minus);
        launch_quads(&EMA, n, p, &[t, o, o, o, o, ti]);
    }
    Ok(())
}

/// Global gradient norm of a list of tensors, all on the GPU.
#[derive(Debug)]
pub struct GradNorm {
    /// sqrt of the sum of squares over all gradients, [1].
    pub norm: Tensor,
    /// min(1, max_norm / (norm + 1e-6)), [1]; NaN when `nonfinite` is set, so that
    /// `AdamW::step` with this scale skips the step.
    pub scale: Tensor,
    /// u32 [1]: 1 when any gradient element is NaN/Inf (OR in more with `flag_nonfinite`).
    pub nonfinite: Tensor,
}

/// Norm, clip factor and non-finite flag of `grads`, without changing them: one dispatch per
/// tensor (per-chunk partials into one buffer) plus one to finish. The flag tensor is
/// created with an upload, which submits the commands recorded so far.
pub fn grad_norm(grads: &[&Tensor], max_norm: f32) -> Result<GradNorm> {
    const OP: &str = "grad_norm";
    if !(max_norm > 0.0 && max_norm.is_finite()) {
        return Err(Error::Misuse(format!(
            "{OP}: max_norm must be positive, got {max_norm}"
        )));
    }
    for (i, g) in grads.iter().enumerate() {
        g.expect_dtype(OP, &format!("grad {i}"), DType::F32)?;
    }
    let groups: Vec<usize> = grads.iter().map(|g| g.numel().div_ceil(CHUNK)).collect();
    let total: usize = groups.iter().sum();
    // [sums of squares | flags], one slot each per chunk
    let partials = Tensor::empty(&[2 * total.max(1)])?;
    let mut offset = 0;
    for (g, &count) in grads.iter().zip(&groups) {
        if count == 0 {
            continue;
        }
        let mut p = ChunkParams::new(g.numel(), CHUNK, 1.0);
        p.out_offset = offset;
        p.flag_offset = total;
        dispatch_groups(&SUMSQ_PARTIAL, &p.params(), &[g, &partials], count);
        offset += count;
    }
    let norm = Tensor::empty(&[1])?;
    let scale = Tensor::empty(&[1])?;
    // zeroed in order with the recorded work: an upload would force a submit mid-step
    let nonfinite = Tensor::empty_u32(&[1])?;
    nonfinite.fill_zero();
    let mut p = ChunkParams::new(total, total, 1.0);
    p.flag_offset = total;
    p.max_norm = max_norm;
    let bufs = [&partials, &norm, &scale, &nonfinite];
    dispatch_groups(&NORM_FINALIZE, &p.params(), &bufs, 1);
    Ok(GradNorm {
        norm,
        scale,
        nonfinite,
    })
}

/// `grad_norm`, then every gradient multiplied in place by the clip factor.
pub fn clip_grad_norm(grads: &[&Tensor], max_norm: f32) -> Result<GradNorm> {
    let gn = grad_norm(grads, max_norm)?;
    for g in grads {
        scale_by_inplace(g, &gn.scale)?;
    }
    Ok(gn)
}

/// x *= s[0] in place, s a [1] GPU tensor.
pub fn scale_by_inplace(x: &Tensor, s: &Tensor) -> Result<()> {
    const OP: &str = "scale_by_inplace";
    x.expect_dtype(OP, "x", DType::F32)?;
    scalar_f32(OP, "scale", s)?;
    let n = x.numel();
    launch_quads(&SCALE_BY, n, Params::new().u(n), &[x, s]);
    Ok(())
}

/// flag[0] = 1 when `x` (a loss, or any small tensor) holds a NaN/Inf; otherwise unchanged.
pub fn flag_nonfinite(flag: &Tensor, x: &Tensor) -> Result<()> {
    const OP: &str = "flag_nonfinite";
    flag.expect_dtype(OP, "flag", DType::U32)?;
    if flag.shape() != [1] {
        return shape_err(
            OP,
            format!("flag has shape {:?}, expected [1]", flag.shape()),
        );
    }
    x.expect_dtype(OP, "x", DType::F32)?;
    let p = ChunkParams::new(x.numel(), x.numel(), 1.0).params();
    dispatch_groups(&FLAG_NONFINITE, &p, &[x, flag], 1);
    Ok(())
}
