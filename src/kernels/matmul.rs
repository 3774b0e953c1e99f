//! Batched matmul with either operand transposed, optional bias and accumulation, and its
//! backward (two more matmuls plus the bias column sum).
use crate::device::{gpu, Params, Resource};
use crate::error::shape_err;
use crate::kernel;
use crate::tensor::Tensor;
use crate::Result;

kernel!(
    MM_VEC4,
    "matmul",
    "matmul_vec4",
    [Read, Read, Read, ReadWrite]
);
kernel!(
    MM_SCALAR,
    "matmul",
    "matmul_scalar",
    [Read, Read, Read, ReadWrite]
);
// The same entry point compiled with TEX = 1 reads A and B through textures.
kernel!(
    MM_TEX,
    "matmul",
    "matmul_vec4",
    [Texture, Texture, Read, ReadWrite]
);
kernel!(BIAS_BWD, "matmul", "bias_backward", [Read, ReadWrite]);

/// How to read the operands and where the result goes.
#[derive(Clone, Copy, Default)]
pub struct MatmulSpec<'a> {
    /// A is stored K x M (use A^T).
    pub trans_a: bool,
    /// B is stored N x K (use B^T), e.g. a PyTorch (out, in) weight.
    pub trans_b: bool,
    /// Added to every row: shape [N].
    pub bias: Option<&'a Tensor>,
    /// Accumulate into this tensor (C += A B) instead of allocating a new one.
    pub accumulate: Option<&'a Tensor>,
    /// Use only columns `start..start + len` of the stored A / B / accumulator (e.g. the q
    /// part of a packed qkv tensor); the other columns are neither read nor written.
    pub a_cols: Option<(usize, usize)>,
    pub b_cols: Option<(usize, usize)>,
    pub c_cols: Option<(usize, usize)>,
}

/// A stored operand: batch, rows, used columns, row stride, batch stride, first element.
struct Stored {
    batch: usize,
    rows: usize,
    cols: usize,
    ld: usize,
    batch_stride: usize,
    offset: usize,
}

fn stored(
    op: &'static str,
    what: &str,
    t: &Tensor,
    cols: Option<(usize, usize)>,
) -> Result<Stored> {
    let (batch, rows, width) = dims(op, what, t)?;
    let (offset, used) = cols.unwrap_or((0, width));
    if offset + used > width {
        return shape_err(
            op,
            format!(
                "{what} columns {offset}..{} out of range for {:?}",
                offset + used,
                t.shape()
            ),
        );
    }
    Ok(Stored {
        batch,
        rows,
        cols: used,
        ld: width,
        batch_stride: if batch == 1 { 0 } else { rows * width },
        offset,
    })
}

/// (batch, rows, cols, batch stride) of a rank-2 or rank-3 operand.
fn dims(op: &'static str, what: &str, t: &Tensor) -> Result<(usize, usize, usize)> {
    match *t.shape() {
        [r, c] => Ok((1, r, c)),
        [b, r, c] => Ok((b, r, c)),
        ref s => shape_err(op, format!("{what} must be rank 2 or 3, got {s:?}")),
    }
}

