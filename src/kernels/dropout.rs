//! Dropout (per element) and drop-path (per sample: a whole [T, D] block of sample b), both
//! with probability p and kept values scaled by 1/(1-p). The mask is regenerated from
//! (seed, step, unit index) by a counter-based hash (see shaders/dropout.wgsl), so backward
//! needs no saved mask and a step replays exactly. Use a distinct seed per layer (e.g. a hash
//! of the layer index) and the optimizer step as `step`.
//!
//! p = 0 is the identity and returns the input itself (shared storage, no dispatch).
use super::launch_1d_or_quads;
use crate::device::Params;
use crate::error::Error;
use crate::kernel;
use crate::tensor::{DType, Tensor};
use crate::Result;

kernel!(DROPOUT, "dropout", "dropout_apply", [Input, ReadWrite]);
kernel!(
    DROPOUT_TWICE,
    "dropout",
    "dropout_twice",
    [Input, ReadWrite]
);
kernel!(
    DROPOUT_RESIDUAL,
    "dropout",
    "dropout_residual",
    [Input, ReadWrite, Input]
);
// the three with four elements an invocation (n % 4 == 0)
kernel!(
    DROPOUT4,
    "dropout",
    "dropout_apply_quads",
    [Input, ReadWrite]
);
kernel!(
    DROPOUT_TWICE4,
    "dropout",
    "dropout_twice_quads",
    [Input, ReadWrite]
);
kernel!(
    DROPOUT_RESIDUAL4,
    "dropout",
    "dropout_residual_quads",
    [Input, ReadWrite, Input]
);

/// Mixed into the high seed word for drop-path, so a layer using one seed for both dropout
/// and drop-path gets independent masks.
pub const DROP_PATH_SALT: u32 = 0x9E37_79B9;

/// The hash threshold: a unit is kept iff its hash >= round(p * 2^32).
pub fn keep_threshold(p: f32) -> u32 {
    (p as f64 * 4294967296.0).round().min(u32::MAX as f64) as u32
}

fn check_p(op: &'static str, p: f32) -> Result<()> {
    if !(0.0..1.0).contains(&p) {
        return Err(Error::Misuse(format!("{op}: p = {p} must be in [0, 1)")));
    }
    Ok(())
}

/// y = x * keep(i / mask.per) / (1 - p).
fn apply(op: &'static str, x: &Tensor, mask: Mask, step: u32) -> Result<Tensor> {
    check_p(op, mask.p)?;
    x.expect_dtype(op, "input", DType::F32)?;
    if mask.p == 0.0 {
        return Ok(x.clone());
    }
    let y = Tensor::empty(x.shape())?;
    let n = x.numel();
    let params = mask.words(Params::new().u(n)).u(step as usize);
    launch_1d_or_quads(
        &DROPOUT,
        n.is_multiple_of(4).then_some(&DROPOUT4),
        n,
        params,
        &[x, &y],
    );
    Ok(y)
}

/// Element dropout: y[i] = x[i] / (1 - p) with probability 1 - p, else 0.
pub fn dropout(x: &Tensor, p: f32, seed: u64, step: u32) -> Result<Tensor> {
    apply("dropout", x, Mask::dropout(p, seed), step)
}

/// dx = dy * mask / (1 - p) with the mask of `dropout(.., p, seed, step)`.
pub fn dropout_backward(dy: &Tensor, p: f32, seed: u64, step: u32) -> Result<Tensor> {
    apply("dropout_backward", dy, Mask::dropout(p, seed), step)
}

/// Drop-path (stochastic depth) on x [B, ...]: sample b's whole block is kept and scaled by
/// 1/(1-p) with probability 1 - p, else zeroed. Apply to a residual branch before the add.
pub fn drop_path(x: &Tensor, p: f32, seed: u64, step: u32) -> Result<Tensor> {
    apply("drop_path", x, Mask::drop_path(p, seed, x.shape()), step)
}

/// dx = dy * keep(b) / (1 - p) with the per-sample mask of `drop_path(.., p, seed, step)`.
pub fn drop_path_backward(dy: &Tensor, p: f32, seed: u64, step: u32) -> Result<Tensor> {
    let mask = Mask::drop_path(p, seed, dy.shape());
    apply("drop_path_backward", dy, mask, step)
}

/// One mask of a residual branch: dropout (`per` = 1) or drop-path (`per` = a sample's
/// elements), probability `p`, from `seed` at `step` as `dropout` / `drop_path` take them.
#[derive(Clone, Copy, Debug)]
pub struct Mask {
    pub p: f32,
    pub seed: u64,
    pub per: usize,
    salt: u32,
}

impl Mask {
    /// `dropout(.., p, seed, ..)`'s mask.
    pub fn dropout(p: f32, seed: u64) -> Mask {
        Mask {
            p,
            seed,
            per: 1,
            salt: 0,
        }
    }

    /// `drop_path(.., p, seed, ..)`'s mask on tensors of `shape`.
    pub fn drop_path(p: f32, seed: u64, shape: &[usize]) -> Mask {
        let n: usize = shape.iter().product();
        Mask {
            p,
            seed,
            per: n / shape.first().copied().unwrap_or(1).max(1),
            salt: DROP_PATH_SALT,
        }
    }

    /// per, threshold, scale, key0, key1 (a mask with p = 0 keeps everything, times 1).
    fn words(&self, params: Params) -> Params {
        let (threshold, scale) = if self.p == 0.0 {
            (0, 1.0)
        } else {
            (keep_threshold(self.p), 1.0 / (1.0 - self.p))
        };
        params
            .u(self.per.max(1))
            .u(threshold as usize)
            .f(scale)
            .u(self.seed as u32 as usize)
            .u(((self.seed >> 32) as u32 ^ self.salt) as usize)
    }
}

fn twice(
    op: &'static str,
    h: &Tensor,
    res: Option<&Tensor>,
    masks: [Mask; 2],
    step: u32,
) -> Result<Tensor> {
    h.expect_dtype(op, "input", DType::F32)?;
    for m in &masks {
        check_p(op, m.p)?;
    }
    if let Some(r) = res {
        super::same_shape(op, r, h)?;
    }
    let y = Tensor::empty(h.shape())?;
    let n = h.numel();
    let params = masks[1].words(masks[0].words(Params::new().u(n).u(step as usize)));
    let quads = n.is_multiple_of(4);
    match res {
        Some(r) => {
            let k4 = quads.then_some(&DROPOUT_RESIDUAL4);
            launch_1d_or_quads(&DROPOUT_RESIDUAL, k4, n, params, &[h, &y, r])
        }
        None => {
            let k4 = quads.then_some(&DROPOUT_TWICE4);
            launch_1d_or_quads(&DROPOUT_TWICE, k4, n, params, &[h, &y])
        }
    }
    Ok(y)
}

/// A residual branch in one pass: y = x + drop_path(dropout(h)) with `dropout`'s and
/// `drop_path`'s masks (either p may be 0), the composed ops' bits.
pub fn residual_branch(
    x: &Tensor,
    h: &Tensor,
    dropout: Mask,
    drop_path: Mask,
    step: u32,
) -> Result<Tensor> {
    twice("residual_branch", h, Some(x), [dropout, drop_path], step)
}

/// The branch's gradient dh = dropout_backward(drop_path_backward(dy)); x's is dy itself.
pub fn residual_branch_backward(
    dy: &Tensor,
    dropout: Mask,
    drop_path: Mask,
    step: u32,
) -> Result<Tensor> {
    twice(
        "residual_branch_backward",
        dy,
        None,
        [drop_path, dropout],
        step,
    )
}
