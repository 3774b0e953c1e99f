//! Batched matmul with either operand transposed, optional bias and accumulation, and its
//! backward (two more matmuls plus the bias column sum).
use super::texture_copy;
use crate::device::{
    gpu, split_groups, BufSlice, Params, PooledTexture, Resource, Tuning, Work, FLAT_TEXELS,
};
use crate::error::shape_err;
use crate::kernel;
use crate::tensor::Tensor;
use crate::Result;

kernel!(
    MM_VEC4,
    "matmul",
    "matmul_vec4",
    [Read, Read, Read, ReadWrite, Read, Read, Read, ReadWrite]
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
    [Texture, Texture, Read, ReadWrite, Texture, Texture, Read, ReadWrite]
);
kernel!(
    MM_SCALAR_TEX,
    "matmul",
    "matmul_scalar",
    [Texture, Texture, Read, ReadWrite]
);
// The GPU kernel (Tuning::mm_tiled): K tiles in workgroup memory, same bindings as MM_VEC4.
kernel!(
    MM_TILED,
    "matmul",
    "matmul_tiled",
    [Read, Read, Read, ReadWrite, Read, Read, Read, ReadWrite]
);
kernel!(BIAS_BWD, "matmul", "bias_backward", [Input, ReadWrite]);
// four columns an invocation (cols % 4 == 0)
kernel!(
    BIAS_BWD4,
    "matmul",
    "bias_backward_quads",
    [Input, ReadWrite]
);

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

/// Where a matmul operand lies in its tensor: each batch entry holds `heads` blocks of
/// `rows` x `cols` with row stride `ld`; block (b, h) starts at element
/// `offset + b * batch_stride + h * head_stride`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct View {
    pub rows: usize,
    pub cols: usize,
    pub ld: usize,
    pub batch_stride: usize,
    pub head_stride: usize,
    pub offset: usize,
    /// Each row has finite padding up to `cols` rounded to 4 (within `ld`), which vec4
    /// loads may read and, for C, stores may overwrite (attention's score rows for a key
    /// count that is not a multiple of 4).
    pub pad: bool,
}

impl View {
    /// The columns a vec4 access touches: `cols`, or rounded up to 4 when padded.
    fn span(&self) -> usize {
        match self.pad {
            true => self.cols.next_multiple_of(4),
            false => self.cols,
        }
    }

    /// One past the last element the view touches over `batch` x `heads` blocks.
    fn extent(&self, batch: usize, heads: usize) -> usize {
        if self.rows == 0 || self.cols == 0 {
            return 0;
        }
        self.offset
            + (batch - 1) * self.batch_stride
            + (heads - 1) * self.head_stride
            + (self.rows - 1) * self.ld
            + self.span()
    }

    /// Every stride and offset a multiple of 4 (vec4 loads and stores).
    fn fours(&self) -> bool {
        [
            self.ld,
            self.batch_stride,
            self.head_stride,
            self.offset,
            self.span(),
        ]
        .iter()
        .all(|v| v % 4 == 0)
    }
}

/// One batched product over views: C[z] = op(A[z]) op(B[z]) (+ bias) (+ C[z] when
/// accumulating) for z over batch x heads. Shapes are checked by the caller; `product`
/// checks that every view stays inside its tensor.
pub(crate) struct Product<'a> {
    pub a: &'a Tensor,
    pub av: View,
    pub b: &'a Tensor,
    pub bv: View,
    pub c: &'a Tensor,
    pub cv: View,
    pub batch: usize,
    pub heads: usize,
    pub trans_a: bool,
    pub trans_b: bool,
    pub bias: Option<&'a Tensor>,
    pub accumulate: bool,
    /// Texture copies of A / B made earlier (`operand_texture`), reused instead of copying.
    pub a_tex: Option<&'a PooledTexture>,
    pub b_tex: Option<&'a PooledTexture>,
    /// Work fused into the product (the vec4 kernel only: `product` returns false without
    /// recording anything where it cannot fuse).
    pub fused: Fused<'a>,
}

