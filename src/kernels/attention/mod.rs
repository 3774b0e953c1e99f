//! Multi-head attention and its backward, one op with two implementations side by side: the
//! fused kernels (`fused`, FlashAttention style, shaders/attention.wgsl; used on GPUs) and,
//! on CPU adapters (`Tuning::attn_scores`), matmuls through materialized scores (`scores`,
//! shaders/attention_scores.wgsl). This module checks shapes and picks the path.
//!
//! Q [B, Tq, H*Dh], K and V [B, Tk, H*Dh], heads interleaved along the last axis; O like Q;
//! LSE [B, H, Tq]. The packed variants read q, k, v as the column ranges 0, D, 2D of one
//! [B, T, 3D] tensor (the ViT's qkv Linear) without copies.
mod fused;
mod scores;

use crate::error::shape_err;
use crate::tensor::{DType, Tensor};
use crate::Result;

/// Largest supported head dim (per-invocation rows live in registers).
pub const MAX_HEAD_DIM: usize = 256;

/// Every attention shader tuning `t` can request for the head dims `head_dims` (the scores
/// path's kernels do not depend on either).
pub(crate) fn variants(
    t: &crate::device::Tuning,
    head_dims: &[usize],
    out: &mut Vec<crate::device::Variant>,
) {
    for &dh in head_dims {
        fused::variants(t.attn_tiles, t.attn_flash, dh, out);
    }
    scores::variants(out);
}

/// A column range of a [B, T, stride] tensor: head h of it at columns off + h*Dh; `rows` is
/// its T (rows per batch entry), which may exceed the rows an op uses (the first rows as
/// queries).
#[derive(Clone, Copy)]
pub(super) struct Operand<'a> {
    pub t: &'a Tensor,
    pub stride: usize,
    pub off: usize,
    pub rows: usize,
}

