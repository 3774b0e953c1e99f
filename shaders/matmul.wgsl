// Batched matmul C[b] = op(A[b]) * op(B[b]) (+ bias[n]) (+ C[b] when accumulating), and the
// bias gradient. op(A) is M x K, stored M x K (TA = 0) or K x M (TA = 1); op(B) is K x N,
// stored K x N (TB = 0) or N x K (TB = 1). Row-major throughout.
//
// Backward of C = A B is two more calls of the same kernel: dA = dC B^T, dB = A^T dC
// (see kernels::matmul), so forward and backward share one register-tiled loop.
//
// Operands may be column ranges of wider row-major tensors (the q and v parts of a packed
// qkv projection): lda/ldb/ldc are the stored row strides and a_off/b_off/c_off the element
// offsets of the first used element, so LoRA can add into a slice without copies.
//
// Host-defined constants (prepended): TM x TN outputs per invocation (TN % 4 == 0,
// TM % 4 == 0), WGX x WGY invocations per workgroup, TA, TB, TEX, TEXW, and the vec4 kernels'
// form (kernels::matmul's Form): KS (op(B)'s row k scaled by kscale[k], i.e.
// C = op(A) diag(kscale) op(B); a LayerScale folded into the backward of the product after
// it), EPI and PRE (the epilogue, below) and ACC (C += instead of C =; matmul_scalar reads
// p.accumulate instead). They are constants, not uniforms, because llvmpipe runs both sides
// of every branch under a lane mask: a uniform's epilogue cost every output all of them.
//
// matmul_vec4 also has fused epilogues (EPI, on v = acc + bias): 1 GELU, c = gelu(v), v
// kept in aux_out when PRE (the backward's input); 2 LayerScale + residual,
// c = aux + gamma * v (gamma [N], aux the residual, C's shape); 3 GELU gradient,
// c = v * gelu'(aux) (aux the pre-activation, C's shape). Each is the same f32 arithmetic as
// the separate kernels (elementwise.wgsl's GELU, tokens.wgsl's layer_scale, add).
//
// matmul_vec4 reads A and B as vec4 along their contiguous axis and writes C as vec4 (the host
// checks those axes are multiples of 4, or that the operand's rows have finite padding up to a
// multiple of 4: attention's score rows); matmul_scalar handles every other shape.
// Out-of-range rows and columns are clamped on load and skipped on store, so any M, N, K
// works (a padded C's last vec4 may write into its padding).

struct Params {
    m: u32,
    n: u32,
    k: u32,
    // batch strides in elements (0 broadcasts one operand over the batch)
    a_stride: u32,
    b_stride: u32,
    c_stride: u32,
    has_bias: u32,
    accumulate: u32,
    lda: u32,
    ldb: u32,
    ldc: u32,
    a_off: u32,
    b_off: u32,
    c_off: u32,
    // each batch entry holds `heads` products, head h starting h * x_hstride elements after
    // the entry's first element (attention's per-head products over column ranges)
    heads: u32,
    a_hstride: u32,
    b_hstride: u32,
    c_hstride: u32,
    // the product's tiles: column tiles, row tiles, blocks (batch * heads)
    col_tiles: u32,
    row_tiles: u32,
    blocks: u32,
}

// The (row tile, column tile, block) of an invocation: the product's col_tiles x row_tiles
// x blocks tiles in one linear order over the whole dispatch, columns fastest, so that no
// lane idles on narrow or ragged products (an attention head's 136 x 136 scores: 9 x 5
// tiles of 32 x 16 per head, 64 heads); a block past the last means no tile.
fn tile_of(wg: vec3<u32>, lid: vec3<u32>, nwg: vec3<u32>) -> vec3<u32> {
    let t = (wg.x + wg.y * nwg.x) * (WGX * WGY) + lid.y * WGX + lid.x;
    let per_block = p.col_tiles * p.row_tiles;
    return vec3<u32>((t % per_block) / p.col_tiles, t % p.col_tiles, t / per_block);
}

