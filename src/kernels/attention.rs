//! Fused multi-head attention (FlashAttention style) and its backward; see
//! shaders/attention.wgsl for the math and the work split. On CPU adapters the same calls
//! run through materialized scores instead (`attention_scores`, `Tuning::attn_scores`).
//!
//! Q [B, Tq, H*Dh], K and V [B, Tk, H*Dh], heads interleaved along the last axis; O like Q;
//! LSE [B, H, Tq]. The packed variants read q, k, v as the column ranges 0, D, 2D of one
//! [B, T, 3D] tensor (the ViT's qkv Linear) without copies.
use super::attention_scores;
use crate::device::{gpu, split_groups, AttentionTiles, Params};
use crate::error::shape_err;
use crate::kernel;
use crate::tensor::{DType, Tensor};
use crate::Result;

kernel!(
    ATTN_FWD,
    "attention",
    "attention_forward",
    [Read, Read, Read, Read, ReadWrite, ReadWrite]
);
kernel!(
    ATTN_BWD_STATS,
    "attention",
    "attention_backward_stats",
    [Input, Input, Read, ReadWrite]
);
kernel!(
    ATTN_BWD_DQ,
    "attention",
    "attention_backward_dq",
    [Read, Read, Read, Read, Read, Read, ReadWrite]
);
kernel!(
    ATTN_BWD_DKV,
    "attention",
    "attention_backward_dkv",
    [Read, Read, Read, Read, Read, Read, ReadWrite, ReadWrite]
);

/// Largest supported head dim (per-invocation rows live in registers).
pub const MAX_HEAD_DIM: usize = 256;

/// The fused kernel's tiles for head dim `dh`: the adapter's `Tuning::attn_tiles`, with fewer
/// rows per invocation for wide heads so the per-invocation arrays (rows x dh floats, 2-4 of
/// them) stay the same size.
fn tiles(dh: usize) -> AttentionTiles {
    let base = gpu().tuning.attn_tiles;
    let shrink = (dh.div_ceil(64)) as u32; // 1 up to 64, 4 at 256
    AttentionTiles {
        tq: (base.tq / shrink).max(1),
        tk: (base.tk / shrink).max(1),
        ..base
    }
}

/// A column range of a [B, T, stride] tensor: head h of it at columns off + h*Dh.
#[derive(Clone, Copy)]
pub(super) struct Operand<'a> {
    pub t: &'a Tensor,
    pub stride: usize,
    pub off: usize,
}

impl<'a> Operand<'a> {
    pub(super) fn whole(t: &'a Tensor) -> Self {
        Operand {
            t,
            stride: t.last_dim(),
            off: 0,
        }
    }
}

#[derive(Clone, Copy)]
pub(super) struct Dims {
    pub b: usize,
    pub tq: usize,
    pub tk: usize,
    pub heads: usize,
    pub dh: usize,
}

fn rank3(op: &'static str, what: &str, t: &Tensor) -> Result<(usize, usize, usize)> {
    t.expect_dtype(op, what, DType::F32)?;
    match *t.shape() {
        [b, r, c] => Ok((b, r, c)),
        ref s => shape_err(op, format!("{what} must be [B, T, width], got {s:?}")),
    }
}

/// Head dim of a width split over `heads`.
fn head_dim(op: &'static str, width: usize, heads: usize, shape: &[usize]) -> Result<usize> {
    if heads == 0 || !width.is_multiple_of(heads) {
        return shape_err(
            op,
            format!("{heads} heads do not divide the width {width} of {shape:?}"),
        );
    }
    let dh = width / heads;
    if dh == 0 || dh > MAX_HEAD_DIM {
        return shape_err(
            op,
            format!("head dim {dh} of {shape:?} with {heads} heads is not in 1..={MAX_HEAD_DIM}"),
        );
    }
    Ok(dh)
}

/// Dims of separate q, k, v: [B, Tq, W], [B, Tk, W], [B, Tk, W].
fn qkv_dims(op: &'static str, q: &Tensor, k: &Tensor, v: &Tensor, heads: usize) -> Result<Dims> {
    let (b, tq, w) = rank3(op, "q", q)?;
    let (bk, tk, wk) = rank3(op, "k", k)?;
    let (bv, tv, wv) = rank3(op, "v", v)?;
    if bk != b || bv != b || wk != w || wv != w || tv != tk {
        return shape_err(
            op,
            format!(
                "q {:?}, k {:?}, v {:?}: need q [B, Tq, W] and k, v [B, Tk, W]",
                q.shape(),
                k.shape(),
                v.shape()
            ),
        );
    }
    let dh = head_dim(op, w, heads, q.shape())?;
    Ok(Dims {
        b,
        tq,
        tk,
        heads,
        dh,
    })
}

/// Dims of a packed qkv [B, T, 3D] and its D.
fn packed_dims(op: &'static str, qkv: &Tensor, heads: usize) -> Result<(Dims, usize)> {
    let (b, t, w3) = rank3(op, "qkv", qkv)?;
    if w3 % 3 != 0 {
        return shape_err(
            op,
            format!("packed qkv {:?} width is not 3 * D", qkv.shape()),
        );
    }
    let d = w3 / 3;
    let dh = head_dim(op, d, heads, qkv.shape())?;
    Ok((
        Dims {
            b,
            tq: t,
            tk: t,
            heads,
            dh,
        },
        d,
    ))
}

