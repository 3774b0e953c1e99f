//! Attention through materialized scores: S = Q K^T, a row softmax, O = P V, each product a
//! matmul over per-head views of the operands; the backward reuses the forward's P when it was
//! kept (`keep`: a gradient will flow and the batch is one chunk), else recomputes S from Q,
//! K and the kept LSE, and gets dQ, dK, dV as three more products.
//!
//! Chosen on CPU adapters (`Tuning::attn_scores`): there the texture-reading matmul is about
//! ten times faster than the fused kernel's per-lane loads. The scores of one call are at
//! most `Tuning::attn_score_bytes`; a larger batch is split into chunks of batch entries.
use super::{Dims, Operand};
use crate::device::{gpu, split_groups, BufSlice, Params, PooledTexture, Resource, FLAT_TEXELS};
use crate::kernel;
use crate::kernels::matmul::{product, Product, View};
use crate::kernels::texture_copy;
use crate::tensor::Tensor;
use crate::Result;

kernel!(
    SOFTMAX,
    "attention_scores",
    "scores_softmax",
    [Read, Read, ReadWrite, Read, Read, Read, ReadWrite]
);
kernel!(
    SOFTMAX_TEX,
    "attention_scores",
    "scores_softmax",
    [Texture, Read, ReadWrite, Read, Read, Read, ReadWrite],
    in_place
);
// The softmax with the key mask read from a texture copy too (MASK = 2).
kernel!(
    SOFTMAX_TEX_MASK,
    "attention_scores",
    "scores_softmax",
    [Texture, Read, ReadWrite, Read, Read, Texture, ReadWrite],
    in_place
);
kernel!(
    BACKWARD,
    "attention_scores",
    "scores_backward",
    [Read, Read, ReadWrite, ReadWrite, Read, Read, Read]
);
kernel!(
    BACKWARD_TEX,
    "attention_scores",
    "scores_backward",
    [Texture, Texture, ReadWrite, ReadWrite, Read, Read, Read]
);
kernel!(
    BACKWARD_SAVED,
    "attention_scores",
    "scores_backward_saved",
    [Read, Read, ReadWrite, ReadWrite, Read, Read, Read]
);
kernel!(
    BACKWARD_SAVED_TEX,
    "attention_scores",
    "scores_backward_saved",
    [Texture, Texture, ReadWrite, ReadWrite, Read, Read, Read],
    in_place
);

/// Batch entries per chunk, or None when this path does not apply to `d` here: vec4 rows
/// need Dh a multiple of 4 (a key count that is not one gets score rows padded to one), and
/// one batch entry's scores must fit the chunk size.
pub(crate) fn chunk(d: Dims) -> Option<usize> {
    let g = gpu();
    let per_entry = d.heads * d.tq * row_len(d) * 4;
    let limit = g
        .tuning
        .attn_score_bytes
        .min(g.limits.max_storage_buffer_binding_size as usize);
    let ok = g.tuning.attn_scores
        && d.tk > 0
        && d.tq > 0
        && d.dh.is_multiple_of(4)
        && per_entry <= limit;
    ok.then(|| (limit / per_entry).clamp(1, d.b))
}

/// Floats per score row: Tk rounded up to 4 (the padding columns are never attended).
fn row_len(d: Dims) -> usize {
    d.tk.next_multiple_of(4)
}

/// Head h of batch entry b0 + z of an operand, its first `t` rows (of `op.rows` per batch
/// entry).
fn head_view(op: Operand, t: usize, dh: usize, b0: usize) -> View {
    View {
        rows: t,
        cols: dh,
        ld: op.stride,
        batch_stride: op.rows * op.stride,
        head_stride: dh,
        offset: b0 * op.rows * op.stride + op.off,
        pad: false,
    }
}