// First element of operand block z = batch * heads + head.
fn block_start(z: u32, stride: u32, hstride: u32, off: u32) -> u32 {
    return (z / p.heads) * stride + (z % p.heads) * hstride + off;
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

@group(0) @binding(1) var<storage, read> a4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b4: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> a1: array<f32>;
@group(0) @binding(2) var<storage, read> b1: array<f32>;
@group(0) @binding(1) var texa: texture_storage_2d<rgba32float, read>;
@group(0) @binding(2) var texb: texture_storage_2d<rgba32float, read>;
@group(0) @binding(3) var<storage, read> bias4: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> c4: array<vec4<f32>>;
// epilogue operands (matmul_vec4): aux in C's layout, gamma [N], kscale [K], and the
// pre-activation out. With TEX = 1, aux is a texture copy and binding 6 a texture copy of
// gamma (EPI = 2) or of kscale (KS; no form has both): a storage-buffer load inside the k
// loop costs llvmpipe a loop over the lanes (twice the product's time).
@group(0) @binding(5) var aux_tex: texture_storage_2d<rgba32float, read>;
@group(0) @binding(5) var<storage, read> aux_in4: array<vec4<f32>>;
@group(0) @binding(6) var vec_tex: texture_storage_2d<rgba32float, read>;
@group(0) @binding(6) var<storage, read> gamma4: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read> kscale: array<f32>;
@group(0) @binding(8) var<storage, read_write> aux_out4: array<vec4<f32>>;

const INV_SQRT_2: f32 = 0.7071067811865476;
const INV_SQRT_2PI: f32 = 0.3989422804014327;

// erf by Abramowitz and Stegun 7.1.26, exactly as elementwise.wgsl (GELU must match it).
fn erf4(x: vec4<f32>) -> vec4<f32> {
    let z = abs(x);
    let t = 1.0 / (1.0 + 0.3275911 * z);
    let poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))));
    return sign(x) * (1.0 - poly * exp(-z * z));
}

fn gamma_at(col4: u32) -> vec4<f32> {
//@if TEX
    return textureLoad(vec_tex, flat(col4));
//@end
//@if 1 - TEX
    return gamma4[col4];
//@end
}

fn aux4(i4: u32) -> vec4<f32> {
//@if TEX
    return textureLoad(aux_tex, flat(i4));
//@end
//@if 1 - TEX
    return aux_in4[i4];
//@end
}

// The epilogue of one output vec4 (C vec4 index i4, column vec4 col4); v = acc + bias.
fn epilogue(v: vec4<f32>, i4: u32, col4: u32) -> vec4<f32> {
    switch EPI {
        case 1u: {
            if (PRE != 0u) {
                aux_out4[i4] = v;
            }
            return 0.5 * v * (1.0 + erf4(v * INV_SQRT_2));
        }
        case 2u: {
            return aux4(i4) + v * gamma_at(col4);
        }
        case 3u: {
            let x = aux4(i4);
            let cdf = 0.5 * (1.0 + erf4(x * INV_SQRT_2));
            let pdf = INV_SQRT_2PI * exp(-0.5 * x * x);
            return v * (cdf + x * pdf);
        }
        default: {
            return v;
        }
    }
}


fn store(row: u32, col: u32, cbase: u32, v: f32) {
    var out = v;
    if (p.has_bias != 0u) {
        out += bias[col];
    }
    let idx = cbase + row * p.ldc + col;
    if (p.accumulate != 0u) {
        out += c[idx];
    }
    c[idx] = out;
}

// Texel of vec4 index t in a flat operand texture (device::FLAT_TEXELS = TEXW per row).
fn flat(t: u32) -> vec2<u32> {
    return vec2<u32>(t % TEXW, t / TEXW);
}

