// Deterministic reductions: no atomics, and the summation order depends only on the sizes.
//
// sum_partial: workgroup g sums x (or its squares) over [g*chunk, min((g+1)*chunk, n)): each
// invocation a strided serial sum (of quads when chunk is a multiple of 4), then a fixed two-level sum in workgroup memory; it writes
// scale * total to out[out_offset + g]. A big tensor takes two dispatches: chunks -> partials,
// then one workgroup over the partials. With chunk = row length it is a row sum.
//
// sumsq_partial: sum of squares that also writes 1.0 at out[flag_offset + out_offset + g] when
// the chunk holds a NaN/Inf (checked on the elements, so a huge but finite gradient whose
// square overflows is not flagged). norm_finalize turns the partials of a list of gradients
// into the global norm, the clip factor and the non-finite flag.

struct Params {
    n: u32,
    chunk: u32,
    out_offset: u32,
    scale: f32,
    // sum_partial: sum squares instead
    square: u32,
    // sumsq_partial, norm_finalize: where the flag partials start (= number of partials)
    flag_offset: u32,
    max_norm: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
//@input x 1
@group(0) @binding(2) var<storage, read_write> out: array<f32>;
// norm_finalize: out = norm, scale_out = clip factor, flag = any non-finite.
@group(0) @binding(3) var<storage, read_write> scale_out: array<f32>;
@group(0) @binding(4) var<storage, read_write> flag: array<u32>;

const WG: u32 = 256u;

var<workgroup> scratch: array<f32, WG>;
var<workgroup> scratch2: array<f32, 16>;

// Sum of v over the workgroup in a fixed order; every invocation gets the total. Two levels
// (16 serial sums of 16, then one of 16) because each barrier is costly on software adapters.
fn block_sum(lid: u32, v: f32) -> f32 {
    scratch[lid] = v;
    workgroupBarrier();
    if (lid < 16u) {
        var acc = 0.0;
        for (var j = 0u; j < 16u; j++) {
            acc += scratch[lid * 16u + j];
        }
        scratch2[lid] = acc;
    }
    workgroupBarrier();
    var total = 0.0;
    for (var j = 0u; j < 16u; j++) {
        total += scratch2[j];
    }
    workgroupBarrier();
    return total;
}

fn is_nonfinite(v: f32) -> bool {
    // exponent all ones: Inf or NaN (WGSL has no isnan; bits survive fast-math folding)
    return (bitcast<u32>(v) & 0x7f800000u) == 0x7f800000u;
}

fn group_index(wg: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wg.x + wg.y * nwg.x;
}

@compute @workgroup_size(WG)
fn sum_partial(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let lid = lid3.x;
    let g = group_index(wg, nwg);
    let start = g * p.chunk;
    let end = min(start + p.chunk, p.n);
    var acc = 0.0;
    if (p.chunk % 4u == 0u) {
        // aligned chunks: a quad (one texel on CPU adapters) per read
        var acc4 = vec4<f32>(0.0);
        for (var q = start / 4u + lid; 4u * q < end; q += WG) {
            let v = x_quad(q, end);
            acc4 += select(v, v * v, p.square != 0u);
        }
        acc = (acc4.x + acc4.y) + (acc4.z + acc4.w);
    } else if (p.square != 0u) {
        for (var i = start + lid; i < end; i += WG) {
            acc += x(i) * x(i);
        }
    } else {
        for (var i = start + lid; i < end; i += WG) {
            acc += x(i);
        }
    }
    let total = block_sum(lid, acc);
    if (lid == 0u && start < p.n) {
        out[p.out_offset + g] = total * p.scale;
    }
}

@compute @workgroup_size(WG)
fn sumsq_partial(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let lid = lid3.x;
    let g = group_index(wg, nwg);
    let start = g * p.chunk;
    let end = min(start + p.chunk, p.n);
    var acc4 = vec4<f32>(0.0);
    var bad = 0.0;
    // chunk is a multiple of 4 (the host's CHUNK or the whole tensor in one chunk)
    for (var q = start / 4u + lid; 4u * q < end; q += WG) {
        let v = x_quad(q, end);
        acc4 += v * v;
        let nonfinite = (bitcast<vec4<u32>>(v) & vec4<u32>(0x7f800000u)) == vec4<u32>(0x7f800000u);
        bad = max(bad, select(0.0, 1.0, any(nonfinite)));
    }
    let acc = (acc4.x + acc4.y) + (acc4.z + acc4.w);
    let total = block_sum(lid, acc);
    let bad_count = block_sum(lid, bad);
    if (lid == 0u && start < p.n) {
        out[p.out_offset + g] = total * p.scale;
        out[p.flag_offset + p.out_offset + g] = select(0.0, 1.0, bad_count > 0.0);
    }
}

// One workgroup: x[0..n) are sum-of-squares partials, x[flag_offset..+n) their flags.
@compute @workgroup_size(WG)
fn norm_finalize(@builtin(local_invocation_id) lid3: vec3<u32>) {
    let lid = lid3.x;
    var acc = 0.0;
    var bad = 0.0;
    for (var i = lid; i < p.n; i += WG) {
        acc += x(i);
        bad = max(bad, x(p.flag_offset + i));
    }
    let total = block_sum(lid, acc);
    let bad_count = block_sum(lid, bad);
    if (lid == 0u) {
        let norm = sqrt(total);
        let bad = bad_count > 0.0;
        out[0] = norm;
        // NaN clip factor on a bad step: AdamW then skips the update (see optim.wgsl).
        let clip = min(1.0, p.max_norm / (norm + 1e-6));
        scale_out[0] = bitcast<f32>(select(bitcast<u32>(clip), 0x7fc00000u, bad));
        flag[0] = select(0u, 1u, bad);
    }
}

// flag[0] |= 1 when x[0..n) holds a NaN/Inf. One workgroup: meant for losses and other
// small tensors (gradients get checked by sumsq_partial).
@group(0) @binding(2) var<storage, read_write> any_flag: array<u32>;

@compute @workgroup_size(WG)
fn flag_nonfinite(@builtin(local_invocation_id) lid3: vec3<u32>) {
    let lid = lid3.x;
    var bad = 0.0;
    for (var i = lid; i < p.n; i += WG) {
        bad = max(bad, select(0.0, 1.0, is_nonfinite(x(i))));
    }
    let bad_count = block_sum(lid, bad);
    if (lid == 0u && bad_count > 0.0) {
        any_flag[0] = 1u;
    }
}

// Row and column sums of a [rows, cols] view.
struct RowColParams {
    rows: u32,
    cols: u32,
    // cols_sum: rows per block (one invocation sums one block of one column)
    rows_per_block: u32,
    scale: f32,
}

@group(0) @binding(0) var<uniform> rc: RowColParams;

// One invocation per row: for short rows, where a workgroup per row (sum_partial with
// chunk = cols) would leave most invocations idle.
@compute @workgroup_size(WG)
fn rows_sum(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = group_index(wg, nwg) * WG + lid3.x;
    if (r >= rc.rows) { return; }
    var acc = 0.0;
    let base = r * rc.cols;
    for (var c = 0u; c < rc.cols; c++) {
        acc += x(base + c);
    }
    out[r] = acc * rc.scale;
}

// Invocation (block, col) sums rows [block * rows_per_block, ..) of one column into
// out[block * cols + col]; adjacent invocations read adjacent columns. Tall inputs take two
// dispatches: blocks -> [blocks, cols] partials, then one block of those.
@compute @workgroup_size(WG)
fn cols_sum(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = group_index(wg, nwg) * WG + lid3.x;
    let blocks = (rc.rows + rc.rows_per_block - 1u) / rc.rows_per_block;
    if (i >= blocks * rc.cols) { return; }
    let col = i % rc.cols;
    let r0 = (i / rc.cols) * rc.rows_per_block;
    let r1 = min(r0 + rc.rows_per_block, rc.rows);
    var acc = 0.0;
    for (var r = r0; r < r1; r++) {
        acc += x(r * rc.cols + col);
    }
    out[i] = acc * rc.scale;
}
