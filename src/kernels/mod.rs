//! Thin host wrappers over the WGSL kernels in `shaders/`, one module per op family.
//! Each wrapper checks shapes (errors name the op and the shapes), allocates its output from
//! the pool and records one or a few dispatches; nothing waits for the GPU.
pub mod attention;
pub mod dropout;
pub mod elementwise;
pub mod layernorm;
pub mod linear;
pub mod loss;
pub mod matmul;
pub mod optim;
pub mod patch_embed;
pub mod reduce;
pub mod softmax;
pub mod tokens;
pub mod variants;

use crate::device::FLAT_TEXELS;
use crate::device::{gpu, split_groups, Access, Kernel, Params, PooledTexture, Resource, Work};
use crate::tensor::Tensor;

/// Whether this adapter reads kernel inputs through textures (`Tuning::textures`) and `t`
/// fits a flat texture copy.
pub(crate) fn texture_ok(t: &Tensor) -> bool {
    let g = gpu();
    let n = t.numel();
    let rows = (n / 4).div_ceil(FLAT_TEXELS as usize).next_power_of_two();
    g.tuning.textures
        && n.is_multiple_of(4)
        && n > 0
        && rows <= g.limits.max_texture_dimension_2d as usize
}

/// A flat texture copy of `t` (`Gpu::buffer_to_texture`) when `texture_ok`.
pub(crate) fn texture_copy(t: &Tensor) -> Option<PooledTexture> {
    texture_ok(t).then(|| gpu().buffer_to_texture(t.slice(), t.numel()))
}

/// Record `k` with `tensors` bound in order (binding 1..). Its `Access::Input` tensors are
/// read through texture copies (define TEX = 1) when every one of them can be, else from
/// their buffers (TEX = 0); `defines` come first.
pub(crate) fn launch(
    k: &'static Kernel,
    defines: &[(&'static str, u32)],
    params: &Params,
    tensors: &[&Tensor],
    groups: [u32; 3],
) {
    let inputs: Vec<&Tensor> = (0..tensors.len())
        .filter(|&i| k.bindings[i] == Access::Input)
        .map(|i| tensors[i])
        .collect();
    let tex = !inputs.is_empty() && inputs.iter().all(|t| texture_ok(t));
    // one copy per buffer (an op may read one tensor twice)
    let mut copies: Vec<(&Tensor, PooledTexture)> = Vec::new();
    if tex {
        for t in inputs {
            if !copies.iter().any(|(c, _)| c.same_storage(t)) {
                copies.push((t, gpu().buffer_to_texture(t.slice(), t.numel())));
            }
        }
    }
    let res: Vec<Resource> = tensors
        .iter()
        .zip(k.bindings)
        .map(
            |(t, a)| match copies.iter().find(|(c, _)| c.same_storage(t)) {
                Some((_, copy)) if *a == Access::Input => Resource::Texture(copy.view()),
                _ => Resource::Buffer(t.slice()),
            },
        )
        .collect();
    // for profiles: the first tensor's shape and the bytes of every bound tensor
    gpu().note_default(|| Work {
        shape: format!("{:?}", tensors.first().map_or(&[][..], |t| t.shape())),
        flops: 0.0,
        bytes: tensors.iter().map(|t| 4.0 * t.numel() as f64).sum(),
    });
    gpu().dispatch_resources(k, &launch_defines(defines, tex), params, &res, groups);
}

/// The defines `launch` compiles a kernel with: `defines`, then TEX (1: the `Access::Input`
/// tensors are read through texture copies) and TEXW.
pub(crate) fn launch_defines(
    defines: &[(&'static str, u32)],
    tex: bool,
) -> Vec<(&'static str, u32)> {
    let mut defs = defines.to_vec();
    defs.push(("TEX", tex as u32));
    defs.push(("TEXW", FLAT_TEXELS));
    defs
}

/// Record `k` over `n` elements with 256-wide workgroups (the elementwise convention).
pub(crate) fn launch_1d(k: &'static Kernel, n: usize, params: Params, tensors: &[&Tensor]) {
    launch(
        k,
        &[],
        &params,
        tensors,
        split_groups(n.div_ceil(256) as u32),
    );
}

/// Record `k` over `n` elements with one invocation per 4 of them (elements 4 q .. 4 q + 3,
/// read with `NAME_quad`) in 256-wide workgroups.
pub(crate) fn launch_quads(k: &'static Kernel, n: usize, params: Params, tensors: &[&Tensor]) {
    launch(
        k,
        &[],
        &params,
        tensors,
        split_groups(n.div_ceil(4 * 256) as u32),
    );
}

/// Record `k` one element an invocation (`launch_1d`), or its `_quads` twin four elements an
/// invocation (`launch_quads`) where the caller's shape allows one (`quads`: D or n a multiple
/// of 4): on CPU adapters a scalar input read costs a whole texel.
pub(crate) fn launch_1d_or_quads(
    k: &'static Kernel,
    quads: Option<&'static Kernel>,
    n: usize,
    params: Params,
    tensors: &[&Tensor],
) {
    match quads {
        Some(k4) => launch_quads(k4, n, params, tensors),
        None => launch_1d(k, n, params, tensors),
    }
}

/// Error unless `a` and `b` have the same shape.
pub(crate) fn same_shape(op: &'static str, a: &Tensor, b: &Tensor) -> crate::Result<()> {
    b.expect(op, "second operand", a.shape())
}