/// Work fused into a product (shaders/matmul.wgsl, matmul_vec4).
#[derive(Clone, Copy, Default)]
pub(crate) struct Fused<'a> {
    pub epi: Epi<'a>,
    /// op(B)'s row k scaled by kscale[k] ([K]): C = op(A) diag(kscale) op(B).
    pub kscale: Option<&'a Tensor>,
}

/// An epilogue on v = acc + bias, per output element. Its tensors have C's shape (C a whole
/// tensor, not accumulated into).
#[derive(Clone, Copy, Default)]
pub(crate) enum Epi<'a> {
    #[default]
    None,
    /// c = gelu(v); v also into `pre`.
    Gelu { pre: Option<&'a Tensor> },
    /// c = residual + gamma * v, gamma [N].
    ScaleResidual {
        gamma: &'a Tensor,
        residual: &'a Tensor,
    },
    /// c = v * gelu'(u).
    GeluGrad { u: &'a Tensor },
}

impl Epi<'_> {
    fn code(&self) -> u32 {
        match self {
            Epi::None => 0,
            Epi::Gelu { .. } => 1,
            Epi::ScaleResidual { .. } => 2,
            Epi::GeluGrad { .. } => 3,
        }
    }
    /// The C-shaped tensor the epilogue reads.
    fn aux_in(&self) -> Option<&Tensor> {
        match *self {
            Epi::ScaleResidual { residual, .. } => Some(residual),
            Epi::GeluGrad { u } => Some(u),
            _ => None,
        }
    }
}

/// A 16-byte scratch bound where a read-write binding is unused (the device's dummy is bound
/// read-only in the same dispatch, and one buffer cannot be both).
fn dummy_rw() -> &'static Tensor {
    static T: std::sync::OnceLock<Tensor> = std::sync::OnceLock::new();
    T.get_or_init(|| Tensor::empty(&[4]).expect("a 16-byte tensor"))
}

/// The view of a rank-2 or rank-3 tensor's column range, one head.
pub(super) fn stored(
    op: &'static str,
    what: &str,
    t: &Tensor,
    cols: Option<(usize, usize)>,
) -> Result<(usize, View)> {
    let (batch, rows, width) = match *t.shape() {
        [r, c] => (1, r, c),
        [b, r, c] => (b, r, c),
        ref s => return shape_err(op, format!("{what} must be rank 2 or 3, got {s:?}")),
    };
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
    let view = View {
        rows,
        cols: used,
        ld: width,
        batch_stride: if batch == 1 { 0 } else { rows * width },
        head_stride: 0,
        offset,
        pad: false,
    };
    Ok((batch, view))
}

/// C = op(A) op(B) (+ bias) (+ C). A rank-2 operand is shared across the other's batch.
pub fn matmul_spec(a: &Tensor, b: &Tensor, spec: MatmulSpec) -> Result<Tensor> {
    const OP: &str = "matmul";
    let (a_batch, av) = stored(OP, "A", a, spec.a_cols)?;
    let (b_batch, bv) = stored(OP, "B", b, spec.b_cols)?;
    let (m, ka) = if spec.trans_a {
        (av.cols, av.rows)
    } else {
        (av.rows, av.cols)
    };
    let (kb, n) = if spec.trans_b {
        (bv.cols, bv.rows)
    } else {
        (bv.rows, bv.cols)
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
    if a_batch != b_batch && a_batch != 1 && b_batch != 1 {
        return shape_err(
            OP,
            format!("batch sizes differ: A {:?}, B {:?}", a.shape(), b.shape()),
        );
    }
    let batch = a_batch.max(b_batch);
    if let Some(bias) = spec.bias {
        bias.expect(OP, "bias", &[n])?;
    }
    let (c, cv) = match spec.accumulate {
        Some(c) => {
            let (c_batch, cv) = stored(OP, "accumulator", c, spec.c_cols)?;
            if cv.rows != m || cv.cols != n || c_batch != batch {
                return shape_err(
                    OP,
                    format!(
                        "accumulator {:?} (columns {:?}) cannot hold a {batch} x {m} x {n} result",
                        c.shape(),
                        spec.c_cols
                    ),
                );
            }
            (c.clone(), cv)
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
            let c = Tensor::empty(&shape)?;
            let (_, cv) = stored(OP, "C", &c, None)?;
            (c, cv)
        }
    };
    if ka == 0 && spec.accumulate.is_none() {
        c.fill_zero();
        return Ok(c);
    }
    product(&Product {
        a,
        av,
        b,
        bv,
        c: &c,
        cv,
        batch,
        heads: 1,
        trans_a: spec.trans_a,
        trans_b: spec.trans_b,
        bias: spec.bias,
        accumulate: spec.accumulate.is_some(),
        a_tex: None,
        b_tex: None,
        fused: Fused::default(),
    })?;
    Ok(c)
}

/// Record one `Product`: the texture kernel where both operands can be textures, else the
/// vec4 kernel where every axis allows, else the scalar one. With fused work (`p.fused`) only
/// the vec4 kernels apply: false, with nothing recorded, where they do not.
/// A's and B's textures: the caller's (`a_tex`, `b_tex`) or copies made here and kept in
/// `made`; A and B of one buffer (q and k of a packed qkv) share one copy. None where either
/// cannot be a texture.
fn operand_textures<'a>(
    p: &'a Product,
    made: &'a mut [Option<PooledTexture>; 2],
) -> Option<(&'a PooledTexture, &'a PooledTexture)> {
    let shared = p.a.same_storage(p.b);
    if p.a_tex.is_none() {
        made[0] = texture_copy(p.a);
    }
    if p.b_tex.is_none() && !shared {
        made[1] = texture_copy(p.b);
    }
    let [made_a, made_b] = &*made;
    let ta = p.a_tex.or(made_a.as_ref())?;
    let tb = p.b_tex.or(made_b.as_ref()).or(shared.then_some(ta))?;
    Some((ta, tb))
}

