//! Token-axis ops on [B, T, D] tensors (B may be batch * views): concat (with parameters
//! broadcast over the batch), slice, gather by index with a deterministic scatter-add backward,
//! mask-token replacement, positional embedding on a token range, and LayerScale.
//!
//! Broadcast convention: an input of batch Bp (dividing B) is read by sample b as its sample
//! b % Bp, so batch 1 is one shared parameter and batch V is one per camera when samples are
//! laid out b = n * V + v. Its gradient sums the samples that read it, in increasing b.
//!
//! Ops whose gradient is the identity (`add_pos_embed_backward`'s dx) return `dy` itself
//! (shared storage, no copy): do not update it in place while `dy` is still needed.
use super::{launch_1d, launch_1d_or_quads};
use crate::device::{gpu, Kernel, Params};
use crate::error::shape_err;
use crate::kernel;
use crate::kernels::matmul::bias_backward;
use crate::tensor::{DType, Tensor};
use crate::Result;

kernel!(
    CONCAT_PLACE,
    "tokens",
    "concat_place",
    [Input, Input, Input, Input, ReadWrite]
);
// concat_place's bindings (parts 1..3 unused: the host binds part 0 there again)
kernel!(
    CONCAT_ONE,
    "tokens",
    "concat_one",
    [Input, Input, Input, Input, ReadWrite]
);
// concat_one and slice_sum with four elements an invocation (D % 4 == 0)
kernel!(
    CONCAT_ONE4,
    "tokens",
    "concat_one_quads",
    [Input, Input, Input, Input, ReadWrite]
);
kernel!(SLICE_SUM, "tokens", "slice_sum", [Input, ReadWrite]);
kernel!(SLICE_SUM4, "tokens", "slice_sum_quads", [Input, ReadWrite]);
kernel!(SLICE_BWD, "tokens", "slice_backward", [Input, ReadWrite]);
kernel!(
    SLICE_BWD4,
    "tokens",
    "slice_backward_quads",
    [Input, ReadWrite]
);
kernel!(ADD_POS, "tokens", "add_pos", [Input, Input, ReadWrite]);
// four elements an invocation where D % 4 == 0
kernel!(
    ADD_POS4,
    "tokens",
    "add_pos_quads",
    [Input, Input, ReadWrite]
);
kernel!(
    MASK_FWD4,
    "tokens",
    "mask_forward_quads",
    [Input, Read, Input, ReadWrite]
);
kernel!(
    MASK_FWD,
    "tokens",
    "mask_forward",
    [Input, Read, Input, ReadWrite]
);
kernel!(
    MASK_BWD,
    "tokens",
    "mask_backward",
    [Read, Input, ReadWrite, ReadWrite]
);
kernel!(
    MASK_BWD4,
    "tokens",
    "mask_backward_quads",
    [Read, Input, ReadWrite, ReadWrite]
);
kernel!(
    LS_FWD,
    "tokens",
    "layer_scale_forward",
    [Input, Input, ReadWrite]
);
kernel!(
    LS_BWD,
    "tokens",
    "layer_scale_backward",
    [Input, Input, Input, ReadWrite, ReadWrite]
);
kernel!(
    GATHER_FWD,
    "tokens",
    "gather_forward",
    [Input, Read, ReadWrite]
);
kernel!(GATHER_LINK, "tokens", "gather_link", [Read, ReadWrite]);
kernel!(
    GATHER_SCATTER,
    "tokens",
    "gather_scatter",
    [Input, Read, Read, ReadWrite]
);
// gather_forward and gather_scatter with four elements an invocation (D % 4 == 0)
kernel!(
    GATHER_FWD4,
    "tokens",
    "gather_forward_quads",
    [Input, Read, ReadWrite]
);
kernel!(
    GATHER_SCATTER4,
    "tokens",
    "gather_scatter_quads",
    [Input, Read, Read, ReadWrite]
);

/// Parts placed per concat dispatch (bindings: 4 inputs + the output).
const PARTS_PER_DISPATCH: usize = 4;
/// Rows per invocation in the fused backward column sums (partials then go to bias_backward).
const ROW_CHUNK: usize = 64;