// Register tile written with //@for blocks that the host unrolls (device::unroll): llvmpipe
// does not unroll loops, and a loop-indexed private array would live in memory.
// TEX = 1 reads A and B from flat rgba32float texture copies of their buffers, bound as read-only
// storage textures: on llvmpipe an image load is inlined, where a storage-buffer load loops
// over the lanes and a sampled texel fetch is a call with per-lane mip-level handling. Stores are vec4 (the host checks N, ldc, c_off and the C batch stride
// are multiples of 4).
@compute @workgroup_size(WGX, WGY, 1)
fn matmul_vec4(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let tile = tile_of(wg, lid, nwg);
    let m0 = tile.x * TM;
    let n0 = tile.y * TN;
    let tz = tile.z;
    if (tz >= p.blocks || m0 >= p.m || n0 >= p.n) {
        return;
    }
    // vec4 indices of the blocks' first elements; rows are scaled by the row stride
    let abase = block_start(tz, p.a_stride, p.a_hstride, p.a_off) / 4u;
    let bbase = block_start(tz, p.b_stride, p.b_hstride, p.b_off) / 4u;
    let lda4 = p.lda / 4u;
    let ldb4 = p.ldb / 4u;
    let k4n = (p.k + 3u) / 4u;
//@for i in 0..TM
//@for j in 0..TN/4
    var acc{i}_{j} = vec4<f32>(0.0);
//@end
//@end
    // Clamped row (or vec4 column) offsets: edge tiles re-read the last row instead of
    // branching, and their extra outputs are never stored.
//@if 1 - TA
//@for i in 0..TM
    let ra{i} = abase + min(m0 + {i}u, p.m - 1u) * lda4;
//@end
//@end
//@if TA
//@for i in 0..TM/4
    let ca{i} = abase + min(m0 / 4u + {i}u, (p.m + 3u) / 4u - 1u);
//@end
//@end
//@if 1 - TB
//@for j in 0..TN/4
    let cb{j} = bbase + min(n0 / 4u + {j}u, (p.n + 3u) / 4u - 1u);
//@end
//@end
//@if TB
//@for j in 0..TN
    let rb{j} = bbase + min(n0 + {j}u, p.n - 1u) * ldb4;
//@end
//@end
    for (var k4 = 0u; k4 < k4n; k4++) {
        let k = k4 * 4u;
        // bv{kk}_{j} = B[k + kk, n0 + 4 j .. + 4], all of them first
//@if 1 - TB
//@for kk in 0..4
        let kb{kk} = min(k + {kk}u, p.k - 1u) * ldb4;
        let okb{kk} = k + {kk}u < p.k;
//@for j in 0..TN/4
//@if TEX
        let bv{kk}_{j} = select(vec4<f32>(0.0), textureLoad(texb, flat(cb{j} + kb{kk})), okb{kk});
//@end
//@if 1 - TEX
        let bv{kk}_{j} = select(vec4<f32>(0.0), b4[cb{j} + kb{kk}], okb{kk});
//@end
//@end
//@end
//@end
//@if TB
//@for j in 0..TN
//@if TEX
        let tb{j} = textureLoad(texb, flat(rb{j} + k4));
//@end
//@if 1 - TEX
        let tb{j} = b4[rb{j} + k4];
//@end
//@end
//@for kk in 0..4
//@for j in 0..TN/4
        let bv{kk}_{j} = vec4<f32>(tb{4*j}[{kk}], tb{4*j+1}[{kk}], tb{4*j+2}[{kk}], tb{4*j+3}[{kk}]);
//@end
//@end
//@end
//@if KS
        // op(B) row k + kk scaled by kscale[k + kk] (rows past K are zero anyway)
//@if TEX
        // the host binds this texture only where K % 4 == 0, so texel k4 holds kscale[k ..]
        let ks = textureLoad(vec_tex, flat(k4));
//@end
//@for kk in 0..4
//@if TEX
        let ks{kk} = ks[{kk}];
//@end
//@if 1 - TEX
        let ks{kk} = kscale[min(k + {kk}u, p.k - 1u)];
//@end
//@for j in 0..TN/4
        let bs{kk}_{j} = bv{kk}_{j} * ks{kk};
//@end
//@end
//@end
//@if 1 - KS
//@for kk in 0..4
//@for j in 0..TN/4
        let bs{kk}_{j} = bv{kk}_{j};
//@end
//@end
//@end
//@if TA
//@for kk in 0..4
        let ka{kk} = min(k + {kk}u, p.k - 1u) * lda4;
        let oka{kk} = k + {kk}u < p.k;
//@end
//@end
        // then A four rows at a time, each used right away: av{i} = A[m0 + i, k .. k + 4]
        // (locals must not shadow the a4/b4 buffers). Per row and column group the four k
        // steps run back to back, so an accumulator stays in registers across them.
//@for g in 0..TM/4
//@if 1 - TA
//@for c in 0..4
//@if TEX
        let av{g*4+c} = textureLoad(texa, flat(ra{g*4+c} + k4));
//@end
//@if 1 - TEX
        let av{g*4+c} = a4[ra{g*4+c} + k4];
//@end
//@end
//@end
//@if TA
//@for kk in 0..4
//@if TEX
        let ta{kk}_{g} = select(vec4<f32>(0.0), textureLoad(texa, flat(ca{g} + ka{kk})), oka{kk});
//@end
//@if 1 - TEX
        let ta{kk}_{g} = select(vec4<f32>(0.0), a4[ca{g} + ka{kk}], oka{kk});
//@end
//@end
//@for c in 0..4
        let av{g*4+c} = vec4<f32>(ta0_{g}[{c}], ta1_{g}[{c}], ta2_{g}[{c}], ta3_{g}[{c}]);
//@end
//@end
//@for c in 0..4
//@for j in 0..TN/4
//@for kk in 0..4
        acc{g*4+c}_{j} = fma(vec4<f32>(av{g*4+c}[{kk}]), bs{kk}_{j}, acc{g*4+c}_{j});
//@end
//@end
//@end
//@end
    }
    // vec4 stores; bias loaded once per column group
    let cbase4 = block_start(tz, p.c_stride, p.c_hstride, p.c_off) / 4u;
//@for j in 0..TN/4
    var badd{j} = vec4<f32>(0.0);
    if (p.has_bias != 0u) {
        badd{j} = bias4[min(n0 / 4u + {j}u, (p.n + 3u) / 4u - 1u)];
    }
//@end
//@for i in 0..TM
    if (m0 + {i}u < p.m) {
        let crow{i} = cbase4 + (m0 + {i}u) * (p.ldc / 4u) + n0 / 4u;
//@for j in 0..TN/4
        if (n0 + {4*j}u < p.n) {
            var v{i}_{j} = acc{i}_{j} + badd{j};
            if (ACC != 0u) {
                v{i}_{j} += c4[crow{i} + {j}u];
            }
            c4[crow{i} + {j}u] = epilogue(v{i}_{j}, crow{i} + {j}u, n0 / 4u + {j}u);
        }
//@end
    }
//@end
}

