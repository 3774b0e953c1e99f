//! The fused kernels (FlashAttention style, shaders/attention.wgsl): the forward with online
//! softmax, the backward's row statistics (used by the scores path too), dQ and dK/dV.
use super::{Dims, Operand};
use crate::device::{gpu, split_groups, AttentionTiles, Params};
use crate::kernel;
use crate::tensor::Tensor;
use crate::Result;

kernel!(
    ATTN_FWD,
    "attention",
    "attention_forward",
    [Read, Read, Read, Read, ReadWrite, ReadWrite]
);
// FlashAttention-2 style (Tuning::attn_flash): the same bindings as their plain kernels.
kernel!(
    ATTN_FWD_FLASH,
    "attention",
    "attention_forward_flash",
    [Read, Read, Read, Read, ReadWrite, ReadWrite]
);
kernel!(
    ATTN_BWD_DQ_FLASH,
    "attention",
    "attention_backward_dq_flash",
    [Read, Read, Read, Read, Read, Read, ReadWrite]
);
kernel!(
    ATTN_BWD_DKV_FLASH,
    "attention",
    "attention_backward_dkv_flash",
    [Read, Read, Read, Read, Read, Read, ReadWrite, ReadWrite]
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

/// The fused kernel's tiles for head dim `dh`: the adapter's `Tuning::attn_tiles`, with fewer
/// rows per invocation for wide heads so the per-invocation arrays (rows x dh floats, 2-4 of
/// them) stay the same size.
fn tiles(base: AttentionTiles, dh: usize) -> AttentionTiles {
    let shrink = (dh.div_ceil(64)) as u32; // 1 up to 64, 4 at 256
    AttentionTiles {
        tq: (base.tq / shrink).max(1),
        tk: (base.tk / shrink).max(1),
        ..base
    }
}

/// Rows per workgroup-memory tile of the flash kernels: two tiles of BT x ceil(dh / 4) vec4s
/// in the WebGPU default's 16 KiB (32 rows up to dh 64, 8 at 256).
fn flash_rows(dh: usize) -> u32 {
    (512 / dh.div_ceil(4) as u32).clamp(1, 32)
}

fn defines(base: AttentionTiles, dh: usize) -> [(&'static str, u32); 8] {
    let t = tiles(base, dh);
    [
        ("DH", dh as u32),
        ("WG", t.wg),
        ("TQ", t.tq),
        ("BK", t.bk),
        ("TK", t.tk),
        ("BQ", t.bq),
        ("FA", 0),
        ("BT", flash_rows(dh)),
    ]
}

/// The flash kernels' defines (FA = 1).
fn flash_defines(base: AttentionTiles, dh: usize) -> [(&'static str, u32); 8] {
    let mut d = defines(base, dh);
    d[6].1 = 1;
    d
}

/// Every fused-attention shader tiles `base` give for head dim `dh`.
pub(super) fn variants(
    base: AttentionTiles,
    flash: bool,
    dh: usize,
    out: &mut Vec<crate::device::Variant>,
) {
    use crate::device::Variant;
    let defs = defines(base, dh);
    for k in [&ATTN_FWD, &ATTN_BWD_DQ, &ATTN_BWD_DKV] {
        out.push(Variant::new(k, defs.to_vec()));
    }
    if flash {
        for k in [&ATTN_FWD_FLASH, &ATTN_BWD_DQ_FLASH, &ATTN_BWD_DKV_FLASH] {
            out.push(Variant::new(k, flash_defines(base, dh).to_vec()));
        }
    }
    for tex in [false, true] {
        out.push(Variant::new(
            &ATTN_BWD_STATS,
            crate::kernels::launch_defines(&defs, tex),
        ));
    }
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
        .f(f32::NEG_INFINITY) // lse_empty: WGSL has no -inf constant
}

/// Describe a fused kernel's work for profiles: `per` FLOPs per (query, key, head-dim)
/// triple (forward 4: two products; dQ 6 and dK/dV 8 with the recomputed scores).
fn note(d: Dims, per: f64) {
    gpu().note_work(|| crate::device::Work {
        shape: format!("b{} h{} tq{} tk{} dh{}", d.b, d.heads, d.tq, d.tk, d.dh),
        flops: per * (d.b * d.heads * d.tq * d.tk * d.dh) as f64,
        bytes: 0.0,
    });
}

/// Workgroups over (row blocks of `rows_per_wg`, heads, batch).
fn groups(rows: usize, rows_per_wg: u32, d: Dims) -> [u32; 3] {
    [
        (rows as u32).div_ceil(rows_per_wg),
        d.heads as u32,
        d.b as u32,
    ]
}

/// O and LSE (preallocated, non-empty) by the fused forward.
#[allow(clippy::too_many_arguments)]
pub(super) fn forward(
    q: Operand,
    k: Operand,
    v: Operand,
    d: Dims,
    mask: Option<&Tensor>,
    scale: f32,
    o: &Tensor,
    lse: &Tensor,
) {
    let base = gpu().tuning.attn_tiles;
    let t = tiles(base, d.dh);
    note(d, 4.0);
    let (kernel, defs, rows_per_wg) = match gpu().tuning.attn_flash {
        true => (&ATTN_FWD_FLASH, flash_defines(base, d.dh), t.wg),
        false => (&ATTN_FWD, defines(base, d.dh), t.wg * t.tq),
    };
    gpu().dispatch(
        kernel,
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
        groups(d.tq, rows_per_wg, d),
    );
}

/// The backward's row statistics [B*H*Tq, 2] = (LSE, rowsum(dO * O)).
#[allow(clippy::too_many_arguments)]
pub(super) fn stats(
    q: Operand,
    k: Operand,
    v: Operand,
    o: &Tensor,
    lse: &Tensor,
    d_o: &Tensor,
    d: Dims,
    scale: f32,
) -> Result<Tensor> {
    let rows = d.b * d.heads * d.tq;
    let stats = Tensor::empty(&[rows, 2])?;
    crate::kernels::launch(
        &ATTN_BWD_STATS,
        &defines(gpu().tuning.attn_tiles, d.dh),
        &params(d, scale, false, q, k, v, None, None),
        &[o, d_o, lse, &stats],
        split_groups(rows.div_ceil(64) as u32),
    );
    Ok(stats)
}

/// The gradients that are Some, by the fused dQ and dK/dV kernels (dK and dV come from one
/// kernel, so one of them alone still runs it, into a scratch for the other).
#[allow(clippy::too_many_arguments)]
pub(super) fn backward(
    q: Operand,
    k: Operand,
    v: Operand,
    d_o: &Tensor,
    stats: &Tensor,
    d: Dims,
    mask: Option<&Tensor>,
    scale: f32,
    [dq, dk, dv]: [Option<Operand>; 3],
) -> Result<()> {
    let g = gpu();
    let base = g.tuning.attn_tiles;
    let t = tiles(base, d.dh);
    // (dQ kernel, dK/dV kernel, defines, query rows and key rows per workgroup)
    let (kdq, kdkv, defs, q_rows, k_rows) = match g.tuning.attn_flash {
        true => (
            &ATTN_BWD_DQ_FLASH,
            &ATTN_BWD_DKV_FLASH,
            flash_defines(base, d.dh),
            t.wg,
            t.wg,
        ),
        false => (
            &ATTN_BWD_DQ,
            &ATTN_BWD_DKV,
            defines(base, d.dh),
            t.wg * t.tq,
            t.wg * t.tk,
        ),
    };
    let m = mask.unwrap_or(q.t).slice();
    let ins = [
        q.t.slice(),
        k.t.slice(),
        v.t.slice(),
        m,
        d_o.slice(),
        stats.slice(),
    ];
    if let Some(dq) = dq {
        note(d, 6.0);
        g.dispatch(
            kdq,
            &defs,
            &params(d, scale, mask.is_some(), q, k, v, Some(dq), None),
            &[ins[0], ins[1], ins[2], ins[3], ins[4], ins[5], dq.t.slice()],
            groups(d.tq, q_rows, d),
        );
    }
    if dk.is_none() && dv.is_none() {
        return Ok(());
    }
    let scratch = Tensor::empty(&[d.b, d.tk, d.heads * d.dh])?;
    let (dk, dv) = (
        dk.unwrap_or(Operand::whole(&scratch)),
        dv.unwrap_or(Operand::whole(&scratch)),
    );
    note(d, 8.0);
    g.dispatch(
        kdkv,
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
        groups(d.tk, k_rows, d),
    );
    Ok(())
}
