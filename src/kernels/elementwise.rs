//! GELU (exact, with erf), ReLU, sigmoid, add, scale, fill and in-place axpy.
use super::same_shape;
use crate::device::Params;
use crate::device::{split_groups, BufSlice};
use crate::kernel;
use crate::tensor::Tensor;
use crate::Result;

kernel!(GELU_FWD, "elementwise", "gelu_forward", [Input, ReadWrite]);
kernel!(RELU_FWD, "elementwise", "relu_forward", [Input, ReadWrite]);
kernel!(
    SIGMOID_FWD,
    "elementwise",
    "sigmoid_forward",
    [Input, ReadWrite]
);
kernel!(
    SCALE_FWD,
    "elementwise",
    "scale_forward",
    [Input, ReadWrite]
);
kernel!(FILL, "elementwise", "fill", [Read, ReadWrite]);
kernel!(AXPY, "elementwise", "axpy_inplace", [Input, ReadWrite]);
kernel!(
    ADD_FWD,
    "elementwise",
    "add_forward",
    [Input, Input, ReadWrite]
);
kernel!(
    GELU_BWD,
    "elementwise",
    "gelu_backward",
    [Input, Input, ReadWrite]
);
kernel!(
    RELU_BWD,
    "elementwise",
    "relu_backward",
    [Input, Input, ReadWrite]
);
kernel!(
    SIGMOID_BWD,
    "elementwise",
    "sigmoid_backward",
    [Input, Input, ReadWrite]
);

/// Record an elementwise kernel over `n` elements with scalar `s`.
fn launch_quads(k: &'static crate::device::Kernel, n: usize, s: f32, tensors: &[&Tensor]) {
    super::launch_quads(k, n, Params::new().u(n).f(s), tensors);
}

fn unary(k: &'static crate::device::Kernel, x: &Tensor, s: f32) -> Result<Tensor> {
    let y = Tensor::empty(x.shape())?;
    launch_quads(k, x.numel(), s, &[x, &y]);
    Ok(y)
}

fn binary(
    k: &'static crate::device::Kernel,
    op: &'static str,
    a: &Tensor,
    b: &Tensor,
) -> Result<Tensor> {
    same_shape(op, a, b)?;
    let y = Tensor::empty(a.shape())?;
    launch_quads(k, a.numel(), 0.0, &[a, b, &y]);
    Ok(y)
}

/// A tensor filled with `value`, without a host upload (no flush mid-step).
pub fn full(shape: &[usize], value: f32) -> Result<Tensor> {
    let y = Tensor::empty(shape)?;
    let n = y.numel();
    let g = crate::device::gpu();
    g.dispatch(
        &FILL,
        &[],
        &Params::new().u(n).f(value),
        &[BufSlice::whole(&g.dummy), y.slice()],
        split_groups(n.div_ceil(4 * 256) as u32),
    );
    Ok(y)
}

pub fn gelu(x: &Tensor) -> Result<Tensor> {
    unary(&GELU_FWD, x, 0.0)
}
pub fn relu(x: &Tensor) -> Result<Tensor> {
    unary(&RELU_FWD, x, 0.0)
}
pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    unary(&SIGMOID_FWD, x, 0.0)
}
pub fn scale(x: &Tensor, s: f32) -> Result<Tensor> {
    unary(&SCALE_FWD, x, s)
}
pub fn add(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(&ADD_FWD, "add", a, b)
}
/// dx from the saved input `x` and upstream `dy`.
pub fn gelu_backward(x: &Tensor, dy: &Tensor) -> Result<Tensor> {
    binary(&GELU_BWD, "gelu_backward", x, dy)
}
pub fn relu_backward(x: &Tensor, dy: &Tensor) -> Result<Tensor> {
    binary(&RELU_BWD, "relu_backward", x, dy)
}
/// dx from the saved *output* `y` and upstream `dy`.
pub fn sigmoid_backward(y: &Tensor, dy: &Tensor) -> Result<Tensor> {
    binary(&SIGMOID_BWD, "sigmoid_backward", y, dy)
}
/// `acc += s * x`, in place.
pub fn axpy_inplace(acc: &Tensor, s: f32, x: &Tensor) -> Result<()> {
    same_shape("axpy_inplace", acc, x)?;
    launch_quads(&AXPY, x.numel(), s, &[x, acc]);
    Ok(())
}