/// (B, T, D) of a rank-3 f32 tensor.
fn btd(op: &'static str, what: &str, t: &Tensor) -> Result<(usize, usize, usize)> {
    t.expect_dtype(op, what, DType::F32)?;
    match *t.shape() {
        [b, n, d] => Ok((b, n, d)),
        ref s => shape_err(op, format!("{what} must be [B, T, D], got {s:?}")),
    }
}

/// Error unless `t` is u32 with exactly `shape`.
fn expect_u32(op: &'static str, what: &str, t: &Tensor, shape: &[usize]) -> Result<()> {
    t.expect_dtype(op, what, DType::U32)?;
    if t.shape() != shape {
        return shape_err(
            op,
            format!("{what} has shape {:?}, expected {shape:?}", t.shape()),
        );
    }
    Ok(())
}

/// Error unless `v` is an f32 vector of `d` channels: [D], [1, D] or [1, 1, D].
fn expect_channels(op: &'static str, what: &str, v: &Tensor, d: usize) -> Result<()> {
    v.expect_dtype(op, what, DType::F32)?;
    if v.numel() != d || v.last_dim() != d {
        return shape_err(
            op,
            format!("{what} has shape {:?}, expected [{d}]", v.shape()),
        );
    }
    Ok(())
}

/// Sum the [chunks, D] partials of a fused backward into [D] (fixed order).
fn sum_partials(partial: Tensor, d: usize) -> Result<Tensor> {
    if partial.rows() == 1 {
        partial.reshape(&[d])
    } else {
        bias_backward(&partial, None)
    }
}

/// out[bo, t, :] = sum_j src[j * b_out + bo, offset + t, :] for t < t_out, j < B / b_out.
fn slice_sum(src: &Tensor, offset: usize, t_out: usize, b_out: usize) -> Result<Tensor> {
    let (b, t_in, d) = (src.shape()[0], src.shape()[1], src.shape()[2]);
    let out = Tensor::empty(&[b_out, t_out, d])?;
    let n = out.numel();
    let params = Params::new()
        .u(n)
        .u(d)
        .u(t_out)
        .u(t_in)
        .u(offset)
        .u(b_out)
        .u(b / b_out.max(1));
    let quads = d.is_multiple_of(4).then_some(&SLICE_SUM4);
    launch_1d_or_quads(&SLICE_SUM, quads, n, params, &[src, &out]);
    Ok(out)
}

/// Copy `parts` (each [Bp, Tk, D], Bp dividing B) into `out` [B, T, D] from token `t_begin` on.
fn place(out: &Tensor, t_begin: usize, parts: &[&Tensor]) {
    let (b, t_out, d) = (out.shape()[0], out.shape()[1], out.shape()[2]);
    let one = concat_one(&gpu().tuning);
    let per_dispatch = if one { 1 } else { PARTS_PER_DISPATCH };
    let mut t0 = t_begin;
    for group in parts.chunks(per_dispatch) {
        let mut ends = [0usize; PARTS_PER_DISPATCH];
        let mut bps = [1usize; PARTS_PER_DISPATCH];
        let mut end = t0;
        for k in 0..PARTS_PER_DISPATCH {
            if let Some(p) = group.get(k) {
                end += p.shape()[1];
                bps[k] = p.shape()[0].max(1);
            }
            ends[k] = end;
        }
        let n = b * (end - t0) * d;
        let mut params = Params::new().u(n).u(d).u(t_out).u(t0);
        for e in ends {
            params = params.u(e);
        }
        for bp in bps {
            params = params.u(bp);
        }
        // Unused slots re-bind the first part (read-only, never read by the kernel).
        let bufs: Vec<&Tensor> = (0..PARTS_PER_DISPATCH)
            .map(|k| *group.get(k).unwrap_or(&group[0]))
            .chain(std::iter::once(out))
            .collect();
        match one {
            true => {
                let quads = d.is_multiple_of(4).then_some(&CONCAT_ONE4);
                launch_1d_or_quads(&CONCAT_ONE, quads, n, params, &bufs)
            }
            false => launch_1d(&CONCAT_PLACE, n, params, &bufs),
        }
        t0 = end;
    }
}

/// One part per concat dispatch (`concat_one`) where branches cost all their sides: the CPU
/// adapters, whose tuning reads inputs through textures.
pub(crate) fn concat_one(t: &crate::device::Tuning) -> bool {
    t.textures
}