// Element i of A or B: with TEX = 1 from its texel of the flat texture copy (the scalar
// kernel's odd shapes have no vec4 axis; an image load still beats a storage-buffer load).
fn a_el(i: u32) -> f32 {
//@if TEX
    return textureLoad(texa, flat(i / 4u))[i % 4u];
//@end
//@if 1 - TEX
    return a1[i];
//@end
}

fn b_el(i: u32) -> f32 {
//@if TEX
    return textureLoad(texb, flat(i / 4u))[i % 4u];
//@end
//@if 1 - TEX
    return b1[i];
//@end
}

fn a_at(base: u32, row: u32, k: u32) -> f32 {
    if (TA == 0u) {
        return a_el(base + row * p.lda + k);
    }
    return a_el(base + k * p.lda + row);
}

fn b_at(base: u32, k: u32, col: u32) -> f32 {
    if (TB == 0u) {
        return b_el(base + k * p.ldb + col);
    }
    return b_el(base + col * p.ldb + k);
}

@compute @workgroup_size(WGX, WGY, 1)
fn matmul_scalar(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let tile = tile_of(wg, lid, nwg);
    let m0 = tile.x * TM;
    let n0 = tile.y * TN;
    let tz = tile.z;
    if (tz >= p.blocks || m0 >= p.m || n0 >= p.n) {
        return;
    }
    let abase = block_start(tz, p.a_stride, p.a_hstride, p.a_off);
    let bbase = block_start(tz, p.b_stride, p.b_hstride, p.b_off);
    var acc: array<f32, TM * TN>;
    for (var k = 0u; k < p.k; k++) {
        var ar: array<f32, TM>;
        for (var i = 0u; i < TM; i++) {
            ar[i] = a_at(abase, min(m0 + i, p.m - 1u), k);
        }
        for (var j = 0u; j < TN; j++) {
            let bv = b_at(bbase, k, min(n0 + j, p.n - 1u));
            for (var i = 0u; i < TM; i++) {
                acc[i * TN + j] = fma(ar[i], bv, acc[i * TN + j]);
            }
        }
    }
    let cbase = block_start(tz, p.c_stride, p.c_hstride, p.c_off);
    for (var i = 0u; i < TM; i++) {
        let row = m0 + i;
        if (row >= p.m) {
            break;
        }
        for (var j = 0u; j < TN; j++) {
            let col = n0 + j;
            if (col < p.n) {
                store(row, col, cbase, acc[i * TN + j]);
            }
        }
    }
}

