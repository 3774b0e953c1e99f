//! Losses, each a forward into a [1] GPU scalar and a backward that takes the upstream
//! gradient as a [1] GPU tensor (so an autodiff tape composes them without readback):
//! L1 (mean |pred - target|, NTR's L_rec), BCE-with-logits with soft targets, and the
//! planner's winner-takes-all min-L1 over trajectory proposals. Targets get no gradient.
//! A weighted L1 or BCE is the weighted mean, sum w term / sum w (the weight sum taken on the
//! GPU), so elements of weight 0 do not lower it.
use super::reduce::{dispatch_groups, reduce_to_scalar, sum_partials_into};
use super::{launch_1d, launch_quads};
use crate::device::{Kernel, Params};
use crate::error::shape_err;
use crate::kernel;
use crate::tensor::{DType, Tensor};
use crate::Result;

kernel!(
    L1_PARTIAL,
    "loss",
    "l1_partial",
    [Input, Input, Input, ReadWrite]
);
kernel!(
    L1_BWD,
    "loss",
    "l1_backward",
    [Input, Input, Input, Read, ReadWrite]
);
kernel!(
    BCE_PARTIAL,
    "loss",
    "bce_partial",
    [Input, Input, Input, ReadWrite]
);
kernel!(
    BCE_BWD,
    "loss",
    "bce_backward",
    [Input, Input, Input, Read, ReadWrite]
);
kernel!(
    WMEAN_FINISH,
    "loss",
    "weighted_mean_finish",
    [Input, Input, Input, ReadWrite]
);
kernel!(
    WTA_FWD,
    "loss",
    "wta_forward",
    [Input, Input, ReadWrite, ReadWrite]
);
kernel!(
    WTA_BWD,
    "loss",
    "wta_backward",
    [Input, Input, Read, Read, ReadWrite]
);

kernel!(XENT_FWD, "loss", "xent_forward", [Input, Input, ReadWrite]);
kernel!(
    XENT_BWD,
    "loss",
    "xent_backward",
    [Input, Input, Read, ReadWrite]
);

/// Check pred/target/weight/dloss of an elementwise loss; returns n = pred.numel().
fn check_elementwise(
    op: &'static str,
    pred: &Tensor,
    target: &Tensor,
    weight: Option<&Tensor>,
    dloss: Option<&Tensor>,
) -> Result<usize> {
    pred.expect_dtype(op, "prediction", DType::F32)?;
    target.expect(op, "target", pred.shape())?;
    if let Some(w) = weight {
        w.expect(op, "weight", pred.shape())?;
    }
    if let Some(d) = dloss {
        d.expect(op, "upstream gradient", &[1])?;
    }
    if pred.numel() == 0 {
        return shape_err(op, format!("mean over an empty tensor {:?}", pred.shape()));
    }
    Ok(pred.numel())
}

fn inv(n: usize) -> f32 {
    (1.0 / n as f64) as f32
}

/// out[0] = scale * num[0] / den[0], or scale * num[0] when den[0] is 0, on the GPU.
fn finish_mean(num: &Tensor, den: &Tensor, scale: f32) -> Result<Tensor> {
    let out = Tensor::empty(&[1])?;
    let p = Params::new().u(1).u(1).f(scale).u(0);
    dispatch_groups(&WMEAN_FINISH, &p, &[num, den, den, &out], 1);
    Ok(out)
}

/// The mean of term(pred_i, target_i) as a [1] tensor: over all elements, or with a weight
/// sum_i w_i term_i / sum_i w_i (so a zero weight leaves an element out instead of counting it
/// as 0; every weight 0 gives 0, or NaN from a NaN term).
fn elementwise_forward(
    op: &'static str,
    k: &'static Kernel,
    pred: &Tensor,
    target: &Tensor,
    weight: Option<&Tensor>,
) -> Result<Tensor> {
    let n = check_elementwise(op, pred, target, weight, None)?;
    let params = |has_weight: usize| move |chunk, s| Params::new().u(n).u(chunk).f(s).u(has_weight);
    match weight {
        None => reduce_to_scalar(k, &[pred, target, target], n, inv(n), params(0)),
        Some(w) => {
            let num = reduce_to_scalar(k, &[pred, target, w], n, 1.0, params(1))?;
            finish_mean(&num, &super::reduce::sum(w)?, 1.0)
        }
    }
}

