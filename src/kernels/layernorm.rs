//! LayerNorm over the last axis, with saved row statistics for the backward.
use super::launch;
use crate::device::{gpu, split_groups, Kernel, Params};
use crate::kernel;
use crate::tensor::Tensor;
use crate::Result;

kernel!(
    LN_FWD,
    "layernorm",
    "layernorm_forward",
    [Input, Input, Input, ReadWrite, ReadWrite, ReadWrite]
);
kernel!(
    LN_BWD_X,
    "layernorm",
    "layernorm_backward_input",
    [Input, Input, Read, Read, Input, ReadWrite]
);
// One workgroup per row (Tuning::ln_workgroup): the same bindings.
kernel!(
    LN_FWD_WG,
    "layernorm",
    "layernorm_forward_wg",
    [Input, Input, Input, ReadWrite, ReadWrite, ReadWrite]
);
kernel!(
    LN_BWD_X_WG,
    "layernorm",
    "layernorm_backward_input_wg",
    [Input, Input, Read, Read, Input, ReadWrite]
);
kernel!(
    LN_BWD_P1,
    "layernorm",
    "layernorm_backward_params_partial",
    [Input, Read, Read, Input, ReadWrite]
);
// Four columns an invocation (D % 4 == 0); the row statistics are inputs too.
kernel!(
    LN_BWD_P1Q,
    "layernorm",
    "layernorm_backward_params_partial_quads",
    [Input, Input, Input, Input, ReadWrite]
);
kernel!(
    LN_BWD_P2,
    "layernorm",
    "layernorm_backward_params_final",
    [Read, ReadWrite, ReadWrite]
);

const WG: u32 = 64;
const CHUNK: usize = 256;

/// What the backward needs: per-row mean and 1/std.
#[derive(Clone, Debug)]
pub struct LayerNormSaved {
    pub mean: Tensor,
    pub rstd: Tensor,
}

/// The row kernels of this tuning (plain, or one workgroup per row) and their groups.
fn row_kernels(rows: usize) -> (&'static Kernel, &'static Kernel, [u32; 3]) {
    match gpu().tuning.ln_workgroup {
        true => (&LN_FWD_WG, &LN_BWD_X_WG, split_groups(rows as u32)),
        false => (&LN_FWD, &LN_BWD_X, split_groups((rows as u32).div_ceil(WG))),
    }
}

/// y = LayerNorm(x) * gamma + beta over the last axis of `x`.
pub fn layernorm(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f32,
) -> Result<(Tensor, LayerNormSaved)> {
    let d = x.last_dim();
    gamma.expect("layernorm", "gamma", &[d])?;
    beta.expect("layernorm", "beta", &[d])?;
    let rows = x.rows();
    let y = Tensor::empty(x.shape())?;
    let saved = LayerNormSaved {
        mean: Tensor::empty(&[rows])?,
        rstd: Tensor::empty(&[rows])?,
    };
    let (fwd, _, groups) = row_kernels(rows);
    launch(
        fwd,
        &[],
        &Params::new().u(rows).u(d).f(eps),
        &[x, gamma, beta, &y, &saved.mean, &saved.rstd],
        groups,
    );
    Ok((y, saved))
}

/// dx for upstream `dy`.
pub fn layernorm_backward_input(
    x: &Tensor,
    gamma: &Tensor,
    saved: &LayerNormSaved,
    dy: &Tensor,
) -> Result<Tensor> {
    dy.expect("layernorm_backward", "dy", x.shape())?;
    let (rows, d) = (x.rows(), x.last_dim());
    let dx = Tensor::empty(x.shape())?;
    let (_, bwd, groups) = row_kernels(rows);
    launch(
        bwd,
        &[],
        &Params::new().u(rows).u(d).f(0.0).u(0).u(0),
        &[x, gamma, &saved.mean, &saved.rstd, dy, &dx],
        groups,
    );
    Ok(dx)
}

/// (dgamma, dbeta), added into `acc` when given.
pub fn layernorm_backward_params(
    x: &Tensor,
    saved: &LayerNormSaved,
    dy: &Tensor,
    acc: Option<(&Tensor, &Tensor)>,
) -> Result<(Tensor, Tensor)> {
    dy.expect("layernorm_backward", "dy", x.shape())?;
    let (rows, d) = (x.rows(), x.last_dim());
    let chunks = rows.div_ceil(CHUNK).max(1);
    let partial = Tensor::empty(&[chunks, 2, d])?;
    let g = gpu();
    let (stage1, groups) = match d % 4 {
        // 16 invocations a workgroup (the quads kernel's): a small D still spans cores
        0 => (&LN_BWD_P1Q, [(d as u32 / 4).div_ceil(16), chunks as u32, 1]),
        _ => (&LN_BWD_P1, [(d as u32).div_ceil(WG), chunks as u32, 1]),
    };
    launch(
        stage1,
        &[],
        &Params::new().u(rows).u(d).f(0.0).u(chunks),
        &[x, &saved.mean, &saved.rstd, dy, &partial],
        groups,
    );
    let (dgamma, dbeta) = match acc {
        Some((a, b)) => {
            a.expect("layernorm_backward", "dgamma accumulator", &[d])?;
            b.expect("layernorm_backward", "dbeta accumulator", &[d])?;
            (a.clone(), b.clone())
        }
        None => (Tensor::empty(&[d])?, Tensor::empty(&[d])?),
    };
    g.dispatch(
        &LN_BWD_P2,
        &[],
        &Params::new()
            .u(rows)
            .u(d)
            .f(0.0)
            .u(chunks)
            .u(acc.is_some() as usize),
        &[partial.slice(), dgamma.slice(), dbeta.slice()],
        [(d as u32).div_ceil(WG), 1, 1],
    );
    Ok((dgamma, dbeta))
}