/// Concatenate [Bk, Tk, D] inputs along the token axis into [B, sum Tk, D], B = max Bk; every
/// Bk must divide B (batch 1 or V: a broadcast parameter, see the module docs).
pub fn concat_tokens(parts: &[&Tensor]) -> Result<Tensor> {
    const OP: &str = "concat_tokens";
    if parts.is_empty() {
        return shape_err(OP, "no inputs");
    }
    let mut dims = Vec::with_capacity(parts.len());
    for (k, p) in parts.iter().enumerate() {
        dims.push(btd(OP, &format!("input {k}"), p)?);
    }
    let b = dims.iter().map(|x| x.0).max().unwrap_or(0);
    let d = dims[0].2;
    let shapes: Vec<&[usize]> = parts.iter().map(|p| p.shape()).collect();
    for &(bk, _, dk) in &dims {
        if dk != d || bk == 0 || b % bk != 0 {
            return shape_err(
                OP,
                format!(
                    "inputs {shapes:?} must share D and have batches dividing the largest ({b})"
                ),
            );
        }
    }
    let t: usize = dims.iter().map(|x| x.1).sum();
    let out = Tensor::empty(&[b, t, d])?;
    let nonempty: Vec<&Tensor> = parts.iter().copied().filter(|p| p.numel() > 0).collect();
    if !nonempty.is_empty() && out.numel() > 0 {
        place(&out, 0, &nonempty);
    }
    Ok(out)
}

/// Gradients of `concat_tokens` for inputs of (batch, tokens) `parts`: dy [B, T, D] split along
/// the tokens, each broadcast input's gradient summed over the samples that read it.
pub fn concat_tokens_backward(dy: &Tensor, parts: &[(usize, usize)]) -> Result<Vec<Tensor>> {
    let all = vec![true; parts.len()];
    Ok(concat_tokens_backward_needed(dy, parts, &all)?
        .into_iter()
        .map(|g| g.expect("asked for"))
        .collect())
}

/// `concat_tokens_backward` for only the inputs where `need` is set (None elsewhere).
pub fn concat_tokens_backward_needed(
    dy: &Tensor,
    parts: &[(usize, usize)],
    need: &[bool],
) -> Result<Vec<Option<Tensor>>> {
    const OP: &str = "concat_tokens_backward";
    let (b, t, _) = btd(OP, "dy", dy)?;
    let total: usize = parts.iter().map(|p| p.1).sum();
    if total != t || parts.iter().any(|&(bk, _)| bk == 0 || b % bk != 0) {
        return shape_err(
            OP,
            format!(
                "dy {:?} does not match input (batch, tokens) {parts:?}",
                dy.shape()
            ),
        );
    }
    let mut offset = 0;
    parts
        .iter()
        .zip(need)
        .map(|(&(bk, tk), &n)| {
            let g = n.then(|| slice_sum(dy, offset, tk, bk)).transpose();
            offset += tk;
            g
        })
        .collect()
}

/// x[:, start..end, :] as a new [B, end - start, D] tensor.
pub fn slice_tokens(x: &Tensor, start: usize, end: usize) -> Result<Tensor> {
    const OP: &str = "slice_tokens";
    let (b, t, d) = btd(OP, "x", x)?;
    if start > end || end > t {
        return shape_err(
            OP,
            format!("range {start}..{end} out of bounds for x {:?}", x.shape()),
        );
    }
    // one sample's tokens are contiguous: a view of them, no copy, where its start is aligned
    // (the decoder's cross-attention takes its q, k and v weights from the packed projection)
    let align = (gpu().view_align() / 4) as usize;
    if b == 1 && end > start && (start * d).is_multiple_of(align) {
        return x.view(start * d, &[1, end - start, d]);
    }
    slice_sum(x, start, end - start, b)
}