fn elementwise_backward(
    op: &'static str,
    k: &'static Kernel,
    pred: &Tensor,
    target: &Tensor,
    weight: Option<&Tensor>,
    dloss: &Tensor,
) -> Result<Tensor> {
    let n = check_elementwise(op, pred, target, weight, Some(dloss))?;
    let grad = Tensor::empty(pred.shape())?;
    // the upstream gradient over the weight sum (on the GPU), or over n
    let per_weight;
    let (w, dl, scale) = match weight {
        None => (target, dloss, inv(n)), // target: not read when has_weight = 0
        Some(w) => {
            per_weight = finish_mean(dloss, &super::reduce::sum(w)?, 1.0)?;
            (w, &per_weight, 1.0)
        }
    };
    let p = Params::new()
        .u(n)
        .u(0)
        .f(scale)
        .u(weight.is_some() as usize);
    launch_quads(k, n, p, &[pred, target, w, dl, &grad]);
    Ok(grad)
}

/// mean |pred - target|, shape [1]: over all elements, or weighted, sum w |pred - target| /
/// sum w (a zero weight leaves an element out; every weight 0 gives 0).
pub fn l1_loss(pred: &Tensor, target: &Tensor, weight: Option<&Tensor>) -> Result<Tensor> {
    elementwise_forward("l1_loss", &L1_PARTIAL, pred, target, weight)
}

/// d loss / d pred = dloss * sign(pred - target) / n, or dloss * w * sign(pred - target) /
/// sum w with a weight; sign(0) = 0.
pub fn l1_loss_backward(
    pred: &Tensor,
    target: &Tensor,
    weight: Option<&Tensor>,
    dloss: &Tensor,
) -> Result<Tensor> {
    elementwise_backward("l1_loss_backward", &L1_BWD, pred, target, weight, dloss)
}

/// mean of max(x,0) - x t + log(1 + exp(-|x|)) for logits x and soft targets t in [0, 1]:
/// over all elements, or weighted, divided by the weight sum as `l1_loss`; finite for any
/// finite logits. Shape [1].
pub fn bce_with_logits(
    logits: &Tensor,
    targets: &Tensor,
    weight: Option<&Tensor>,
) -> Result<Tensor> {
    elementwise_forward("bce_with_logits", &BCE_PARTIAL, logits, targets, weight)
}

/// d loss / d logits = dloss * (sigmoid(x) - t) / n, or dloss * w * (sigmoid(x) - t) / sum w.
pub fn bce_with_logits_backward(
    logits: &Tensor,
    targets: &Tensor,
    weight: Option<&Tensor>,
    dloss: &Tensor,
) -> Result<Tensor> {
    let op = "bce_with_logits_backward";
    elementwise_backward(op, &BCE_BWD, logits, targets, weight, dloss)
}

/// Winner-takes-all result: the loss, and per sample the winning proposal and its L1.
#[derive(Debug)]
pub struct WtaLoss {
    /// mean over the batch of the per-sample minimum, [1].
    pub loss: Tensor,
    /// index of the winning proposal per sample (lowest index on ties), u32 [B].
    pub winner: Tensor,
    /// the winning proposal's L1 (averaged over T * C) per sample, [B].
    pub per_sample: Tensor,
}

/// (B, M, T * C) of pred [B, M, T, C] against target [B, T, C].
fn wta_dims(op: &'static str, pred: &Tensor, target: &Tensor) -> Result<(usize, usize, usize)> {
    pred.expect_dtype(op, "prediction", DType::F32)?;
    let [b, m, t, c] = *pred.shape() else {
        return shape_err(
            op,
            format!("prediction must be [B, M, T, C], got {:?}", pred.shape()),
        );
    };
    if b * m * t * c == 0 {
        return shape_err(op, format!("prediction {:?} is empty", pred.shape()));
    }
    target.expect(op, "target", &[b, t, c])?;
    Ok((b, m, t * c))
}