// db[n] = sum over rows r of dC[r, n] (rows = batch * M). One invocation per column; rows
// are summed in chunks of 4 so the sum order does not depend on the adapter.
struct SumParams {
    rows: u32,
    cols: u32,
    accumulate: u32,
}
@group(0) @binding(0) var<uniform> sp: SumParams;
//@input dc 1
@group(0) @binding(2) var<storage, read_write> db: array<f32>;

@compute @workgroup_size(64)
fn bias_backward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let col = gid.x;
    if (col >= sp.cols) {
        return;
    }
    var s = 0.0;
    for (var r = 0u; r < sp.rows; r++) {
        s += dc(r * sp.cols + col);
    }
    if (sp.accumulate != 0u) {
        s += db[col];
    }
    db[col] = s;
}

// bias_backward with four columns an invocation where cols % 4 == 0: one texel of dC per
// row for the four (the same serial sums, column by column); 16 invocations a workgroup so
// that a few hundred columns still span cores.
@group(0) @binding(2) var<storage, read_write> db4: array<vec4<f32>>;

@compute @workgroup_size(16)
fn bias_backward_quads(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c4 = gid.x;
    let cols4 = sp.cols / 4u;
    if (c4 >= cols4) {
        return;
    }
    var s = vec4<f32>(0.0);
    for (var r = 0u; r < sp.rows; r++) {
        s += dc4(r * cols4 + c4);
    }
    if (sp.accumulate != 0u) {
        s += db4[c4];
    }
    db4[c4] = s;
}

// ---- matmul_tiled: the GPU kernel (Tuning::mm_tiled) ----
// One workgroup computes a BM x BN block of C (BM = WGY * TM, BN = WGX * TN); invocation
// (x, y) holds TM rows (y * TM ..) by TN columns (x * TN ..) of it in registers. K is walked
// in steps of BK: the workgroup first loads op(A)'s BM x BK and op(B)'s BK x BN tiles into
// workgroup memory with vec4 loads (every invocation a few), both stored k-major so that an
// invocation reads its TM values of A and TN values of B at one k as vec4s, then every
// invocation runs BK rank-1 updates out of workgroup memory. Same operands, views, bias,
// accumulation, k-scale and epilogues as matmul_vec4, the same clamped loads (edge blocks
// re-read the last row or column; their extra outputs are never stored), and k past K reads
// as zero. The host checks that the two tiles fit the adapter's workgroup memory.
//@if TILED
const BM: u32 = WGY * TM;
const BN: u32 = WGX * TN;
const BK: u32 = 16u;
const NT: u32 = WGX * WGY;
// sa[k * BM / 4 + m / 4] = op(A)[m .. m + 4, k]; sb[k * BN / 4 + n / 4] = op(B)[k, n .. n + 4]
var<workgroup> sa: array<vec4<f32>, BK * BM / 4u>;
var<workgroup> sb: array<vec4<f32>, BK * BN / 4u>;

