//! Deterministic reductions (fixed summation order, no atomics): whole-tensor sum, mean and sum of
//! squares into a [1] tensor, row sums/means over the last axis, column sums over rows.
//! Inputs above one chunk take two dispatches (chunk partials, then one workgroup over them).
use crate::device::{split_groups, Kernel, Params};
use crate::error::shape_err;
use crate::kernel;
use crate::tensor::{DType, Tensor};
use crate::Result;

kernel!(SUM_PARTIAL, "reduce", "sum_partial", [Input, ReadWrite]);
kernel!(SUMSQ_PARTIAL, "reduce", "sumsq_partial", [Input, ReadWrite]);
kernel!(
    NORM_FINALIZE,
    "reduce",
    "norm_finalize",
    [Input, ReadWrite, ReadWrite, ReadWrite]
);
kernel!(
    FLAG_NONFINITE,
    "reduce",
    "flag_nonfinite",
    [Input, ReadWrite]
);
kernel!(ROWS_SUM, "reduce", "rows_sum", [Input, ReadWrite]);
kernel!(COLS_SUM, "reduce", "cols_sum", [Input, ReadWrite]);

/// Elements per workgroup in a first pass: 256 invocations x 16 serial adds each.
pub(crate) const CHUNK: usize = 4096;
/// Up to this many rows, column sums take one pass (one serial sum per column).
pub(crate) const SERIAL_ROWS: usize = 256;
/// Rows at least this long get a whole workgroup each instead of one invocation, unless
/// there are at least MANY_ROWS of them (then one invocation per row keeps every core busy
/// and skips the workgroup tree, which costs more than the adds on software adapters).
const WIDE_ROW: usize = 256;
const MANY_ROWS: usize = 1024;

/// Parameters of sum_partial / sumsq_partial / norm_finalize, in reduce.wgsl order.
pub(crate) struct ChunkParams {
    pub n: usize,
    pub chunk: usize,
    pub out_offset: usize,
    pub scale: f32,
    pub square: bool,
    pub flag_offset: usize,
    pub max_norm: f32,
}

impl ChunkParams {
    pub(crate) fn new(n: usize, chunk: usize, scale: f32) -> Self {
        ChunkParams {
            n,
            chunk,
            out_offset: 0,
            scale,
            square: false,
            flag_offset: 0,
            max_norm: 0.0,
        }
    }
    pub(crate) fn params(&self) -> Params {
        Params::new()
            .u(self.n)
            .u(self.chunk)
            .u(self.out_offset)
            .f(self.scale)
            .u(self.square as usize)
            .u(self.flag_offset)
            .f(self.max_norm)
    }
}

/// Record `k` over `groups` workgroups (linear index split over x and y).
pub(crate) fn dispatch_groups(k: &'static Kernel, p: &Params, tensors: &[&Tensor], groups: usize) {
    super::launch(k, &[], p, tensors, split_groups(groups.max(1) as u32));
}

/// Record a chunked reduction over `n` elements of `inputs` and finish it into a fresh [1]
/// tensor holding scale * total. `k` writes one partial per `chunk` elements into its last
/// binding, times the scale it is given; `params(chunk, scale)` builds its parameters.
/// Up to CHUNK elements take one dispatch, more take a second one over the partials.
pub(crate) fn reduce_to_scalar(
    k: &'static Kernel,
    inputs: &[&Tensor],
    n: usize,
    scale: f32,
    params: impl Fn(usize, f32) -> Params,
) -> Result<Tensor> {
    let out = Tensor::empty(&[1])?;
    if n == 0 {
        out.fill_zero();
        return Ok(out);
    }
    let mut bufs = inputs.to_vec();
    if n <= CHUNK {
        bufs.push(&out);
        dispatch_groups(k, &params(n, scale), &bufs, 1);
        return Ok(out);
    }
    let groups = n.div_ceil(CHUNK);
    let partials = Tensor::empty(&[groups])?;
    bufs.push(&partials);
    dispatch_groups(k, &params(CHUNK, 1.0), &bufs, groups);
    sum_partials_into(&partials, groups, scale, &out);
    Ok(out)
}

/// out[0] = scale * sum(partials[0..count]), one workgroup, fixed order.
pub(crate) fn sum_partials_into(partials: &Tensor, count: usize, scale: f32, out: &Tensor) {
    let p = ChunkParams::new(count, count, scale).params();
    dispatch_groups(&SUM_PARTIAL, &p, &[partials, out], 1);
}

