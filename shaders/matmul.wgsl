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
// TM % 4 == 0), WGX x WGY invocations per workgroup, TA, TB.
//
// matmul_vec4 reads A and B as vec4 along their contiguous axis (the host checks those axes
// are multiples of 4); matmul_scalar handles every other shape. Out-of-range rows and
// columns are clamped on load and skipped on store, so any M, N, K works.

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
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

@group(0) @binding(1) var<storage, read> a4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b4: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> a1: array<f32>;
@group(0) @binding(2) var<storage, read> b1: array<f32>;

const TN4: u32 = TN / 4u;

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

@compute @workgroup_size(WGX, WGY, 1)
fn matmul_vec4(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let m0 = (wg.y * WGY + lid.y) * TM;
    let n0 = (wg.x * WGX + lid.x) * TN;
    if (m0 >= p.m || n0 >= p.n) {
        return;
    }
    let abase = (wg.z * p.a_stride + p.a_off) / 4u;
    let bbase = (wg.z * p.b_stride + p.b_off) / 4u;
    let k4n = (p.k + 3u) / 4u;
    let m4 = p.m / 4u;
    let n4 = p.n / 4u;
    let lda4 = p.lda / 4u;
    let ldb4 = p.ldb / 4u;
    var acc: array<vec4<f32>, TM * TN4>;
    for (var k4 = 0u; k4 < k4n; k4++) {
        let k = k4 * 4u;
        // ar[i] = A[m0 + i, k .. k + 4]
        var ar: array<vec4<f32>, TM>;
        if (TA == 0u) {
            for (var i = 0u; i < TM; i++) {
                let row = min(m0 + i, p.m - 1u);
                ar[i] = a4[abase + row * lda4 + k4];
            }
        } else {
            for (var kk = 0u; kk < 4u; kk++) {
                let kr = k + kk;
                let ok = kr < p.k;
                let krc = min(kr, p.k - 1u);
                for (var i4 = 0u; i4 < TM / 4u; i4++) {
                    let col4 = min(m0 / 4u + i4, m4 - 1u);
                    let v = select(vec4<f32>(0.0), a4[abase + krc * lda4 + col4], ok);
                    ar[i4 * 4u][kk] = v.x;
                    ar[i4 * 4u + 1u][kk] = v.y;
                    ar[i4 * 4u + 2u][kk] = v.z;
                    ar[i4 * 4u + 3u][kk] = v.w;
                }
            }
        }
        // br[kk * TN4 + j4] = B[k + kk, n0 + 4 j4 .. + 4]
        var br: array<vec4<f32>, 4u * TN4>;
        if (TB == 0u) {
            for (var kk = 0u; kk < 4u; kk++) {
                let kr = k + kk;
                let ok = kr < p.k;
                let krc = min(kr, p.k - 1u);
                for (var j4 = 0u; j4 < TN4; j4++) {
                    let col4 = min(n0 / 4u + j4, n4 - 1u);
                    br[kk * TN4 + j4] = select(vec4<f32>(0.0), b4[bbase + krc * ldb4 + col4], ok);
                }
            }
        } else {
            for (var j = 0u; j < TN; j++) {
                let row = min(n0 + j, p.n - 1u);
                let v = b4[bbase + row * ldb4 + k4];
                br[j / 4u][j % 4u] = v.x;
                br[TN4 + j / 4u][j % 4u] = v.y;
                br[2u * TN4 + j / 4u][j % 4u] = v.z;
                br[3u * TN4 + j / 4u][j % 4u] = v.w;
            }
        }
        for (var i = 0u; i < TM; i++) {
            for (var kk = 0u; kk < 4u; kk++) {
                let av = vec4<f32>(ar[i][kk]);
                for (var j4 = 0u; j4 < TN4; j4++) {
                    acc[i * TN4 + j4] = fma(av, br[kk * TN4 + j4], acc[i * TN4 + j4]);
                }
            }
        }
    }
    let cbase = wg.z * p.c_stride + p.c_off;
    for (var i = 0u; i < TM; i++) {
        let row = m0 + i;
        if (row >= p.m) {
            break;
        }
        for (var j = 0u; j < TN; j++) {
            let col = n0 + j;
            if (col < p.n) {
                store(row, col, cbase, acc[i * TN4 + j / 4u][j % 4u]);
            }
        }
    }
}

fn a_at(base: u32, row: u32, k: u32) -> f32 {
    if (TA == 0u) {
        return a1[base + row * p.lda + k];
    }
    return a1[base + k * p.lda + row];
}

fn b_at(base: u32, k: u32, col: u32) -> f32 {
    if (TB == 0u) {
        return b1[base + k * p.ldb + col];
    }
    return b1[base + col * p.ldb + k];
}

@compute @workgroup_size(WGX, WGY, 1)
fn matmul_scalar(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let m0 = (wg.y * WGY + lid.y) * TM;
    let n0 = (wg.x * WGX + lid.x) * TN;
    if (m0 >= p.m || n0 >= p.n) {
        return;
    }
    let abase = wg.z * p.a_stride + p.a_off;
    let bbase = wg.z * p.b_stride + p.b_off;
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
    let cbase = wg.z * p.c_stride + p.c_off;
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
@group(0) @binding(1) var<storage, read> dc: array<f32>;
@group(0) @binding(2) var<storage, read_write> db: array<f32>;

@compute @workgroup_size(64)
fn bias_backward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let col = gid.x;
    if (col >= sp.cols) {
        return;
    }
    var s = 0.0;
    for (var r = 0u; r < sp.rows; r++) {
        s += dc[r * sp.cols + col];
    }
    if (sp.accumulate != 0u) {
        s += db[col];
    }
    db[col] = s;
}