pub(crate) fn product(p: &Product) -> Result<bool> {
    const OP: &str = "matmul";
    let (m, k) = if p.trans_a {
        (p.av.cols, p.av.rows)
    } else {
        (p.av.rows, p.av.cols)
    };
    let n = if p.trans_b { p.bv.rows } else { p.bv.cols };
    for (what, t, v) in [("A", p.a, p.av), ("B", p.b, p.bv), ("C", p.c, p.cv)] {
        if v.extent(p.batch, p.heads) > t.numel() {
            return shape_err(OP, format!("{what} view {v:?} overruns {:?}", t.shape()));
        }
    }
    let fused = p.fused.kscale.is_some() || !matches!(p.fused.epi, Epi::None);
    if fused {
        let whole_c = p.cv.offset == 0
            && p.cv.ld == n
            && p.cv.rows * p.cv.cols * p.batch * p.heads == p.c.numel();
        let shaped = |t: &Tensor| t.numel() == p.c.numel();
        let ok = whole_c
            && !p.accumulate
            && p.heads == 1
            && p.fused.epi.aux_in().is_none_or(shaped)
            && match p.fused.epi {
                Epi::Gelu { pre } => pre.is_none_or(shaped),
                Epi::ScaleResidual { gamma, .. } => gamma.numel() == n,
                _ => true,
            }
            && p.fused.kscale.is_none_or(|s| s.numel() == k)
            // the k-scale only with no epilogue or GELU' (Form::all)
            && (p.fused.kscale.is_none()
                || matches!(p.fused.epi, Epi::None | Epi::GeluGrad { .. }));
        if !ok {
            return shape_err(
                OP,
                "fused epilogue operands do not fit the product".to_string(),
            );
        }
    }
    if m == 0 || n == 0 || p.batch * p.heads == 0 {
        return Ok(true);
    }
    // vec4 loads and stores need the contiguous axis of each operand and of C, and every
    // stride and offset, in multiples of four.
    // (a padded operand's contiguous axis counts as its rounded span, see `View::pad`)
    let a_contig_ok = p.av.pad || if p.trans_a { m % 4 == 0 } else { k % 4 == 0 };
    let b_contig_ok = p.bv.pad || if p.trans_b { k % 4 == 0 } else { n % 4 == 0 };
    let vec4 = p.av.fours() && p.bv.fours() && p.cv.fours() && a_contig_ok && b_contig_ok;
    if fused && !vec4 {
        return Ok(false);
    }
    let g = gpu();
    let pre = match p.fused.epi {
        Epi::Gelu { pre } => pre,
        _ => None,
    };
    let params = Params::new()
        .u(m)
        .u(n)
        .u(k)
        .u(p.av.batch_stride)
        .u(p.bv.batch_stride)
        .u(p.cv.batch_stride)
        .u(p.bias.is_some() as usize)
        .u(p.accumulate as usize)
        .u(p.av.ld)
        .u(p.bv.ld)
        .u(p.cv.ld)
        .u(p.av.offset)
        .u(p.bv.offset)
        .u(p.cv.offset)
        .u(p.heads)
        .u(p.av.head_stride)
        .u(p.bv.head_stride)
        .u(p.cv.head_stride);
    // the scalar kernel (odd shapes: a planner head's 6 or 30 columns) keeps its tile in a
    // loop-indexed array, which llvmpipe compiles slowly for big tiles (~1 s at 32x16) and
    // which these small products do not need
    let (tm, tn) = match vec4 {
        true => register_tile(&g.tuning, m, n, p.batch * p.heads),
        false => SCALAR_TILE,
    };
    // the workgroup-tiled kernel where the tuning asks for it and its tiles fit; it reads
    // storage buffers, so not where the texture kernel applies
    let tiled = vec4
        && g.tuning.mm_tiled
        && !g.tuning.textures
        && tiled_fits(&g.tuning, g.limits.max_compute_workgroup_storage_size);
    // every tile of every block in one linear order over the dispatch (matmul.wgsl's
    // tile_of): no lane idles on narrow or ragged products; a tile of the tiled kernel is a
    // workgroup's block
    let (bm, bn) = match tiled {
        true => (tm * g.tuning.mm_workgroup.1, tn * g.tuning.mm_workgroup.0),
        false => (tm, tn),
    };
    let (col_tiles, row_tiles) = (n.div_ceil(bn as usize), m.div_ceil(bm as usize));
    let tiles = col_tiles * row_tiles * p.batch * p.heads;
    let (wgx, wgy) = match tiled {
        true => g.tuning.mm_workgroup,
        false => register_workgroup(&g.tuning, tiles),
    };
    let params = params.u(col_tiles).u(row_tiles).u(p.batch * p.heads);
    let groups = match tiled {
        true => split_groups(tiles as u32),
        false => split_groups(tiles.div_ceil((wgx * wgy) as usize) as u32),
    };
    let dummy = BufSlice::whole(&g.dummy);
    let bias_buf = p.bias.map_or(dummy, |b| b.slice());
    let gamma_buf = match p.fused.epi {
        Epi::ScaleResidual { gamma, .. } => gamma.slice(),
        _ => dummy,
    };
    let ks_buf = p.fused.kscale.map_or(dummy, |t| t.slice());
    let pre_buf = pre.unwrap_or(dummy_rw()).slice();
    let form = Form {
        kscale: p.fused.kscale.is_some(),
        epi: p.fused.epi.code(),
        pre: pre.is_some(),
        acc: p.accumulate,
    };
    // the shader-variant test checks what `variants` lists
    debug_assert!(!vec4 || Form::all().contains(&form), "{form:?} not listed");
    let z = p.batch * p.heads;
    g.note_work(|| Work {
        shape: match z {
            1 => format!("{m}x{n}x{k}"),
            _ => format!("{m}x{n}x{k} x{z}"),
        },
        flops: 2.0 * (m * n * k * z) as f64,
        bytes: 4.0 * (z * (m * k + k * n + m * n * (1 + p.accumulate as usize))) as f64,
    });
    if vec4 && g.tuning.textures {
        let mut made = [None, None];
        let ops = operand_textures(p, &mut made);
        let aux = p.fused.epi.aux_in().map(texture_copy);
        // binding 6: gamma's or kscale's copy (no form has both)
        let vector = match p.fused.epi {
            Epi::ScaleResidual { gamma, .. } => Some(gamma),
            _ => p.fused.kscale,
        };
        let vec_copy = vector.map(texture_copy);
        if let (Some((ta, tb)), None | Some(Some(_)), None | Some(Some(_))) = (ops, &aux, &vec_copy)
        {
            fn view_or<'t>(
                c: &'t Option<Option<PooledTexture>>,
                or: &'t PooledTexture,
            ) -> &'t wgpu::TextureView {
                c.as_ref().and_then(Option::as_ref).unwrap_or(or).view()
            }
            let res = [
                Resource::Texture(ta.view()),
                Resource::Texture(tb.view()),
                Resource::Buffer(bias_buf),
                Resource::Buffer(p.c.slice()),
                Resource::Texture(view_or(&aux, ta)),
                Resource::Texture(view_or(&vec_copy, ta)),
                Resource::Buffer(dummy),
                Resource::Buffer(pre_buf),
            ];
            let defines = tile_defines(
                &g.tuning,
                p.trans_a,
                p.trans_b,
                true,
                (tm, tn),
                (wgx, wgy),
                form,
            );
            g.dispatch_resources(&MM_TEX, &defines, &params, &res, groups);
            return Ok(true);
        }
    }
    if vec4 {
        // the tiled and the register kernel bind the same buffers
        let (kernel, defines) = match tiled {
            true => (
                &MM_TILED,
                tiled_defines(&g.tuning, p.trans_a, p.trans_b, form),
            ),
            false => (
                &MM_VEC4,
                tile_defines(
                    &g.tuning,
                    p.trans_a,
                    p.trans_b,
                    false,
                    (tm, tn),
                    (wgx, wgy),
                    form,
                ),
            ),
        };
        let aux_buf = p.fused.epi.aux_in().map_or(dummy, |t| t.slice());
        g.dispatch(
            kernel,
            &defines,
            &params,
            &[
                p.a.slice(),
                p.b.slice(),
                bias_buf,
                p.c.slice(),
                aux_buf,
                gamma_buf,
                ks_buf,
                pre_buf,
            ],
            groups,
        );
    } else {
        // the scalar kernel reads its form from the uniforms, and its operands from texture
        // copies where the tuning has them
        let mut made = [None, None];
        let copies = match g.tuning.textures {
            true => operand_textures(p, &mut made),
            false => None,
        };
        let defines = tile_defines(
            &g.tuning,
            p.trans_a,
            p.trans_b,
            copies.is_some(),
            (tm, tn),
            (wgx, wgy),
            Form::default(),
        );
        match copies {
            Some((ta, tb)) => {
                let res = [
                    Resource::Texture(ta.view()),
                    Resource::Texture(tb.view()),
                    Resource::Buffer(bias_buf),
                    Resource::Buffer(p.c.slice()),
                ];
                g.dispatch_resources(&MM_SCALAR_TEX, &defines, &params, &res, groups);
            }
            None => g.dispatch(
                &MM_SCALAR,
                &defines,
                &params,
                &[p.a.slice(), p.b.slice(), bias_buf, p.c.slice()],
                groups,
            ),
        }
    }
    Ok(true)
}