/// Gradient of `slice_tokens` on an input of `tokens` tokens: dy [B, S, D] placed at `start`
/// in zeros [B, tokens, D].
pub fn slice_tokens_backward(dy: &Tensor, tokens: usize, start: usize) -> Result<Tensor> {
    const OP: &str = "slice_tokens_backward";
    let (b, s, d) = btd(OP, "dy", dy)?;
    if start + s > tokens {
        return shape_err(
            OP,
            format!(
                "dy {:?} at token {start} does not fit {tokens} tokens",
                dy.shape()
            ),
        );
    }
    if dy.numel() == 0 {
        return Tensor::zeros(&[b, tokens, d]);
    }
    let dx = Tensor::empty(&[b, tokens, d])?;
    let n = dx.numel();
    let params = Params::new().u(n).u(d).u(tokens).u(s).u(start);
    let quads = d.is_multiple_of(4).then_some(&SLICE_BWD4);
    launch_1d_or_quads(&SLICE_BWD, quads, n, params, &[dy, &dx]);
    Ok(dx)
}

/// out[b, m, :] = x[b % Bx, idx[b, m], :] for x [Bx, T, D] (Bx = B or 1) and u32 idx [B, M].
/// An index >= T yields a zero row (indices are not checked on the host: that would need a
/// readback).
pub fn gather_tokens(x: &Tensor, idx: &Tensor) -> Result<Tensor> {
    gather_tokens_at(x, idx, 0)
}

/// `gather_tokens` of rows `idx + offset` (x's tokens from `offset` on, without a slice).
pub fn gather_tokens_at(x: &Tensor, idx: &Tensor, offset: usize) -> Result<Tensor> {
    const OP: &str = "gather_tokens";
    let (bx, t, d) = btd(OP, "x", x)?;
    let (b, m) = gather_dims(OP, idx, bx, x.shape())?;
    let out = Tensor::empty(&[b, m, d])?;
    let n = out.numel();
    let params = Params::new().u(n).u(d).u(m).u(t).u(bx).u(offset);
    let quads = d.is_multiple_of(4).then_some(&GATHER_FWD4);
    launch_1d_or_quads(&GATHER_FWD, quads, n, params, &[x, idx, &out]);
    Ok(out)
}

/// (B, M) of a u32 index [B, M] whose batch the gathered batch `bx` broadcasts to.
fn gather_dims(
    op: &'static str,
    idx: &Tensor,
    bx: usize,
    x_shape: &[usize],
) -> Result<(usize, usize)> {
    idx.expect_dtype(op, "idx", DType::U32)?;
    match *idx.shape() {
        [b, m] if bx == b || (bx == 1 && b > 0) => Ok((b, m)),
        ref s => shape_err(
            op,
            format!("idx {s:?} must be [B, M] with x {x_shape:?} of batch B or 1"),
        ),
    }
}

/// Gradient of `gather_tokens` for x [x_batch, tokens, D]: dx[b, t] = sum of dy[b, m] over the
/// m with idx[b, m] == t (duplicates summed in increasing m; no atomics), then summed over b
/// when x was broadcast (x_batch = 1).
pub fn gather_tokens_backward(
    dy: &Tensor,
    idx: &Tensor,
    x_batch: usize,
    tokens: usize,
) -> Result<Tensor> {
    const OP: &str = "gather_tokens_backward";
    let (b, m, d) = btd(OP, "dy", dy)?;
    let x_shape = [x_batch, tokens, d];
    let (bi, mi) = gather_dims(OP, idx, x_batch, &x_shape)?;
    if (bi, mi) != (b, m) {
        return shape_err(
            OP,
            format!("dy {:?} does not match idx {:?}", dy.shape(), idx.shape()),
        );
    }
    // Scratch u32 links (the kernel writes every entry; the f32 tag of `empty` is unused).
    let link = Tensor::empty(&[b, m])?;
    let params = |n: usize| Params::new().u(n).u(d).u(m).u(tokens).u(x_batch);
    launch_1d(&GATHER_LINK, b * m, params(b * m), &[idx, &link]);
    let dx = Tensor::zeros(&[b, tokens, d])?;
    let (n, quads) = (dy.numel(), d.is_multiple_of(4).then_some(&GATHER_SCATTER4));
    launch_1d_or_quads(&GATHER_SCATTER, quads, n, params(n), &[dy, idx, &link, &dx]);
    if x_batch == b {
        Ok(dx)
    } else {
        slice_sum(&dx, 0, tokens, 1)
    }
}

