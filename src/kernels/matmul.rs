//! Batched matmul with either operand transposed, optional bias and accumulation, and its
//! backward (two more matmuls plus the bias column sum).
use crate::device::{gpu, Params};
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
    let (ba, ra, ca) = dims(OP, "A", a)?;
    let (bb, rb, cb) = dims(OP, "B", b)?;
    let (m, ka) = if spec.trans_a { (ca, ra) } else { (ra, ca) };
    let (kb, n) = if spec.trans_b { (cb, rb) } else { (rb, cb) };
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
    if ba != bb && ba != 1 && bb != 1 {
        return shape_err(
            OP,
            format!("batch sizes differ: A {:?}, B {:?}", a.shape(), b.shape()),
        );
    }
    let k = ka;
    let batch = ba.max(bb);
    let out_shape: Vec<usize> = if a.rank() == 3 || b.rank() == 3 {
        vec![batch, m, n]
    } else {
        vec![m, n]
    };
    if let Some(bias) = spec.bias {
        bias.expect(OP, "bias", &[n])?;
    }
    let c = match spec.accumulate {
        Some(c) => {
            c.expect(OP, "accumulator", &out_shape)?;
            c.clone()
        }
        None => Tensor::empty(&out_shape),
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
    let a_stride = if ba == 1 { 0 } else { m * k };
    let b_stride = if bb == 1 { 0 } else { k * n };
    // vec4 loads need the contiguous axis of each operand (and the batch strides) in fours.
    let a_contig = if spec.trans_a { m } else { k };
    let b_contig = if spec.trans_b { k } else { n };
    let vec4 = a_contig % 4 == 0 && b_contig % 4 == 0;
    let g = gpu();
    let defines = tile_defines(spec.trans_a, spec.trans_b);
    let (tm, tn) = g.tuning.mm_tile;
    let (wgx, wgy) = g.tuning.mm_workgroup;
    let params = Params::new()
        .u(m)
        .u(n)
        .u(k)
        .u(a_stride)
        .u(b_stride)
        .u(m * n)
        .u(spec.bias.is_some() as usize)
        .u(spec.accumulate.is_some() as usize);
    let bias_buf = spec.bias.map_or(&g.dummy, |b| b.buffer());
    let groups = [
        (n as u32).div_ceil(wgx * tn),
        (m as u32).div_ceil(wgy * tm),
        batch as u32,
    ];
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
fn tile_defines(trans_a: bool, trans_b: bool) -> [(&'static str, u32); 6] {
    let t = gpu().tuning;
    [
        ("TM", t.mm_tile.0),
        ("TN", t.mm_tile.1),
        ("WGX", t.mm_workgroup.0),
        ("WGY", t.mm_workgroup.1),
        ("TA", trans_a as u32),
        ("TB", trans_b as u32),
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
        &tile_defines(false, false),
        &Params::new().u(dc.rows()).u(n).u(acc.is_some() as usize),
        &[dc.buffer(), out.buffer()],
        [(n as u32).div_ceil(64), 1, 1],
    );
    Ok(out)
}