/// Every matmul shader `t` can request: the vec4 kernel read from buffers and from textures,
/// the scalar kernel and the bias gradient, over both operand layouts and, for the vec4
/// kernel, the k-scale (a fused product, never scalar).
pub(crate) fn variants(t: &Tuning, out: &mut Vec<crate::device::Variant>) {
    use crate::device::Variant;
    // the tuning's workgroup, and one row of it for products of few tiles
    let mut workgroups = vec![t.mm_workgroup];
    if t.mm_workgroup.1 > 1 {
        workgroups.push((t.mm_workgroup.0, 1));
    }
    for ta in [false, true] {
        for tb in [false, true] {
            for &wg in &workgroups {
                for form in Form::all() {
                    out.push(Variant::new(
                        &MM_VEC4,
                        tile_defines(t, ta, tb, false, t.mm_tile, wg, form),
                    ));
                    out.push(Variant::new(
                        &MM_TEX,
                        tile_defines(t, ta, tb, true, t.mm_tile, wg, form),
                    ));
                }
                // the small tile (products of few tiles, with one-row workgroups, and
                // ragged ones)
                let small = small_tile(t);
                if small != t.mm_tile {
                    for form in Form::all() {
                        for (k, tex) in [(&MM_VEC4, false), (&MM_TEX, true)] {
                            out.push(Variant::new(
                                k,
                                tile_defines(t, ta, tb, tex, small, wg, form),
                            ));
                        }
                    }
                }
                // the scalar kernel reads its form from the uniforms
                out.push(Variant::new(
                    &MM_SCALAR,
                    tile_defines(t, ta, tb, false, SCALAR_TILE, wg, Form::default()),
                ));
                out.push(Variant::new(
                    &MM_SCALAR_TEX,
                    tile_defines(t, ta, tb, true, SCALAR_TILE, wg, Form::default()),
                ));
            }
        }
    }
    // (the host picks it only where its tiles fit the adapter; the WebGPU default here)
    let webgpu = wgpu::Limits::default().max_compute_workgroup_storage_size;
    if t.mm_tiled && !t.textures && tiled_fits(t, webgpu) {
        for ta in [false, true] {
            for tb in [false, true] {
                for form in Form::all() {
                    out.push(Variant::new(&MM_TILED, tiled_defines(t, ta, tb, form)));
                }
            }
        }
    }
    for tex in [false, true] {
        let defs = super::launch_defines(&layout_defines(t, false, false), tex);
        out.push(Variant::new(&BIAS_BWD, defs.clone()));
        out.push(Variant::new(&BIAS_BWD4, defs));
    }
}