fn whole(x: &Tensor, square: bool, scale: f32) -> Result<Tensor> {
    let n = x.numel();
    reduce_to_scalar(&SUM_PARTIAL, &[x], n, scale, |chunk, s| {
        let mut p = ChunkParams::new(n, chunk, s);
        p.square = square;
        p.params()
    })
}

fn check_f32(op: &'static str, x: &Tensor) -> Result<()> {
    x.expect_dtype(op, "input", DType::F32)
}

/// Sum of all elements, as a [1] tensor (0 for an empty tensor).
pub fn sum(x: &Tensor) -> Result<Tensor> {
    check_f32("sum", x)?;
    whole(x, false, 1.0)
}

/// Mean of all elements, as a [1] tensor.
pub fn mean(x: &Tensor) -> Result<Tensor> {
    check_f32("mean", x)?;
    if x.numel() == 0 {
        return shape_err("mean", format!("mean of an empty tensor {:?}", x.shape()));
    }
    let inv = (1.0 / x.numel() as f64) as f32;
    whole(x, false, inv)
}

/// Sum of squares of all elements, as a [1] tensor.
pub fn sum_squares(x: &Tensor) -> Result<Tensor> {
    check_f32("sum_squares", x)?;
    whole(x, true, 1.0)
}

/// Shape without the last axis ([1] for a rank-1 input).
fn without_last(shape: &[usize]) -> Vec<usize> {
    if shape.len() <= 1 {
        vec![1]
    } else {
        shape[..shape.len() - 1].to_vec()
    }
}

fn rows_reduce(op: &'static str, x: &Tensor, mean: bool) -> Result<Tensor> {
    check_f32(op, x)?;
    let cols = x.last_dim();
    if x.rank() == 0 || cols == 0 {
        return shape_err(
            op,
            format!("needs a non-empty last axis, got {:?}", x.shape()),
        );
    }
    let rows = x.rows();
    let out = Tensor::empty(&without_last(x.shape()))?;
    if rows == 0 {
        return Ok(out);
    }
    let scale = if mean {
        (1.0 / cols as f64) as f32
    } else {
        1.0
    };
    if cols >= WIDE_ROW && rows < MANY_ROWS {
        let p = ChunkParams::new(rows * cols, cols, scale).params();
        dispatch_groups(&SUM_PARTIAL, &p, &[x, &out], rows);
    } else {
        let p = Params::new().u(rows).u(cols).u(0).f(scale);
        let groups = split_groups(rows.div_ceil(256) as u32);
        super::launch(&ROWS_SUM, &[], &p, &[x, &out], groups);
    }
    Ok(out)
}

/// Sum over the last axis: [.., C] -> [..] (a rank-1 input gives [1]).
pub fn sum_rows(x: &Tensor) -> Result<Tensor> {
    rows_reduce("sum_rows", x, false)
}

/// Mean over the last axis: [.., C] -> [..] (a rank-1 input gives [1]).
pub fn mean_rows(x: &Tensor) -> Result<Tensor> {
    rows_reduce("mean_rows", x, true)
}

fn cols_pass(x: &Tensor, rows: usize, cols: usize, rows_per_block: usize, out: &Tensor) {
    let p = Params::new().u(rows).u(cols).u(rows_per_block).f(1.0);
    let n = rows.div_ceil(rows_per_block) * cols;
    let groups = split_groups(n.div_ceil(256) as u32);
    super::launch(&COLS_SUM, &[], &p, &[x, out], groups);
}

/// Sum over all rows of the (rows, last axis) view: [.., C] -> [C].
pub fn sum_cols(x: &Tensor) -> Result<Tensor> {
    const OP: &str = "sum_cols";
    check_f32(OP, x)?;
    let cols = x.last_dim();
    if x.rank() == 0 || cols == 0 {
        return shape_err(
            OP,
            format!("needs a non-empty last axis, got {:?}", x.shape()),
        );
    }
    let rows = x.rows();
    let out = Tensor::empty(&[cols])?;
    if rows == 0 {
        out.fill_zero();
    } else if rows <= SERIAL_ROWS {
        cols_pass(x, rows, cols, rows, &out);
    } else {
        // about sqrt(rows) blocks of about sqrt(rows) rows: both passes stay short.
        let per_block = (rows as f64).sqrt().ceil() as usize;
        let blocks = rows.div_ceil(per_block);
        let partials = Tensor::empty(&[blocks, cols])?;
        cols_pass(x, rows, cols, per_block, &partials);
        cols_pass(&partials, blocks, cols, blocks, &out);
    }
    Ok(out)
}