/// y = x with every row where mask[b, t] != 0 replaced by `token` ([D]); x [B, T, D], u32 mask
/// [B, T].
pub fn mask_tokens(x: &Tensor, mask: &Tensor, token: &Tensor) -> Result<Tensor> {
    const OP: &str = "mask_tokens";
    let (b, t, d) = btd(OP, "x", x)?;
    expect_u32(OP, "mask", mask, &[b, t])?;
    expect_channels(OP, "token", token, d)?;
    let y = Tensor::empty(x.shape())?;
    let (n, params) = (y.numel(), Params::new().u(y.numel()).u(d));
    let quads = d.is_multiple_of(4).then_some(&MASK_FWD4);
    launch_1d_or_quads(&MASK_FWD, quads, n, params, &[x, mask, token, &y]);
    Ok(y)
}

/// Gradients of `mask_tokens`: (dx = dy on kept rows and 0 on masked rows, dtoken [D] = dy
/// summed over the masked rows).
pub fn mask_tokens_backward(dy: &Tensor, mask: &Tensor) -> Result<(Tensor, Tensor)> {
    let (dx, dt) = mask_tokens_backward_needed(dy, mask, [true, true])?;
    Ok((dx.expect("asked for"), dt.expect("asked for")))
}

/// The gradients of `mask_tokens` that `need` ([dx, dtoken]) asks for: dx alone is the
/// forward with a zero token, dtoken alone skips the dx writes.
pub fn mask_tokens_backward_needed(
    dy: &Tensor,
    mask: &Tensor,
    need: [bool; 2],
) -> Result<(Option<Tensor>, Option<Tensor>)> {
    const OP: &str = "mask_tokens_backward";
    let (b, t, d) = btd(OP, "dy", dy)?;
    expect_u32(OP, "mask", mask, &[b, t])?;
    match need {
        [true, true] => {
            let (dx, dt) = fused_column_backward(MASK_BWD_KERNELS, &[mask, dy], dy, d, true)?;
            Ok((dx, Some(dt)))
        }
        [true, false] => Ok((Some(mask_tokens(dy, mask, &Tensor::zeros(&[d])?)?), None)),
        [false, true] => {
            let (_, dt) = fused_column_backward(MASK_BWD_KERNELS, &[mask, dy], dy, d, false)?;
            Ok((None, Some(dt)))
        }
        [false, false] => Ok((None, None)),
    }
}

/// y = x + pos on tokens offset..offset+P of every sample: x [B, T, D], pos [P, D] or [1, P, D]
/// (also a plain "add [T, D] broadcast over B" with offset 0 and P = T).
pub fn add_pos_embed(x: &Tensor, pos: &Tensor, offset: usize) -> Result<Tensor> {
    const OP: &str = "add_pos_embed";
    let (_, t, d) = btd(OP, "x", x)?;
    let p = pos_len(OP, pos, d)?;
    if offset + p > t {
        return shape_err(
            OP,
            format!(
                "pos {:?} at token {offset} does not fit x {:?}",
                pos.shape(),
                x.shape()
            ),
        );
    }
    let y = Tensor::empty(x.shape())?;
    let n = y.numel();
    let params = Params::new().u(n).u(d).u(t).u(offset).u(p);
    let quads = d.is_multiple_of(4).then_some(&ADD_POS4);
    launch_1d_or_quads(&ADD_POS, quads, n, params, &[x, pos, &y]);
    Ok(y)
}

/// P of a positional table [P, D] or [1, P, D].
fn pos_len(op: &'static str, pos: &Tensor, d: usize) -> Result<usize> {
    pos.expect_dtype(op, "pos", DType::F32)?;
    match *pos.shape() {
        [p, dd] | [1, p, dd] if dd == d => Ok(p),
        ref s => shape_err(op, format!("pos has shape {s:?}, expected [P, {d}]")),
    }
}

/// Gradients of `add_pos_embed`: (dx = dy itself, dpos [P, D] = dy rows offset..offset+P summed
/// over the batch).
pub fn add_pos_embed_backward(
    dy: &Tensor,
    pos_len: usize,
    offset: usize,
) -> Result<(Tensor, Tensor)> {
    const OP: &str = "add_pos_embed_backward";
    let (_, t, d) = btd(OP, "dy", dy)?;
    if offset + pos_len > t {
        return shape_err(
            OP,
            format!(
                "{pos_len} positions at token {offset} do not fit dy {:?}",
                dy.shape()
            ),
        );
    }
    let dpos = slice_sum(dy, offset, pos_len, 1)?.reshape(&[pos_len, d])?;
    Ok((dy.clone(), dpos))
}