/// K rows per workgroup-memory tile of matmul_tiled (matmul.wgsl's BK).
const TILED_BK: u32 = 16;

/// Whether matmul_tiled's two tiles (BM x BK and BK x BN floats) fit `bytes` of workgroup
/// memory with this tuning's tile and workgroup.
pub(crate) fn tiled_fits(t: &Tuning, bytes: u32) -> bool {
    let (bm, bn) = (
        t.mm_tile.0 * t.mm_workgroup.1,
        t.mm_tile.1 * t.mm_workgroup.0,
    );
    (bm + bn) * TILED_BK * 4 <= bytes
}

/// Workgroups a register-tiled product wants at least: a 2-core CPU adapter runs one
/// workgroup per thread, so a product of one or two workgroups (a 128 x 128 weight
/// gradient is 32 tiles of 32 x 16) leaves a core idle.
const MIN_WORKGROUPS: usize = 8;

/// The register-tiled kernel's workgroup for a product of `tiles` tiles: the tuning's, or
/// one row of it where that would give fewer than `MIN_WORKGROUPS` workgroups (tile_of
/// spreads the tiles over the dispatch either way).
fn register_workgroup(t: &Tuning, tiles: usize) -> (u32, u32) {
    let (x, y) = t.mm_workgroup;
    match tiles.div_ceil((x * y) as usize) < MIN_WORKGROUPS {
        true => (x, 1),
        false => (x, y),
    }
}