/// The scores of a chunk: [chunk * H * Tq, Tk'] (Tk' = `row_len`), head blocks of Tq rows;
/// the columns past Tk are padding the products may read and write.
fn score_view(d: Dims) -> View {
    let ld = row_len(d);
    View {
        rows: d.tq,
        cols: d.tk,
        ld,
        batch_stride: d.heads * d.tq * ld,
        head_stride: d.tq * ld,
        offset: 0,
        pad: ld != d.tk,
    }
}

/// Texture copies of operands, one per distinct buffer.
struct Textures<'a> {
    made: Vec<(&'a Tensor, Option<PooledTexture>)>,
}

impl<'a> Textures<'a> {
    fn new(ops: &[Operand<'a>]) -> Self {
        let mut made: Vec<(&'a Tensor, Option<PooledTexture>)> = Vec::new();
        for op in ops {
            if !made.iter().any(|(t, _)| t.same_storage(op.t)) {
                made.push((op.t, texture_copy(op.t)));
            }
        }
        Textures { made }
    }
    fn of(&self, op: Operand) -> Option<&PooledTexture> {
        self.made
            .iter()
            .find(|(t, _)| t.same_storage(op.t))
            .and_then(|(_, tex)| tex.as_ref())
    }
}

/// One per-head product of a chunk of `n` batch entries.
#[allow(clippy::too_many_arguments)]
fn per_head(
    (a, av, a_tex): (&Tensor, View, Option<&PooledTexture>),
    (b, bv, b_tex): (&Tensor, View, Option<&PooledTexture>),
    (c, cv): (&Tensor, View),
    trans_a: bool,
    trans_b: bool,
    n: usize,
    heads: usize,
) {
    product(&Product {
        a,
        av,
        b,
        bv,
        c,
        cv,
        batch: n,
        heads,
        trans_a,
        trans_b,
        bias: None,
        accumulate: false,
        a_tex,
        b_tex,
        fused: Default::default(),
    })
    .expect("attention views are built in range");
}

/// Describe a score kernel for profiles: `passes` row-length passes over the scores.
fn note_rows(rows: usize, d: Dims, passes: usize) {
    gpu().note_work(|| crate::device::Work {
        shape: format!("{rows}x{} (b{} h{} tq{})", d.tk, d.b, d.heads, d.tq),
        flops: 0.0,
        bytes: (4 * passes * rows * d.tk) as f64,
    });
}

/// MASK: 0 none, 1 the key mask from its buffer, 2 from a texture copy.
fn tex_defines(tex: bool, mask: u32) -> [(&'static str, u32); 3] {
    [("TEX", tex as u32), ("TEXW", FLAT_TEXELS), ("MASK", mask)]
}

/// Every score-kernel shader: the softmax and both backwards, from buffers and from textures.
pub(super) fn variants(out: &mut Vec<crate::device::Variant>) {
    use crate::device::Variant;
    for (buf, tex) in [
        (&SOFTMAX, &SOFTMAX_TEX),
        (&BACKWARD, &BACKWARD_TEX),
        (&BACKWARD_SAVED, &BACKWARD_SAVED_TEX),
    ] {
        for mask in [0, 1] {
            out.push(Variant::new(buf, tex_defines(false, mask).to_vec()));
            out.push(Variant::new(tex, tex_defines(true, mask).to_vec()));
        }
    }
    out.push(Variant::new(
        &SOFTMAX_TEX_MASK,
        tex_defines(true, 2).to_vec(),
    ));
}

/// The score kernels' parameters: rows of `row_len` floats, of which the first Tk are keys
/// (the key mask has Tk entries per batch entry); the rest is padding, never attended.
fn score_params(d: Dims, rows: usize, row0: usize, scale: f32) -> Params {
    Params::new()
        .u(rows)
        .u(row_len(d))
        .u(d.heads * d.tq)
        .f(scale)
        .u(row0)
        .u(d.tk)
        .f(f32::NEG_INFINITY) // lse_empty: WGSL has no -inf constant
}

/// O [B, Tq, H*Dh] and LSE [B, H, Tq] (both preallocated).
/// With `keep`, and the batch in one chunk, also the probabilities P [B*H*Tq, Tk'] for the
/// backward (which then needs neither S = Q K^T again nor its exponentials).
#[allow(clippy::too_many_arguments)]
pub(crate) fn forward(
    q: Operand,
    k: Operand,
    v: Operand,
    d: Dims,
    mask: Option<&Tensor>,
    scale: f32,
    o: &Tensor,
    lse: &Tensor,
    chunk: usize,
    keep: bool,
) -> Result<Option<Tensor>> {
    let g = gpu();
    let tex = Textures::new(&[q, k, v]);
    let o_op = Operand::whole(o);
    let mask_buf = mask.map_or(BufSlice::whole(&g.dummy), |m| m.slice());
    // the probabilities of one chunk covering the batch are kept for the backward
    let keep = keep && chunk >= d.b;
    let mut kept = None;
    for b0 in (0..d.b).step_by(chunk) {
        let n = chunk.min(d.b - b0);
        let rows = n * d.heads * d.tq;
        let s = Tensor::empty(&[rows, row_len(d)])?;
        if keep {
            kept = Some(s.clone());
        }
        let sv = score_view(d);
        per_head(
            (q.t, head_view(q, d.tq, d.dh, b0), tex.of(q)),
            (k.t, head_view(k, d.tk, d.dh, b0), tex.of(k)),
            (&s, sv),
            false,
            true,
            n,
            d.heads,
        );
        let params = score_params(d, rows, b0 * d.heads * d.tq, scale);
        let groups = split_groups(rows.div_ceil(64) as u32);
        note_rows(rows, d, 2);
        let s_tex = texture_copy(&s);
        // the mask from a texture too where its rows are whole texels
        let mask_tex = match s_tex {
            Some(_) if d.tk.is_multiple_of(4) => mask.and_then(texture_copy),
            _ => None,
        };
        let (kernel, mask_mode) = match (&s_tex, &mask_tex) {
            (Some(_), Some(_)) => (&SOFTMAX_TEX_MASK, 2),
            (Some(_), None) => (&SOFTMAX_TEX, mask.is_some() as u32),
            (None, _) => (&SOFTMAX, mask.is_some() as u32),
        };
        let dummy = || Resource::Buffer(BufSlice::whole(&g.dummy));
        let res = [
            s_tex
                .as_ref()
                .map_or_else(dummy, |t| Resource::Texture(t.view())),
            dummy(),
            Resource::Buffer(s.slice()),
            dummy(),
            dummy(),
            mask_tex
                .as_ref()
                .map_or(Resource::Buffer(mask_buf), |t| Resource::Texture(t.view())),
            Resource::Buffer(lse.slice()),
        ];
        let defines = tex_defines(s_tex.is_some(), mask_mode);
        g.dispatch_resources(kernel, &defines, &params, &res, groups);
        drop((s_tex, mask_tex));
        per_head(
            (&s, sv, None),
            (v.t, head_view(v, d.tk, d.dh, b0), tex.of(v)),
            (o, head_view(o_op, d.tq, d.dh, b0)),
            false,
            false,
            n,
            d.heads,
        );
    }
    Ok(kept)
}

/// dq, dk, dv (preallocated, possibly one packed buffer; None: not computed) from the saved
/// stats [B*H*Tq, 2] = (LSE, rowsum(dO * O)) and dO.
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward(
    q: Operand,
    k: Operand,
    v: Operand,
    d_o: &Tensor,
    stats: &Tensor,
    d: Dims,
    mask: Option<&Tensor>,
    scale: f32,
    [dq, dk, dv]: [Option<Operand>; 3],
    chunk: usize,
    saved_p: Option<&Tensor>,
) -> Result<()> {
    let g = gpu();
    let do_op = Operand::whole(d_o);
    let tex = Textures::new(&[q, k, v, do_op]);
    let mask_buf = mask.map_or(BufSlice::whole(&g.dummy), |m| m.slice());
    for b0 in (0..d.b).step_by(chunk) {
        let n = chunk.min(d.b - b0);
        let rows = n * d.heads * d.tq;
        let sv = score_view(d);
        let (qv, kv, vv) = (
            head_view(q, d.tq, d.dh, b0),
            head_view(k, d.tk, d.dh, b0),
            head_view(v, d.tk, d.dh, b0),
        );
        let dov = head_view(do_op, d.tq, d.dh, b0);
        // S = Q K^T (unless the forward kept P), dP = dO V^T
        let saved = saved_p.filter(|p| chunk >= d.b && p.shape() == [rows, row_len(d)]);
        let s = match saved {
            Some(p) => p.clone(),
            None => Tensor::empty(&[rows, row_len(d)])?,
        };
        let dp = Tensor::empty(&[rows, row_len(d)])?;
        if saved.is_none() {
            per_head(
                (q.t, qv, tex.of(q)),
                (k.t, kv, tex.of(k)),
                (&s, sv),
                false,
                true,
                n,
                d.heads,
            );
        }
        per_head(
            (d_o, dov, tex.of(do_op)),
            (v.t, vv, tex.of(v)),
            (&dp, sv),
            false,
            true,
            n,
            d.heads,
        );
        // P over S, dS over dP
        let params = score_params(d, rows, b0 * d.heads * d.tq, scale);
        let groups = split_groups(rows.div_ceil(64) as u32);
        note_rows(rows, d, 4);
        let rest = [
            Resource::Buffer(s.slice()),
            Resource::Buffer(dp.slice()),
            Resource::Buffer(stats.slice()),
            Resource::Buffer(mask_buf),
            Resource::Buffer(BufSlice::whole(&g.dummy)),
        ];
        let (k_tex, k_buf) = match saved {
            Some(_) => (&BACKWARD_SAVED_TEX, &BACKWARD_SAVED),
            None => (&BACKWARD_TEX, &BACKWARD),
        };
        let s_tex = texture_copy(&s);
        match (&s_tex, texture_copy(&dp)) {
            (Some(ts), Some(tdp)) => {
                let res: Vec<Resource> =
                    [Resource::Texture(ts.view()), Resource::Texture(tdp.view())]
                        .into_iter()
                        .chain(rest)
                        .collect();
                g.dispatch_resources(
                    k_tex,
                    &tex_defines(true, mask.is_some() as u32),
                    &params,
                    &res,
                    groups,
                );
            }
            _ => {
                let res: Vec<Resource> = [
                    Resource::Buffer(BufSlice::whole(&g.dummy)),
                    Resource::Buffer(BufSlice::whole(&g.dummy)),
                ]
                .into_iter()
                .chain(rest)
                .collect();
                g.dispatch_resources(
                    k_buf,
                    &tex_defines(false, mask.is_some() as u32),
                    &params,
                    &res,
                    groups,
                );
            }
        }
        // dQ = dS K, dK = dS^T Q, dV = P^T dO (scale is folded into dS)
        // dS feeds two products: one texture copy for both
        let ds_tex = (dq.is_some() || dk.is_some())
            .then(|| texture_copy(&dp))
            .flatten();
        let dsv = (&dp, sv, ds_tex.as_ref());
        if let Some(dq) = dq {
            per_head(
                dsv,
                (k.t, kv, tex.of(k)),
                (dq.t, head_view(dq, d.tq, d.dh, b0)),
                false,
                false,
                n,
                d.heads,
            );
        }
        if let Some(dk) = dk {
            per_head(
                dsv,
                (q.t, qv, tex.of(q)),
                (dk.t, head_view(dk, d.tk, d.dh, b0)),
                true,
                false,
                n,
                d.heads,
            );
        }
        if let Some(dv) = dv {
            // the kept P is unchanged by the kernel above, so its copy serves here too
            per_head(
                (&s, sv, saved.and(s_tex.as_ref())),
                (d_o, dov, tex.of(do_op)),
                (dv.t, head_view(dv, d.tk, d.dh, b0)),
                true,
                false,
                n,
                d.heads,
            );
        }
    }
    Ok(())
}