/// min over the M proposals of mean_{T,C} |pred[b, m] - target[b]|, averaged over B.
/// A sample whose proposals include a non-finite loss gets NaN (so the step gets flagged).
/// The winner tensor is created with an upload, which submits the commands recorded so far.
pub fn wta_l1_loss(pred: &Tensor, target: &Tensor) -> Result<WtaLoss> {
    let (b, m, per_mode) = wta_dims("wta_l1_loss", pred, target)?;
    let winner = Tensor::empty_u32(&[b])?;
    winner.fill_zero();
    let per_sample = Tensor::empty(&[b])?;
    let p = Params::new().u(b).u(m).u(per_mode).f(inv(per_mode));
    dispatch_groups(&WTA_FWD, &p, &[pred, target, &winner, &per_sample], b);
    let loss = Tensor::empty(&[1])?;
    sum_partials_into(&per_sample, b, inv(b), &loss);
    Ok(WtaLoss {
        loss,
        winner,
        per_sample,
    })
}

/// Gradient w.r.t. pred: dloss * sign(pred - target) / (B * T * C) on each sample's winning
/// proposal, zero on the others.
pub fn wta_l1_loss_backward(
    pred: &Tensor,
    target: &Tensor,
    winner: &Tensor,
    dloss: &Tensor,
) -> Result<Tensor> {
    const OP: &str = "wta_l1_loss_backward";
    let (b, m, per_mode) = wta_dims(OP, pred, target)?;
    winner.expect_dtype(OP, "winner", DType::U32)?;
    if winner.shape() != [b] {
        return shape_err(
            OP,
            format!("winner has shape {:?}, expected [{b}]", winner.shape()),
        );
    }
    dloss.expect(OP, "upstream gradient", &[1])?;
    let grad = Tensor::empty(pred.shape())?;
    let p = Params::new().u(b).u(m).u(per_mode).f(inv(b * per_mode));
    launch_1d(
        &WTA_BWD,
        pred.numel(),
        p,
        &[pred, target, winner, dloss, &grad],
    );
    Ok(grad)
}

/// (B, M) of logits [B, M] and targets of the same shape.
fn xent_dims(op: &'static str, logits: &Tensor, targets: &Tensor) -> Result<(usize, usize)> {
    logits.expect_dtype(op, "logits", DType::F32)?;
    let [b, m] = *logits.shape() else {
        return shape_err(
            op,
            format!("logits must be [B, M], got {:?}", logits.shape()),
        );
    };
    if b * m == 0 {
        return shape_err(op, format!("logits {:?} are empty", logits.shape()));
    }
    targets.expect(op, "targets", &[b, m])?;
    Ok((b, m))
}

/// Softmax cross-entropy with soft targets, [1]: the mean over the B rows of
/// -sum_m targets[b, m] log softmax(logits[b, .])_m (the imitation head's loss; targets
/// summing to 1 per row make it a cross-entropy between two distributions).
pub fn softmax_xent(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    let (b, m) = xent_dims("softmax_xent", logits, targets)?;
    let rows = Tensor::empty(&[b])?;
    let p = Params::new().u(b).u(m).u(1).f(1.0);
    launch_1d(&XENT_FWD, b, p, &[logits, targets, &rows]);
    let loss = Tensor::empty(&[1])?;
    sum_partials_into(&rows, b, inv(b), &loss);
    Ok(loss)
}

/// Gradient w.r.t. logits: dloss (sum_m y[b, m] softmax(logits[b, .]) - targets) / B.
pub fn softmax_xent_backward(logits: &Tensor, targets: &Tensor, dloss: &Tensor) -> Result<Tensor> {
    const OP: &str = "softmax_xent_backward";
    let (b, m) = xent_dims(OP, logits, targets)?;
    dloss.expect(OP, "upstream gradient", &[1])?;
    let grad = Tensor::empty(logits.shape())?;
    let p = Params::new().u(b).u(m).u(1).f(inv(b));
    launch_1d(&XENT_BWD, b * m, p, &[logits, targets, dloss, &grad]);
    Ok(grad)
}