/// The register tile of products whose tuning tiles would leave lanes idle (LoRA's weight
/// gradients, 128 x 16 outputs over K = 4352: four tiles of 32 x 16 for 16 lanes on two
/// cores). Every tile sums each output over k in the same order, so the numbers are equal.
const SMALL_TILE: (u32, u32) = (8, 8);

/// Tiles a register-tiled product wants at least before it takes `SMALL_TILE`.
const MIN_TILES: usize = 16;

/// How many times the outputs of `SMALL_TILE`'s padded blocks the tuning's tile may compute
/// before the small tile is cheaper: its many operand loads per multiply-add cost it ~1.2x
/// per output on llvmpipe, so the 33-row products of the scene rows and the decoder (tiles
/// of 32 x 16 compute 64 x 48 of a 33 x 33 score block, 8 x 8 tiles 40 x 40) take it, the
/// 136-token ones (160 x 144 against 136 x 136) do not.
const SMALL_TILE_WASTE: f64 = 1.5;

/// The tuning's register tile, or `SMALL_TILE` where that gives fewer than `MIN_TILES`
/// tiles for an m x n product of `blocks` blocks and the small one gives more, or where the
/// tuning's tile pads m x n to over `SMALL_TILE_WASTE` times the small one's padding.
fn register_tile(t: &Tuning, m: usize, n: usize, blocks: usize) -> (u32, u32) {
    let count = |(tm, tn): (u32, u32)| m.div_ceil(tm as usize) * n.div_ceil(tn as usize) * blocks;
    let padded = |tile: (u32, u32)| (count(tile) * (tile.0 * tile.1) as usize) as f64;
    let small = small_tile(t);
    let few = count(t.mm_tile) < MIN_TILES && count(small) > count(t.mm_tile);
    match few || padded(t.mm_tile) > SMALL_TILE_WASTE * padded(small) {
        true => small,
        false => t.mm_tile,
    }
}