/// C = op(A) op(B) (+ bias) (+ C). A rank-2 operand is shared across the other's batch.
pub fn matmul_spec(a: &Tensor, b: &Tensor, spec: MatmulSpec) -> Result<Tensor> {
    const OP: &str = "matmul";
    let sa = stored(OP, "A", a, spec.a_cols)?;
    let sb = stored(OP, "B", b, spec.b_cols)?;
    let (m, ka) = if spec.trans_a {
        (sa.cols, sa.rows)
    } else {
        (sa.rows, sa.cols)
    };
    let (kb, n) = if spec.trans_b {
        (sb.cols, sb.rows)
    } else {
        (sb.rows, sb.cols)
    };
    if ka != kb {
        return shape_err(
            OP,
            format!(
                "inner sizes differ: A {:?}{} times B {:?}{}",
                a.shape(),
                if spec.trans_a { "^T" } else { "" },
                b.shape(),
                if spec.trans_b { "^T" } else { "" }
            ),
        );
    }
    if sa.batch != sb.batch && sa.batch != 1 && sb.batch != 1 {
        return shape_err(
            OP,
            format!("batch sizes differ: A {:?}, B {:?}", a.shape(), b.shape()),
        );
    }
    let k = ka;
    let batch = sa.batch.max(sb.batch);
    if let Some(bias) = spec.bias {
        bias.expect(OP, "bias", &[n])?;
    }
    let (c, sc) = match spec.accumulate {
        Some(c) => {
            let sc = stored(OP, "accumulator", c, spec.c_cols)?;
            if sc.rows != m || sc.cols != n || sc.batch != batch {
                return shape_err(
                    OP,
                    format!(
                        "accumulator {:?} (columns {:?}) cannot hold a {batch} x {m} x {n} result",
                        c.shape(),
                        spec.c_cols
                    ),
                );
            }
            (c.clone(), sc)
        }
        None => {
            if spec.c_cols.is_some() {
                return shape_err(OP, "c_cols needs an accumulator".to_string());
            }
            let shape: Vec<usize> = if a.rank() == 3 || b.rank() == 3 {
                vec![batch, m, n]
            } else {
                vec![m, n]
            };
            let c = Tensor::empty(&shape);
            let sc = stored(OP, "C", &c, None)?;
            (c, sc)
        }
    };
    if m == 0 || n == 0 {
        return Ok(c);
    }
    if k == 0 {
        if spec.accumulate.is_none() {
            c.fill_zero();
        }
        return Ok(c);
    }
    // vec4 loads and stores need the contiguous axis of each operand and of C, its row
    // stride, offset and batch stride in multiples of four.
    let fours = |s: &Stored| {
        s.cols % 4 == 0 && s.ld % 4 == 0 && s.offset % 4 == 0 && s.batch_stride % 4 == 0
    };
    let a_contig_ok = if spec.trans_a { m % 4 == 0 } else { k % 4 == 0 };
    let b_contig_ok = if spec.trans_b { k % 4 == 0 } else { n % 4 == 0 };
    let vec4 = fours(&sa) && fours(&sb) && fours(&sc) && n % 4 == 0 && a_contig_ok && b_contig_ok;
    let g = gpu();
    let max_tex = g.limits.max_texture_dimension_2d as usize;
    let fits = |s: &Stored| s.ld % 64 == 0 && s.ld / 4 <= max_tex && s.batch * s.rows <= max_tex;
    let tex = vec4 && g.tuning.mm_textures && fits(&sa) && fits(&sb);
    let defines = tile_defines(spec.trans_a, spec.trans_b, tex);
    let (tm, tn) = g.tuning.mm_tile;
    let (wgx, wgy) = g.tuning.mm_workgroup;
    let params = Params::new()
        .u(m)
        .u(n)
        .u(k)
        .u(sa.batch_stride)
        .u(sb.batch_stride)
        .u(sc.batch_stride)
        .u(spec.bias.is_some() as usize)
        .u(spec.accumulate.is_some() as usize)
        .u(sa.ld)
        .u(sb.ld)
        .u(sc.ld)
        .u(sa.offset)
        .u(sb.offset)
        .u(sc.offset);
    let bias_buf = spec.bias.map_or(&g.dummy, |b| b.buffer());
    let groups = [
        (n as u32).div_ceil(wgx * tn),
        (m as u32).div_ceil(wgy * tm),
        batch as u32,
    ];
    if tex {
        let ta = g.buffer_to_texture(a.buffer(), (sa.batch * sa.rows) as u32, sa.ld as u32);
        let tb = g.buffer_to_texture(b.buffer(), (sb.batch * sb.rows) as u32, sb.ld as u32);
        let res = [
            Resource::Texture(ta.view()),
            Resource::Texture(tb.view()),
            Resource::Buffer(bias_buf),
            Resource::Buffer(c.buffer()),
        ];
        g.dispatch_resources(&MM_TEX, &defines, &params, &res, groups);
        return Ok(c);
    }
    let kernel = if vec4 { &MM_VEC4 } else { &MM_SCALAR };
    g.dispatch(
        kernel,
        &defines,
        &params,
        &[a.buffer(), b.buffer(), bias_buf, c.buffer()],
        groups,
    );
    Ok(c)
}

/// The shader's compile-time constants: per-adapter tiles and the operand layouts.
fn tile_defines(trans_a: bool, trans_b: bool, tex: bool) -> [(&'static str, u32); 7] {
    let t = gpu().tuning;
    [
        ("TM", t.mm_tile.0),
        ("TN", t.mm_tile.1),
        ("WGX", t.mm_workgroup.0),
        ("WGY", t.mm_workgroup.1),
        ("TA", trans_a as u32),
        ("TB", trans_b as u32),
        ("TEX", tex as u32),
    ]
}

/// C = op(A) op(B).
pub fn matmul(a: &Tensor, b: &Tensor, trans_a: bool, trans_b: bool) -> Result<Tensor> {
    matmul_spec(
        a,
        b,
        MatmulSpec {
            trans_a,
            trans_b,
            ..Default::default()
        },
    )
}

/// Gradients of C = op(A) op(B) for rank-2 A and B: (dA, dB), each in A's and B's stored layout.
pub fn matmul_backward(
    a: &Tensor,
    b: &Tensor,
    trans_a: bool,
    trans_b: bool,
    dc: &Tensor,
) -> Result<(Tensor, Tensor)> {
    // C = A B:       dA = dC B^T,  dB = A^T dC
    // C = A^T B:     dA = B dC^T,  dB = A dC
    // C = A B^T:     dA = dC B,    dB = dC^T A
    // C = A^T B^T:   dA = B^T dC^T, dB = dC^T A^T
    let da = if trans_a {
        matmul(b, dc, trans_b, true)?
    } else {
        matmul(dc, b, false, !trans_b)?
    };
    let db = if trans_b {
        matmul(dc, a, true, trans_a)?
    } else {
        matmul(a, dc, !trans_a, false)?
    };
    Ok((da, db))
}

/// db[n] = sum over all rows of dC (viewed as rows x N), optionally added into `acc`.
pub fn bias_backward(dc: &Tensor, acc: Option<&Tensor>) -> Result<Tensor> {
    let n = dc.last_dim();
    let out = match acc {
        Some(t) => {
            t.expect("bias_backward", "accumulator", &[n])?;
            t.clone()
        }
        None => Tensor::empty(&[n]),
    };
    gpu().dispatch(
        &BIAS_BWD,
        &tile_defines(false, false, false),
        &Params::new().u(dc.rows()).u(n).u(acc.is_some() as usize),
        &[dc.buffer(), out.buffer()],
        [(n as u32).div_ceil(64), 1, 1],
    );
    Ok(out)
}
