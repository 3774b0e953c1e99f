//! Numerically stable softmax over the last axis, and its backward.
use super::same_shape;
use crate::device::{split_groups, Params};
use crate::error::shape_err;
use crate::kernel;
use crate::tensor::Tensor;
use crate::Result;

kernel!(
    SOFTMAX_FWD,
    "softmax",
    "softmax_forward",
    [Input, ReadWrite]
);
kernel!(
    SOFTMAX_BWD,
    "softmax",
    "softmax_backward",
    [Input, Input, ReadWrite]
);

fn launch(k: &'static crate::device::Kernel, rows: usize, cols: usize, tensors: &[&Tensor]) {
    let params = Params::new().u(rows).u(cols);
    super::launch(k, &[], &params, tensors, split_groups(rows as u32));
}

/// y = softmax(x) along the last axis (any rank >= 1).
pub fn softmax(x: &Tensor) -> Result<Tensor> {
    if x.rank() == 0 {
        return shape_err("softmax", "input must have at least one axis, got []");
    }
    x.expect("softmax", "input", x.shape())?;
    let y = Tensor::empty(x.shape())?;
    if x.numel() > 0 {
        launch(&SOFTMAX_FWD, x.rows(), x.last_dim(), &[x, &y]);
    }
    Ok(y)
}

/// dx = y * (dy - sum(dy * y)) from the saved output `y` and upstream `dy`.
pub fn softmax_backward(y: &Tensor, dy: &Tensor) -> Result<Tensor> {
    if y.rank() == 0 {
        return shape_err(
            "softmax_backward",
            "output must have at least one axis, got []",
        );
    }
    y.expect("softmax_backward", "saved output", y.shape())?;
    same_shape("softmax_backward", y, dy)?;
    let dx = Tensor::empty(y.shape())?;
    if y.numel() > 0 {
        launch(&SOFTMAX_BWD, y.rows(), y.last_dim(), &[y, dy, &dx]);
    }
    Ok(dx)
}