@compute @workgroup_size(WGX, WGY, 1)
fn matmul_tiled(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(local_invocation_index) tid: u32, @builtin(num_workgroups) nwg: vec3<u32>) {
    // the block of this workgroup: the tiles of every product in one linear order, columns
    // fastest (as tile_of, one tile per workgroup); uniform, so the barriers below are too
    let t = wg.x + wg.y * nwg.x;
    let per_block = p.col_tiles * p.row_tiles;
    let tz = t / per_block;
    let bm = ((t % per_block) / p.col_tiles) * BM;
    let bn = (t % p.col_tiles) * BN;
    if (tz >= p.blocks) {
        return;
    }
    let abase = block_start(tz, p.a_stride, p.a_hstride, p.a_off) / 4u;
    let bbase = block_start(tz, p.b_stride, p.b_hstride, p.b_off) / 4u;
    let lda4 = p.lda / 4u;
    let ldb4 = p.ldb / 4u;
    let k4n = (p.k + 3u) / 4u;
    let m4n = (p.m + 3u) / 4u;
    let n4n = (p.n + 3u) / 4u;
//@for i in 0..TM
//@for j in 0..TN/4
    var acc{i}_{j} = vec4<f32>(0.0);
//@end
//@end
    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        // op(A)'s tile
//@if 1 - TA
        // stored M x K: vec4s along k, written transposed
        for (var e = tid; e < BM * BK / 4u; e += NT) {
            let m = e / (BK / 4u);
            let kq = e % (BK / 4u);
            let kk = k0 + kq * 4u;
            let v = a4[abase + min(bm + m, p.m - 1u) * lda4 + min(kk / 4u, k4n - 1u)];
            let ok = vec4<u32>(kk, kk + 1u, kk + 2u, kk + 3u) < vec4<u32>(p.k);
            let w = select(vec4<f32>(0.0), v, ok);
//@for c in 0..4
            sa[(kq * 4u + {c}u) * (BM / 4u) + m / 4u][m % 4u] = w[{c}];
//@end
        }
//@end
//@if TA
        // stored K x M: vec4s along m, as they are
        for (var e = tid; e < BM * BK / 4u; e += NT) {
            let kr = e / (BM / 4u);
            let mq = e % (BM / 4u);
            let kk = k0 + kr;
            let v = a4[abase + min(kk, p.k - 1u) * lda4 + min(bm / 4u + mq, m4n - 1u)];
            sa[e] = select(vec4<f32>(0.0), v, kk < p.k);
        }
//@end
        // op(B)'s tile (rows scaled by kscale with KS)
//@if 1 - TB
        // stored K x N: vec4s along n, as they are
        for (var e = tid; e < BN * BK / 4u; e += NT) {
            let kr = e / (BN / 4u);
            let nq = e % (BN / 4u);
            let kk = k0 + kr;
            let kc = min(kk, p.k - 1u);
            var v = b4[bbase + kc * ldb4 + min(bn / 4u + nq, n4n - 1u)];
//@if KS
            v *= kscale[kc];
//@end
            sb[e] = select(vec4<f32>(0.0), v, kk < p.k);
        }
//@end
//@if TB
        // stored N x K: vec4s along k, written transposed
        for (var e = tid; e < BN * BK / 4u; e += NT) {
            let n = e / (BK / 4u);
            let kq = e % (BK / 4u);
            let kk = k0 + kq * 4u;
            let v = b4[bbase + min(bn + n, p.n - 1u) * ldb4 + min(kk / 4u, k4n - 1u)];
            let ok = vec4<u32>(kk, kk + 1u, kk + 2u, kk + 3u) < vec4<u32>(p.k);
            let w = select(vec4<f32>(0.0), v, ok);
//@for c in 0..4
//@if KS
            sb[(kq * 4u + {c}u) * (BN / 4u) + n / 4u][n % 4u] = w[{c}] * kscale[min(kk + {c}u, p.k - 1u)];
//@end
//@if 1 - KS
            sb[(kq * 4u + {c}u) * (BN / 4u) + n / 4u][n % 4u] = w[{c}];
//@end
//@end
        }
//@end
        workgroupBarrier();
        for (var kr = 0u; kr < BK; kr++) {
//@for g in 0..TM/4
            let av{g} = sa[kr * (BM / 4u) + lid.y * (TM / 4u) + {g}u];
//@end
//@for j in 0..TN/4
            let bv{j} = sb[kr * (BN / 4u) + lid.x * (TN / 4u) + {j}u];
//@end
//@for i in 0..TM
//@for j in 0..TN/4
            acc{i}_{j} = fma(vec4<f32>(av{i/4}[{i%4}]), bv{j}, acc{i}_{j});
//@end
//@end
        }
        workgroupBarrier();
    }
    let m0 = bm + lid.y * TM;
    let n0 = bn + lid.x * TN;
    let cbase4 = block_start(tz, p.c_stride, p.c_hstride, p.c_off) / 4u;
//@for j in 0..TN/4
    var badd{j} = vec4<f32>(0.0);
    if (p.has_bias != 0u) {
        badd{j} = bias4[min(n0 / 4u + {j}u, n4n - 1u)];
    }
//@end
//@for i in 0..TM
    if (m0 + {i}u < p.m) {
        let crow{i} = cbase4 + (m0 + {i}u) * (p.ldc / 4u) + n0 / 4u;
//@for j in 0..TN/4
        if (n0 + {4*j}u < p.n) {
            var v{i}_{j} = acc{i}_{j} + badd{j};
            if (ACC != 0u) {
                v{i}_{j} += c4[crow{i} + {j}u];
            }
            c4[crow{i} + {j}u] = epilogue(v{i}_{j}, crow{i} + {j}u, n0 / 4u + {j}u);
        }
//@end
    }
//@end
}
//@end