/// `SMALL_TILE`, no bigger than the tuning's tile.
fn small_tile(t: &Tuning) -> (u32, u32) {
    (SMALL_TILE.0.min(t.mm_tile.0), SMALL_TILE.1.min(t.mm_tile.1))
}

/// matmul_tiled's constants: the vec4 kernel's, with TILED = 1.
fn tiled_defines(t: &Tuning, trans_a: bool, trans_b: bool, form: Form) -> Vec<(&'static str, u32)> {
    let mut d = tile_defines(t, trans_a, trans_b, false, t.mm_tile, t.mm_workgroup, form);
    d[7].1 = 1;
    d
}

/// Outputs per invocation of the scalar kernel.
const SCALAR_TILE: (u32, u32) = (4, 4);

/// What a product does besides the sum, fixed when its shader is compiled: the k-scale, the
/// epilogue (`Epi::code`), whether GELU keeps its pre-activation, and whether C is added to.
/// Compile-time, not uniforms, because llvmpipe runs both sides of every branch under a lane
/// mask: with the epilogue chosen at run time every output paid for all of them.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct Form {
    pub kscale: bool,
    pub epi: u32,
    pub pre: bool,
    pub acc: bool,
}

impl Form {
    /// Every form `product` can record (fused epilogues never accumulate).
    /// The k-scale comes only with the input gradient's forms (`linear_input_grad`: no
    /// epilogue, or GELU'), so that a texture kernel binds gamma or kscale, never both.
    fn all() -> Vec<Form> {
        let mut out = vec![];
        for (kscale, epi, pre, acc) in [
            (false, 0, false, false),
            (false, 0, false, true),
            (false, 1, false, false),
            (false, 1, true, false),
            (false, 2, false, false),
            (false, 3, false, false),
            (true, 0, false, false),
            (true, 3, false, false),
        ] {
            out.push(Form {
                kscale,
                epi,
                pre,
                acc,
            });
        }
        out
    }
}

/// The shader's compile-time constants: the tile, the operand layouts and the form.
fn tile_defines(
    t: &Tuning,
    trans_a: bool,
    trans_b: bool,
    tex: bool,
    tile: (u32, u32),
    workgroup: (u32, u32),
    form: Form,
) -> Vec<(&'static str, u32)> {
    let mut d = layout_defines(t, trans_a, trans_b).to_vec();
    d[0].1 = tile.0;
    d[1].1 = tile.1;
    d[2].1 = workgroup.0;
    d[3].1 = workgroup.1;
    d[6].1 = form.kscale as u32;
    d[8].1 = form.epi;
    d[9].1 = form.pre as u32;
    d[10].1 = form.acc as u32;
    d.extend([("TEX", tex as u32), ("TEXW", FLAT_TEXELS)]);
    d
}

