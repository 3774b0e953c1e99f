//! Every shader variant the host can request: each kernel with each set of defines its
//! wrapper can compile it with, under given tunings and attention head dims. The wrappers
//! build their defines with the same functions (`launch_defines`, the matmul's and the fused
//! attention's), so this list and the dispatches agree; kernels_tests/shader_variants.rs
//! validates every entry with naga and translates it for each backend.
use super::{dropout, elementwise, layernorm, loss, optim, patch_embed, reduce, softmax, tokens};
use crate::device::{Access, Kernel, Tuning, Variant};

/// The kernels their wrappers record through `launch` without defines of their own.
const PLAIN: &[&Kernel] = &[
    &dropout::DROPOUT,
    &dropout::DROPOUT_TWICE,
    &dropout::DROPOUT_RESIDUAL,
    &dropout::DROPOUT4,
    &dropout::DROPOUT_TWICE4,
    &dropout::DROPOUT_RESIDUAL4,
    &elementwise::GELU_FWD,
    &elementwise::RELU_FWD,
    &elementwise::SIGMOID_FWD,
    &elementwise::SCALE_FWD,
    &elementwise::AXPY,
    &elementwise::ADD_FWD,
    &elementwise::GELU_BWD,
    &elementwise::RELU_BWD,
    &elementwise::SIGMOID_BWD,
    &layernorm::LN_FWD,
    &layernorm::LN_BWD_X,
    &layernorm::LN_FWD_WG,
    &layernorm::LN_BWD_X_WG,
    &layernorm::LN_BWD_P1,
    &layernorm::LN_BWD_P1Q,
    &loss::L1_PARTIAL,
    &loss::L1_BWD,
    &loss::BCE_PARTIAL,
    &loss::BCE_BWD,
    &loss::WMEAN_FINISH,
    &loss::WTA_FWD,
    &loss::WTA_BWD,
    &loss::XENT_FWD,
    &loss::XENT_BWD,
    &optim::ADAMW,
    &optim::EMA,
    &optim::SCALE_BY,
    &patch_embed::IM2COL,
    &patch_embed::COL2IM,
    &patch_embed::NORMALIZE,
    &patch_embed::NORMALIZE_COLS,
    &patch_embed::NORMALIZE_COLS_QUADS,
    &reduce::SUM_PARTIAL,
    &reduce::SUMSQ_PARTIAL,
    &reduce::NORM_FINALIZE,
    &reduce::FLAG_NONFINITE,
    &reduce::ROWS_SUM,
    &reduce::COLS_SUM,
    &softmax::SOFTMAX_FWD,
    &softmax::SOFTMAX_BWD,
    &tokens::CONCAT_PLACE,
    &tokens::CONCAT_ONE,
    &tokens::CONCAT_ONE4,
    &tokens::SLICE_SUM,
    &tokens::SLICE_SUM4,
    &tokens::SLICE_BWD,
    &tokens::SLICE_BWD4,
    &tokens::ADD_POS,
    &tokens::ADD_POS4,
    &tokens::MASK_FWD,
    &tokens::MASK_FWD4,
    &tokens::MASK_BWD,
    &tokens::MASK_BWD4,
    &tokens::LS_FWD,
    &tokens::LS_BWD,
    &tokens::GATHER_FWD,
    &tokens::GATHER_FWD4,
    &tokens::GATHER_LINK,
    &tokens::GATHER_SCATTER,
    &tokens::GATHER_SCATTER4,
];

/// The kernels their wrappers record through `dispatch` with no defines at all.
const NO_DEFINES: &[&Kernel] = &[&elementwise::FILL, &layernorm::LN_BWD_P2];

/// Every variant under each of `tunings` (matmul tiles and workgroups, attention tiles),
/// both input modes (textures and storage buffers, whatever a tuning's default: `NTR_TEXTURES`
/// overrides it) and the attention head dims `head_dims`, without duplicates.
pub fn variants(tunings: &[Tuning], head_dims: &[usize]) -> Vec<Variant> {
    let mut out = Vec::new();
    for &k in PLAIN {
        // TEX = 1 only where the kernel has inputs to read through textures (`launch`)
        let has_inputs = k.bindings.contains(&Access::Input);
        for tex in [false, true] {
            if !tex || has_inputs {
                out.push(Variant::new(k, super::launch_defines(&[], tex)));
            }
        }
    }
    for &k in NO_DEFINES {
        out.push(Variant::new(k, Vec::new()));
    }
    for t in tunings {
        super::matmul::variants(t, &mut out);
        super::attention::variants(t, head_dims, &mut out);
    }
    let mut seen = std::collections::HashSet::new();
    out.retain(|v| seen.insert(v.name()));
    out
}

/// Every variant under `tuning`, for every head dim up to the largest: what the host can
/// request on a device with that tuning.
pub fn every_variant(tuning: Tuning) -> Vec<Variant> {
    let head_dims: Vec<usize> = (1..=super::attention::MAX_HEAD_DIM).collect();
    variants(&[tuning], &head_dims)
}

/// Start the device's warm start for processes of kind `kind` (`Gpu::warm_start`), with
/// `every_variant` of the device's tuning as the names it may compile.
pub fn warm_start(gpu: &'static crate::device::Gpu, kind: &str) {
    let tuning = gpu.tuning;
    gpu.warm_start(kind, move || every_variant(tuning));
}