fn check_mask(op: &'static str, mask: Option<&Tensor>, d: Dims) -> Result<()> {
    if let Some(m) = mask {
        m.expect_dtype(op, "key mask", DType::U32)?;
        if m.shape() != [d.b, d.tk] {
            return shape_err(
                op,
                format!(
                    "key mask has shape {:?}, expected [B, Tk] = {:?}",
                    m.shape(),
                    [d.b, d.tk]
                ),
            );
        }
    }
    Ok(())
}

fn defines(d: Dims) -> [(&'static str, u32); 6] {
    let t = tiles(d.dh);
    [
        ("DH", d.dh as u32),
        ("WG", t.wg),
        ("TQ", t.tq),
        ("BK", t.bk),
        ("TK", t.tk),
        ("BQ", t.bq),
    ]
}

/// The parameter words every attention kernel reads (the WGSL `Params` struct, in order).
#[allow(clippy::too_many_arguments)]
fn params(
    d: Dims,
    scale: f32,
    has_mask: bool,
    q: Operand,
    k: Operand,
    v: Operand,
    ga: Option<Operand>,
    gb: Option<Operand>,
) -> Params {
    let ga = ga.unwrap_or(q);
    let gb = gb.unwrap_or(q);
    Params::new()
        .u(d.b)
        .u(d.tq)
        .u(d.tk)
        .u(d.heads)
        .f(scale)
        .u(has_mask as usize)
        .u(q.stride)
        .u(q.off)
        .u(k.stride)
        .u(k.off)
        .u(v.stride)
        .u(v.off)
        .u(d.heads * d.dh)
        .u(ga.stride)
        .u(ga.off)
        .u(gb.stride)
        .u(gb.off)
}

/// Workgroups over (row blocks of `rows_per_wg`, heads, batch).
fn groups(rows: usize, rows_per_wg: u32, d: Dims) -> [u32; 3] {
    [
        (rows as u32).div_ceil(rows_per_wg),
        d.heads as u32,
        d.b as u32,
    ]
}

fn forward_raw(
    q: Operand,
    k: Operand,
    v: Operand,
    d: Dims,
    mask: Option<&Tensor>,
    scale: f32,
) -> (Tensor, Tensor) {
    let o = Tensor::empty(&[d.b, d.tq, d.heads * d.dh]);
    let lse = Tensor::empty(&[d.b, d.heads, d.tq]);
    if o.numel() == 0 {
        return (o, lse);
    }
    if let Some(chunk) = attention_scores::chunk(d) {
        attention_scores::forward(q, k, v, d, mask, scale, &o, &lse, chunk);
        return (o, lse);
    }
    let defs = defines(d);
    let t = tiles(d.dh);
    gpu().dispatch(
        &ATTN_FWD,
        &defs,
        &params(d, scale, mask.is_some(), q, k, v, None, None),
        &[
            q.t.slice(),
            k.t.slice(),
            v.t.slice(),
            mask.unwrap_or(q.t).slice(),
            o.slice(),
            lse.slice(),
        ],
        groups(d.tq, t.wg * t.tq, d),
    );
    (o, lse)
}

/// Gradients into dq (rows of q), dk and dv (rows of k), which may share one buffer.
#[allow(clippy::too_many_arguments)]
fn backward_raw(
    q: Operand,
    k: Operand,
    v: Operand,
    o: &Tensor,
    lse: &Tensor,
    d_o: &Tensor,
    d: Dims,
    mask: Option<&Tensor>,
    scale: f32,
    dq: Operand,
    dk: Operand,
    dv: Operand,
) {
    let rows = d.b * d.heads * d.tq;
    if rows == 0 || d.tk == 0 {
        // no keys: the output was zero, so every gradient is zero
        for g in [dq.t, dk.t, dv.t] {
            g.fill_zero();
        }
        return;
    }
    let g = gpu();
    let defs = defines(d);
    let t = tiles(d.dh);
    let stats = Tensor::empty(&[rows, 2]);
    super::launch(
        &ATTN_BWD_STATS,
        &defs,
        &params(d, scale, false, q, k, v, None, None),
        &[o, d_o, lse, &stats],
        split_groups(rows.div_ceil(64) as u32),
    );
    if let Some(chunk) = attention_scores::chunk(d) {
        let grads = (dq, dk, dv);
        attention_scores::backward(q, k, v, d_o, &stats, d, mask, scale, grads, chunk);
        return;
    }
    let m = mask.unwrap_or(q.t).slice();
    let ins = [
        q.t.slice(),
        k.t.slice(),
        v.t.slice(),
        m,
        d_o.slice(),
        stats.slice(),
    ];
    g.dispatch(
        &ATTN_BWD_DQ,
        &defs,
        &params(d, scale, mask.is_some(), q, k, v, Some(dq), None),
        &[ins[0], ins[1], ins[2], ins[3], ins[4], ins[5], dq.t.slice()],
        groups(d.tq, t.wg * t.tq, d),
    );
    g.dispatch(
        &ATTN_BWD_DKV,
        &defs,
        &params(d, scale, mask.is_some(), q, k, v, Some(dk), Some(dv)),
        &[
            ins[0],
            ins[1],
            ins[2],
            ins[3],
            ins[4],
            ins[5],
            dk.t.slice(),
            dv.t.slice(),
        ],
        groups(d.tk, t.wg * t.tk, d),
    );
}

fn scale_or_default(scale: Option<f32>, dh: usize) -> f32 {
    scale.unwrap_or(1.0 / (dh as f32).sqrt())
}

/// Multi-head attention: (O [B, Tq, H*Dh], LSE [B, H, Tq]). `key_mask` [B, Tk] u32, 1 = key
/// attended, 0 = ignored; a row with no valid key gets O = 0 and LSE = -inf. Scale defaults to
/// 1/sqrt(Dh).
pub fn attention_forward(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    key_mask: Option<&Tensor>,
    scale: Option<f32>,
) -> Result<(Tensor, Tensor)> {
    const OP: &str = "attention_forward";
    let d = qkv_dims(OP, q, k, v, heads)?;
    check_mask(OP, key_mask, d)?;
    let s = scale_or_default(scale, d.dh);
    let (q, k, v) = (Operand::whole(q), Operand::whole(k), Operand::whole(v));
    Ok(forward_raw(q, k, v, d, key_mask, s))
}

fn check_saved(op: &'static str, o: &Tensor, lse: &Tensor, d_o: &Tensor, d: Dims) -> Result<()> {
    let width = d.heads * d.dh;
    o.expect(op, "o", &[d.b, d.tq, width])?;
    d_o.expect(op, "d_o", &[d.b, d.tq, width])?;
    lse.expect(op, "lse", &[d.b, d.heads, d.tq])
}

/// Gradients (dQ, dK, dV) of `attention_forward` given its saved O and LSE and upstream dO.
#[allow(clippy::too_many_arguments)]
pub fn attention_backward(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    o: &Tensor,
    lse: &Tensor,
    d_o: &Tensor,
    heads: usize,
    key_mask: Option<&Tensor>,
    scale: Option<f32>,
) -> Result<(Tensor, Tensor, Tensor)> {
    const OP: &str = "attention_backward";
    let d = qkv_dims(OP, q, k, v, heads)?;
    check_mask(OP, key_mask, d)?;
    check_saved(OP, o, lse, d_o, d)?;
    let s = scale_or_default(scale, d.dh);
    let (dq, dk, dv) = (
        Tensor::empty(q.shape()),
        Tensor::empty(k.shape()),
        Tensor::empty(v.shape()),
    );
    backward_raw(
        Operand::whole(q),
        Operand::whole(k),
        Operand::whole(v),
        o,
        lse,
        d_o,
        d,
        key_mask,
        s,
        Operand::whole(&dq),
        Operand::whole(&dk),
        Operand::whole(&dv),
    );
    Ok((dq, dk, dv))
}

/// The three column ranges (q, k, v) of a packed [B, T, 3D] tensor.
fn packed(t: &Tensor, d: usize) -> [Operand<'_>; 3] {
    [0, 1, 2].map(|i| Operand {
        t,
        stride: 3 * d,
        off: i * d,
    })
}

/// Self-attention on a packed qkv [B, T, 3D] (q, k, v at columns 0, D, 2D): (O [B, T, D],
/// LSE [B, H, T]).
pub fn attention_packed_forward(
    qkv: &Tensor,
    heads: usize,
    key_mask: Option<&Tensor>,
    scale: Option<f32>,
) -> Result<(Tensor, Tensor)> {
    const OP: &str = "attention_packed_forward";
    let (d, width) = packed_dims(OP, qkv, heads)?;
    check_mask(OP, key_mask, d)?;
    let [q, k, v] = packed(qkv, width);
    Ok(forward_raw(
        q,
        k,
        v,
        d,
        key_mask,
        scale_or_default(scale, d.dh),
    ))
}

/// Backward of `attention_packed_forward`: dqkv [B, T, 3D] in the packed layout.
pub fn attention_packed_backward(
    qkv: &Tensor,
    o: &Tensor,
    lse: &Tensor,
    d_o: &Tensor,
    heads: usize,
    key_mask: Option<&Tensor>,
    scale: Option<f32>,
) -> Result<Tensor> {
    const OP: &str = "attention_packed_backward";
    let (d, width) = packed_dims(OP, qkv, heads)?;
    check_mask(OP, key_mask, d)?;
    check_saved(OP, o, lse, d_o, d)?;
    let dqkv = Tensor::empty(qkv.shape());
    let [q, k, v] = packed(qkv, width);
    let [dq, dk, dv] = packed(&dqkv, width);
    backward_raw(
        q,
        k,
        v,
        o,
        lse,
        d_o,
        d,
        key_mask,
        scale_or_default(scale, d.dh),
        dq,
        dk,
        dv,
    );
    Ok(dqkv)
}