/// Tiles, operand layouts and the kernel's form (KS, TILED, EPI, PRE, ACC), without the
/// texture choice (which `launch` adds).
fn layout_defines(t: &Tuning, trans_a: bool, trans_b: bool) -> [(&'static str, u32); 11] {
    [
        ("TM", t.mm_tile.0),
        ("TN", t.mm_tile.1),
        ("WGX", t.mm_workgroup.0),
        ("WGY", t.mm_workgroup.1),
        ("TA", trans_a as u32),
        ("TB", trans_b as u32),
        ("KS", 0),
        ("TILED", 0),
        ("EPI", 0),
        ("PRE", 0),
        ("ACC", 0),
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
    for (what, t) in [("A", a), ("B", b)] {
        if t.rank() != 2 {
            return shape_err(
                "matmul_backward",
                format!("{what} must be rank 2, got {:?}", t.shape()),
            );
        }
    }
    let (da, db) = matmul_backward_needed(a, b, trans_a, trans_b, dc, &[true, true])?;
    Ok((da.expect("asked for"), db.expect("asked for")))
}

/// The gradients of C = op(A) op(B) that `need` ([dA, dB]) asks for, in A's and B's stored
/// layout; with a rank-3 C a rank-2 operand's gradient comes per batch entry ([B, .., ..]).
pub fn matmul_backward_needed(
    a: &Tensor,
    b: &Tensor,
    trans_a: bool,
    trans_b: bool,
    dc: &Tensor,
    need: &[bool],
) -> Result<(Option<Tensor>, Option<Tensor>)> {
    // C = A B:       dA = dC B^T,  dB = A^T dC
    // C = A^T B:     dA = B dC^T,  dB = A dC
    // C = A B^T:     dA = dC B,    dB = dC^T A
    // C = A^T B^T:   dA = B^T dC^T, dB = dC^T A^T
    let da = need[0]
        .then(|| {
            if trans_a {
                matmul(b, dc, trans_b, true)
            } else {
                matmul(dc, b, false, !trans_b)
            }
        })
        .transpose()?;
    let db = need[1]
        .then(|| {
            if trans_b {
                matmul(dc, a, true, trans_a)
            } else {
                matmul(a, dc, !trans_a, false)
            }
        })
        .transpose()?;
    Ok((da, db))
}

/// db[n] = sum over all rows of dC (viewed as rows x N), optionally added into `acc`: one
/// serial sum per column, or with `Tuning::bias_two_pass` (GPUs) past 256 rows the two-pass
/// column sum of `reduce::sum_cols`.
pub fn bias_backward(dc: &Tensor, acc: Option<&Tensor>) -> Result<Tensor> {
    let n = dc.last_dim();
    if let Some(t) = acc {
        t.expect("bias_backward", "accumulator", &[n])?;
    }
    if gpu().tuning.bias_two_pass && dc.rows() > super::reduce::SERIAL_ROWS {
        let sums = super::reduce::sum_cols(dc)?;
        return match acc {
            Some(t) => {
                super::elementwise::axpy_inplace(t, 1.0, &sums)?;
                Ok(t.clone())
            }
            None => Ok(sums),
        };
    }
    let out = match acc {
        Some(t) => t.clone(),
        None => Tensor::empty(&[n])?,
    };
    let (kernel, groups) = match n % 4 {
        0 => (&BIAS_BWD4, (n as u32 / 4).div_ceil(16)),
        _ => (&BIAS_BWD, (n as u32).div_ceil(64)),
    };
    super::launch(
        kernel,
        &layout_defines(&gpu().tuning, false, false),
        &Params::new().u(dc.rows()).u(n).u(acc.is_some() as usize),
        &[dc, &out],
        [groups, 1, 1],
    );
    Ok(out)
}

/// C[row0 .. row0 + M, :] += A B for A [M, R], B [R, N] and C [rows, N] (rank 2): a low-rank
/// update of a row range of a weight (LoRA merged into a (out, in) weight at its output
/// rows).
pub fn accumulate_rows(c: &Tensor, row0: usize, a: &Tensor, b: &Tensor) -> Result<()> {
    const OP: &str = "accumulate_rows";
    let (&[rows, n], &[m, r], &[r2, n2]) = (c.shape(), a.shape(), b.shape()) else {
        return shape_err(
            OP,
            format!(
                "C {:?}, A {:?}, B {:?} must all be rank 2",
                c.shape(),
                a.shape(),
                b.shape()
            ),
        );
    };
    if r != r2 || n != n2 || row0 + m > rows {
        return shape_err(
            OP,
            format!(
                "A {:?} B {:?} do not fit rows {row0}.. of C {:?}",
                a.shape(),
                b.shape(),
                c.shape()
            ),
        );
    }
    let (_, av) = stored(OP, "A", a, None)?;
    let (_, bv) = stored(OP, "B", b, None)?;
    let cv = View {
        rows: m,
        cols: n,
        ld: n,
        batch_stride: 0,
        head_stride: 0,
        offset: row0 * n,
        pad: false,
    };
    product(&Product {
        a,
        av,
        b,
        bv,
        c,
        cv,
        batch: 1,
        heads: 1,
        trans_a: false,
        trans_b: false,
        bias: None,
        accumulate: true,
        a_tex: None,
        b_tex: None,
        fused: Fused::default(),
    })?;
    Ok(())
}