impl<'a> Operand<'a> {
    pub(super) fn whole(t: &'a Tensor) -> Self {
        Operand {
            t,
            stride: t.last_dim(),
            off: 0,
            rows: t.shape().get(1).copied().unwrap_or(0),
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

/// (O, LSE, and with `keep` on the scores path the probabilities for the backward).
fn forward_raw(
    q: Operand,
    k: Operand,
    v: Operand,
    d: Dims,
    mask: Option<&Tensor>,
    scale: f32,
    keep: bool,
) -> Result<(Tensor, Tensor, Option<Tensor>)> {
    let o = Tensor::empty(&[d.b, d.tq, d.heads * d.dh])?;
    let lse = Tensor::empty(&[d.b, d.heads, d.tq])?;
    if o.numel() == 0 {
        return Ok((o, lse, None));
    }
    let p = match scores::chunk(d) {
        Some(chunk) => scores::forward(q, k, v, d, mask, scale, &o, &lse, chunk, keep)?,
        None => {
            fused::forward(q, k, v, d, mask, scale, &o, &lse);
            None
        }
    };
    Ok((o, lse, p))
}

/// Gradients into dq (rows of q), dk and dv (rows of k), which may share one buffer; a
/// gradient given as None is not computed.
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
    grads: [Option<Operand>; 3],
    saved_p: Option<&Tensor>,
) -> Result<()> {
    let rows = d.b * d.heads * d.tq;
    if rows == 0 || d.tk == 0 {
        // no keys: the output was zero, so every gradient is zero
        for g in grads.into_iter().flatten() {
            g.t.fill_zero();
        }
        return Ok(());
    }
    if grads.iter().all(|g| g.is_none()) {
        return Ok(());
    }
    let stats = fused::stats(q, k, v, o, lse, d_o, d, scale)?;
    match scores::chunk(d) {
        Some(chunk) => {
            scores::backward(q, k, v, d_o, &stats, d, mask, scale, grads, chunk, saved_p)
        }
        None => fused::backward(q, k, v, d_o, &stats, d, mask, scale, grads),
    }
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
    let (o, lse, _) = forward_raw(q, k, v, d, key_mask, s, false)?;
    Ok((o, lse))
}

/// `attention_forward` that also keeps what the backward can reuse (`Saved::p`): on the
/// scores path the probabilities [B*H*Tq, Tk'] (Tk' = Tk padded to a multiple of 4) when the
/// batch goes in one chunk, so the backward does not recompute S = Q K^T; None elsewhere.
pub fn attention_forward_keeping(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    key_mask: Option<&Tensor>,
    scale: Option<f32>,
) -> Result<(Tensor, Tensor, Option<Tensor>)> {
    const OP: &str = "attention_forward";
    let d = qkv_dims(OP, q, k, v, heads)?;
    check_mask(OP, key_mask, d)?;
    let s = scale_or_default(scale, d.dh);
    let (q, k, v) = (Operand::whole(q), Operand::whole(k), Operand::whole(v));
    forward_raw(q, k, v, d, key_mask, s, true)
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
    let saved = Saved {
        o,
        lse,
        d_o,
        p: None,
    };
    let [dq, dk, dv] =
        attention_backward_needed(q, k, v, saved, heads, key_mask, scale, [true; 3])?;
    Ok((
        dq.expect("asked for"),
        dk.expect("asked for"),
        dv.expect("asked for"),
    ))
}

/// What the backward reads besides the inputs: the forward's O and LSE, upstream dO, and
/// the probabilities `attention_forward_keeping` kept (None: recomputed).
#[derive(Clone, Copy)]
pub struct Saved<'a> {
    pub o: &'a Tensor,
    pub lse: &'a Tensor,
    pub d_o: &'a Tensor,
    pub p: Option<&'a Tensor>,
}

/// The gradients [dQ, dK, dV] of `attention_forward` that `need` asks for (None elsewhere):
/// a frozen input costs no gradient kernel of its own.
#[allow(clippy::too_many_arguments)]
pub fn attention_backward_needed(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    saved: Saved,
    heads: usize,
    key_mask: Option<&Tensor>,
    scale: Option<f32>,
    need: [bool; 3],
) -> Result<[Option<Tensor>; 3]> {
    const OP: &str = "attention_backward";
    let d = qkv_dims(OP, q, k, v, heads)?;
    check_mask(OP, key_mask, d)?;
    check_saved(OP, saved.o, saved.lse, saved.d_o, d)?;
    let s = scale_or_default(scale, d.dh);
    let grads = [q, k, v]
        .iter()
        .zip(need)
        .map(|(t, n)| n.then(|| Tensor::empty(t.shape())).transpose())
        .collect::<Result<Vec<_>>>()?;
    let ops = [0, 1, 2].map(|i| grads[i].as_ref().map(Operand::whole));
    backward_raw(
        Operand::whole(q),
        Operand::whole(k),
        Operand::whole(v),
        saved.o,
        saved.lse,
        saved.d_o,
        d,
        key_mask,
        s,
        ops,
        saved.p,
    )?;
    let mut it = grads.into_iter();
    Ok([0, 1, 2].map(|_| it.next().expect("three")))
}

/// The three column ranges (q, k, v) of a packed [B, T, 3D] tensor.
fn packed(t: &Tensor, d: usize) -> [Operand<'_>; 3] {
    [0, 1, 2].map(|i| Operand {
        t,
        stride: 3 * d,
        off: i * d,
        rows: t.shape()[1],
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
    let (o, lse, _) = forward_raw(q, k, v, d, key_mask, scale_or_default(scale, d.dh), false)?;
    Ok((o, lse))
}

/// `attention_packed_forward` keeping the probabilities as `attention_forward_keeping` does.
pub fn attention_packed_forward_keeping(
    qkv: &Tensor,
    heads: usize,
    key_mask: Option<&Tensor>,
    scale: Option<f32>,
) -> Result<(Tensor, Tensor, Option<Tensor>)> {
    const OP: &str = "attention_packed_forward";
    let (d, width) = packed_dims(OP, qkv, heads)?;
    check_mask(OP, key_mask, d)?;
    let [q, k, v] = packed(qkv, width);
    forward_raw(q, k, v, d, key_mask, scale_or_default(scale, d.dh), true)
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
    attention_packed_backward_saved(qkv, o, lse, None, d_o, heads, key_mask, scale)
}

/// `attention_packed_backward` with the probabilities `attention_packed_forward_keeping` kept.
#[allow(clippy::too_many_arguments)]
pub fn attention_packed_backward_saved(
    qkv: &Tensor,
    o: &Tensor,
    lse: &Tensor,
    p: Option<&Tensor>,
    d_o: &Tensor,
    heads: usize,
    key_mask: Option<&Tensor>,
    scale: Option<f32>,
) -> Result<Tensor> {
    const OP: &str = "attention_packed_backward";
    let (d, width) = packed_dims(OP, qkv, heads)?;
    check_mask(OP, key_mask, d)?;
    check_saved(OP, o, lse, d_o, d)?;
    let dqkv = Tensor::empty(qkv.shape())?;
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
        [Some(dq), Some(dk), Some(dv)],
        p,
    )?;
    Ok(dqkv)
}

/// Self-attention of the first `q_rows` tokens of each sequence of a packed qkv [B, T, 3D]
/// over all T keys: (O [B, q_rows, D], LSE [B, H, q_rows], the kept probabilities as
/// `attention_forward_keeping`), the same numbers as those rows of the full attention (the
/// last ViT block, where only the scene tokens' outputs are used). Off the scores path the
/// full attention runs and its first rows are returned.
pub fn attention_packed_prefix_forward_keeping(
    qkv: &Tensor,
    q_rows: usize,
    heads: usize,
    key_mask: Option<&Tensor>,
    scale: Option<f32>,
) -> Result<(Tensor, Tensor, Option<Tensor>)> {
    const OP: &str = "attention_packed_prefix_forward";
    let (full, width) = packed_dims(OP, qkv, heads)?;
    check_mask(OP, key_mask, full)?;
    let d = prefix_dims(OP, full, q_rows)?;
    let s = scale_or_default(scale, d.dh);
    if !on_scores_path(d) {
        let (o, lse, _) = forward_raw_packed(qkv, full, width, key_mask, s)?;
        let lse = lse.reshape(&[d.b * d.heads, full.tq, 1])?;
        let lse = crate::kernels::tokens::slice_tokens(&lse, 0, q_rows)?;
        let o = crate::kernels::tokens::slice_tokens(&o, 0, q_rows)?;
        return Ok((o, lse.reshape(&[d.b, d.heads, q_rows])?, None));
    }
    let [q, k, v] = packed(qkv, width);
    forward_raw(q, k, v, d, key_mask, s, true)
}

/// Backward of `attention_packed_prefix_forward_keeping`: dqkv [B, T, 3D] (the q gradient of
/// rows past `q_rows` is zero).
#[allow(clippy::too_many_arguments)]
pub fn attention_packed_prefix_backward_saved(
    qkv: &Tensor,
    q_rows: usize,
    o: &Tensor,
    lse: &Tensor,
    p: Option<&Tensor>,
    d_o: &Tensor,
    heads: usize,
    key_mask: Option<&Tensor>,
    scale: Option<f32>,
) -> Result<Tensor> {
    const OP: &str = "attention_packed_prefix_backward";
    let (full, width) = packed_dims(OP, qkv, heads)?;
    check_mask(OP, key_mask, full)?;
    let d = prefix_dims(OP, full, q_rows)?;
    check_saved(OP, o, lse, d_o, d)?;
    let s = scale_or_default(scale, d.dh);
    if !on_scores_path(d) {
        // the full attention's backward with dO zero past the first rows
        let (fo, flse, _) = forward_raw_packed(qkv, full, width, key_mask, s)?;
        let full_do = crate::kernels::tokens::slice_tokens_backward(d_o, full.tq, 0)?;
        return attention_packed_backward(qkv, &fo, &flse, &full_do, heads, key_mask, Some(s));
    }
    let dqkv = Tensor::empty(qkv.shape())?;
    // dQ is written for the first rows only
    dqkv.fill_zero();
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
        s,
        [Some(dq), Some(dk), Some(dv)],
        p,
    )?;
    Ok(dqkv)
}

/// The full packed attention's (O, LSE) without keeping anything.
fn forward_raw_packed(
    qkv: &Tensor,
    d: Dims,
    width: usize,
    key_mask: Option<&Tensor>,
    scale: f32,
) -> Result<(Tensor, Tensor, Option<Tensor>)> {
    let [q, k, v] = packed(qkv, width);
    forward_raw(q, k, v, d, key_mask, scale, false)
}

/// `d` with its queries cut to the first `q_rows`.
fn prefix_dims(op: &'static str, d: Dims, q_rows: usize) -> Result<Dims> {
    if q_rows == 0 || q_rows > d.tq {
        return shape_err(
            op,
            format!("{q_rows} query rows of sequences of {} tokens", d.tq),
        );
    }
    Ok(Dims { tq: q_rows, ..d })
}

/// Whether attention of `d` runs through materialized scores (the path whose query operand
/// may be a row range of a longer sequence).
fn on_scores_path(d: Dims) -> bool {
    scores::chunk(d).is_some()
}

/// Self-attention over a packed qkv [B, T, 3D] for other queries: the first D columns of
/// `queries` [B, M, 3D] (rows gathered from a packed qkv, e.g. the teacher's patches at Omega)
/// against all T keys: (O [B, M, D], LSE [B, H, M]). Forward only (the teacher's last block).
pub fn attention_packed_queries_forward(
    qkv: &Tensor,
    queries: &Tensor,
    heads: usize,
    key_mask: Option<&Tensor>,
    scale: Option<f32>,
) -> Result<(Tensor, Tensor)> {
    const OP: &str = "attention_packed_queries_forward";
    let (full, width) = packed_dims(OP, qkv, heads)?;
    check_mask(OP, key_mask, full)?;
    let (b, m, w3) = rank3(OP, "queries", queries)?;
    if b != full.b || w3 != 3 * width {
        return shape_err(
            OP,
            format!(
                "queries {:?} must be [B, M, 3D] for qkv {:?}",
                queries.shape(),
                qkv.shape()
            ),
        );
    }
    let d = Dims { tq: m, ..full };
    let [_, k, v] = packed(qkv, width);
    let [q, _, _] = packed(queries, width);
    let (o, lse, _) = forward_raw(q, k, v, d, key_mask, scale_or_default(scale, d.dh), false)?;
    Ok((o, lse))
}