/// LayerScale: y = x * gamma over the last axis (x [..., D], gamma [D]).
pub fn layer_scale(x: &Tensor, gamma: &Tensor) -> Result<Tensor> {
    const OP: &str = "layer_scale";
    x.expect_dtype(OP, "x", DType::F32)?;
    let d = x.last_dim();
    expect_channels(OP, "gamma", gamma, d)?;
    let y = Tensor::empty(x.shape())?;
    // one invocation per 4 elements
    launch_1d(
        &LS_FWD,
        y.numel().div_ceil(4),
        Params::new().u(y.numel()).u(d),
        &[x, gamma, &y],
    );
    Ok(y)
}

/// Gradients of `layer_scale`: (dx = dy * gamma, dgamma [D] = sum over rows of dy * x).
pub fn layer_scale_backward(x: &Tensor, gamma: &Tensor, dy: &Tensor) -> Result<(Tensor, Tensor)> {
    let (dx, dg) = layer_scale_backward_needed(x, gamma, dy, [true, true])?;
    Ok((dx.expect("asked for"), dg.expect("asked for")))
}

/// The gradients of `layer_scale` that `need` ([dx, dgamma]) asks for: dx alone is the
/// forward applied to dy, dgamma alone skips the dx writes.
pub fn layer_scale_backward_needed(
    x: &Tensor,
    gamma: &Tensor,
    dy: &Tensor,
    need: [bool; 2],
) -> Result<(Option<Tensor>, Option<Tensor>)> {
    const OP: &str = "layer_scale_backward";
    x.expect_dtype(OP, "x", DType::F32)?;
    dy.expect(OP, "dy", x.shape())?;
    let d = x.last_dim();
    expect_channels(OP, "gamma", gamma, d)?;
    match need {
        [true, true] => {
            let (dx, dg) = fused_column_backward((&LS_BWD, None), &[x, gamma, dy], dy, d, true)?;
            Ok((dx, Some(dg)))
        }
        [true, false] => Ok((Some(layer_scale(dy, gamma)?), None)),
        [false, true] => {
            let (_, dg) = fused_column_backward((&LS_BWD, None), &[x, gamma, dy], dy, d, false)?;
            Ok((None, Some(dg)))
        }
        [false, false] => Ok((None, None)),
    }
}

/// mask_backward and its twin of four channels an invocation.
const MASK_BWD_KERNELS: (&Kernel, Option<&Kernel>) = (&MASK_BWD, Some(&MASK_BWD4));

/// Run a fused "dx plus per-channel partial sums" kernel (bindings: `inputs`, dx, partial)
/// over dy's rows in chunks, then sum the [chunks, D] partials into [D]; its `_quads` twin,
/// where it has one, for D % 4 == 0.
fn fused_column_backward(
    (k, k4): (&'static Kernel, Option<&'static Kernel>),
    inputs: &[&Tensor],
    dy: &Tensor,
    d: usize,
    want_dx: bool,
) -> Result<(Option<Tensor>, Tensor)> {
    let rows = dy.numel().checked_div(d).unwrap_or(0);
    let chunks = rows.div_ceil(ROW_CHUNK).max(1);
    // without dx the kernel writes none; a small scratch fills its binding
    let dx = Tensor::empty(if want_dx { dy.shape() } else { &[4] })?;
    let partial = Tensor::empty(&[chunks, d])?;
    let n = chunks * d;
    let params = Params::new()
        .u(n)
        .u(d)
        .u(rows)
        .u(ROW_CHUNK)
        .u(want_dx as usize);
    let mut bufs = inputs.to_vec();
    bufs.push(&dx);
    bufs.push(&partial);
    launch_1d_or_quads(k, k4.filter(|_| d.is_multiple_of(4)), n, params, &bufs);
    Ok((want_dx.then_some(dx), sum_partials(partial, d)?))
}
