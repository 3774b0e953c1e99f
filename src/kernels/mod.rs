//! Thin host wrappers over the WGSL kernels in `shaders/`, one module per op family.
//! Each wrapper checks shapes (errors name the op and the shapes), allocates its output from
//! the pool and records one or a few dispatches; nothing waits for the GPU.
pub mod attention;
mod attention_scores;
pub mod dropout;
pub mod elementwise;
pub mod layernorm;
pub mod loss;
pub mod matmul;
pub mod optim;
pub mod patch_embed;
pub mod reduce;
pub mod softmax;
pub mod tokens;

use crate::device::{gpu, split_groups, Kernel, Params};
use crate::tensor::Tensor;

/// Record `k` over `n` elements with 256-wide workgroups (the elementwise convention).
pub(crate) fn launch_1d(k: &'static Kernel, n: usize, params: Params, buffers: &[&Tensor]) {
    let bufs: Vec<&wgpu::Buffer> = buffers.iter().map(|t| t.buffer()).collect();
    gpu().dispatch(k, &[], &params, &bufs, split_groups(n.div_ceil(256) as u32));
}

/// Error unless `a` and `b` have the same shape.
pub(crate) fn same_shape(op: &'static str, a: &Tensor, b: &Tensor) -> crate::Result<()> {
    b.expect(op, "second operand", a.shape())
}
