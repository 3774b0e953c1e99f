// Losses: forward kernels write per-chunk partial sums (finished into a [1] scalar by
// reduce.wgsl's sum_partial, fixed order, no atomics); backward kernels read the upstream
// scalar gradient dloss[0] on the GPU, so nothing is read back.
//
// l1 and bce: workgroup g reduces elements [g*chunk, min((g+1)*chunk, n)) like sum_partial,
// and their backward kernels take one invocation per 4 elements;
// an optional per-element weight multiplies each term (has_weight = 0: weight is not read);
// a weighted mean's partials sum w term, and weighted_mean_finish divides by sum w.
// wta: one workgroup per sample picks the proposal with the smallest L1 (lowest index on
// ties); a non-finite proposal loss poisons the sample (NaN) so the step gets flagged.
// xent: softmax cross-entropy with soft targets over the last axis (rows of M <= a few
// hundred: one invocation per row in the forward, per element in the backward, each
// looping over its row).

struct Params {
    n: u32,
    chunk: u32,
    scale: f32,
    has_weight: u32,
}

struct WtaParams {
    batch: u32,
    modes: u32,
    // T * C values per proposal
    per_mode: u32,
    // forward: 1 / per_mode; backward: 1 / (batch * per_mode)
    scale: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(0) var<uniform> wp: WtaParams;
//@input pred 1
//@input truth 2
//@input weight 3
@group(0) @binding(3) var<storage, read_write> winner_out: array<u32>;
@group(0) @binding(3) var<storage, read> winner: array<u32>;
@group(0) @binding(4) var<storage, read_write> partial: array<f32>;
@group(0) @binding(4) var<storage, read> dloss: array<f32>;
@group(0) @binding(5) var<storage, read_write> grad: array<f32>;
// softmax cross-entropy: per-row losses (forward), upstream gradient and gradient (backward)
@group(0) @binding(3) var<storage, read_write> row_loss: array<f32>;
@group(0) @binding(3) var<storage, read> xent_dloss: array<f32>;
@group(0) @binding(4) var<storage, read_write> xent_grad: array<f32>;

const WG: u32 = 256u;
const WTA_WG: u32 = 64u;

var<workgroup> scratch: array<f32, WG>;
var<workgroup> scratch2: array<f32, 16>;
var<workgroup> best_val: array<f32, WTA_WG>;
var<workgroup> best_idx: array<u32, WTA_WG>;

// Same fixed two-level order as reduce.wgsl (few barriers: they are costly on software).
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
    return total;
}

fn group_index(wg: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wg.x + wg.y * nwg.x;
}

fn element_index(wg: vec3<u32>, lid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return group_index(wg, nwg) * WG + lid.x;
}

// Elements 4 q .. 4 q + 3 (one texel per input on CPU adapters; zeros from element n on).
fn weight_quad_or_one(q: u32, n: u32) -> vec4<f32> {
    if (p.has_weight != 0u) {
        return weight_quad(q, n);
    }
    return vec4<f32>(1.0);
}

// log(1 + e) for e in [0, 1], accurate where 1 + e rounds to 1 (WGSL has no log1p).
fn log1p_small(e: vec4<f32>) -> vec4<f32> {
    let series = e * (1.0 - e * (0.5 - e * (1.0 / 3.0)));
    return select(log(1.0 + e), series, e < vec4<f32>(1e-3));
}

fn bce_term(x: vec4<f32>, t: vec4<f32>) -> vec4<f32> {
    return max(x, vec4<f32>(0.0)) - x * t + log1p_small(exp(-abs(x)));
}

fn sigmoid(x: vec4<f32>) -> vec4<f32> {
    // exp of a non-positive number only: no overflow for |x| up to f32 max.
    let e = exp(-abs(x));
    return select(e / (1.0 + e), 1.0 / (1.0 + e), x >= vec4<f32>(0.0));
}

fn put_grad(q: u32, v: vec4<f32>) {
    for (var c = 0u; c < 4u; c++) {
        if (4u * q + c < p.n) {
            grad[4u * q + c] = v[c];
        }
    }
}

fn sum4(v: vec4<f32>) -> f32 {
    return (v.x + v.y) + (v.z + v.w);
}

// The partial kernels read quads, so chunk starts must be multiples of 4 (one chunk, or
// chunks of kernels::reduce::CHUNK). Past the end quads read zeros: |0 - 0| adds nothing, but
// BCE's term at 0 is log 2, so its tail is masked.
fn live(q: u32, end: u32) -> vec4<f32> {
    return select(vec4<f32>(0.0), vec4<f32>(1.0), 4u * q + vec4<u32>(0u, 1u, 2u, 3u) < vec4<u32>(end));
}

@compute @workgroup_size(WG)
fn l1_partial(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let lid = lid3.x;
    let g = group_index(wg, nwg);
    let start = g * p.chunk;
    let end = min(start + p.chunk, p.n);
    var acc = vec4<f32>(0.0);
    for (var q = start / 4u + lid; 4u * q < end; q += WG) {
        acc += weight_quad_or_one(q, end) * abs(pred_quad(q, end) - truth_quad(q, end));
    }
    let total = block_sum(lid, sum4(acc));
    if (lid == 0u && start < p.n) {
        partial[g] = total * p.scale;
    }
}

// d/dpred of scale * sum w |pred - truth|, with sign(0) = 0. scale = 1/n.
@compute @workgroup_size(WG)
fn l1_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = element_index(wg, lid, nwg);
    if (4u * q >= p.n) { return; }
    let d = sign(pred_quad(q, p.n) - truth_quad(q, p.n));
    put_grad(q, dloss[0] * p.scale * weight_quad_or_one(q, p.n) * d);
}

// pred = logits, truth = soft labels in [0, 1].
@compute @workgroup_size(WG)
fn bce_partial(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let lid = lid3.x;
    let g = group_index(wg, nwg);
    let start = g * p.chunk;
    let end = min(start + p.chunk, p.n);
    var acc = vec4<f32>(0.0);
    for (var q = start / 4u + lid; 4u * q < end; q += WG) {
        let w = weight_quad_or_one(q, end) * live(q, end);
        acc += w * bce_term(pred_quad(q, end), truth_quad(q, end));
    }
    let total = block_sum(lid, sum4(acc));
    if (lid == 0u && start < p.n) {
        partial[g] = total * p.scale;
    }
}

@compute @workgroup_size(WG)
fn bce_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = element_index(wg, lid, nwg);
    if (4u * q >= p.n) { return; }
    let d = sigmoid(pred_quad(q, p.n)) - truth_quad(q, p.n);
    put_grad(q, dloss[0] * p.scale * weight_quad_or_one(q, p.n) * d);
}

// A weighted mean's last step, one invocation: partial[0] = scale * pred[0] / truth[0] (the
// weighted sum over the weight sum), or scale * pred[0] when the weight sum is 0 (every
// weight 0: the sum is 0, or NaN from a NaN term). The backward scales its upstream
// gradient by 1 / sum w the same way.
@compute @workgroup_size(1)
fn weighted_mean_finish() {
    let num = pred(0u);
    let den = truth(0u);
    partial[0] = p.scale * select(num / den, num, den == 0.0);
}

fn is_nonfinite(v: f32) -> bool {
    return (bitcast<u32>(v) & 0x7f800000u) == 0x7f800000u;
}

// (va, ia) beats (vb, ib): NaN first (sticky), then smaller loss, then lower index.
fn wins(va: f32, ia: u32, vb: f32, ib: u32) -> bool {
    let na = is_nonfinite(va);
    let nb = is_nonfinite(vb);
    if (na != nb) {
        return na;
    }
    if (na || va == vb) {
        return ia < ib;
    }
    return va < vb;
}

// One workgroup per sample b: winner_out[b] = argmin_m L1(pred[b, m], truth[b]) / per_mode,
// partial[b] = that minimum (NaN if any proposal's loss is not finite).
@compute @workgroup_size(WTA_WG)
fn wta_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let lid = lid3.x;
    let b = group_index(wg, nwg);
    let valid = b < wp.batch;
    var v = bitcast<f32>(0x7f7fffffu); // f32 max: loses to any real proposal
    var idx = 0xffffffffu;
    if (valid) {
        let tbase = b * wp.per_mode;
        for (var m = lid; m < wp.modes; m += WTA_WG) {
            let pbase = (b * wp.modes + m) * wp.per_mode;
            var acc = 0.0;
            for (var k = 0u; k < wp.per_mode; k++) {
                acc += abs(pred(pbase + k) - truth(tbase + k));
            }
            var l = acc * wp.scale;
            if (is_nonfinite(l)) {
                // Inf -> NaN (quiet bit); a NaN literal would be a shader-creation error
                l = bitcast<f32>(bitcast<u32>(l) | 0x7fc00000u);
            }
            if (wins(l, m, v, idx)) {
                v = l;
                idx = m;
            }
        }
    }
    best_val[lid] = v;
    best_idx[lid] = idx;
    workgroupBarrier();
    for (var s = WTA_WG / 2u; s > 0u; s = s >> 1u) {
        if (lid < s && wins(best_val[lid + s], best_idx[lid + s], best_val[lid], best_idx[lid])) {
            best_val[lid] = best_val[lid + s];
            best_idx[lid] = best_idx[lid + s];
        }
        workgroupBarrier();
    }
    if (lid == 0u && valid) {
        winner_out[b] = best_idx[0];
        partial[b] = best_val[0];
    }
}

// Gradient of mean_b min_m L1 w.r.t. pred [B, M, per_mode]: only the winning proposal.
@compute @workgroup_size(WG)
fn wta_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = element_index(wg, lid, nwg);
    let per_sample = wp.modes * wp.per_mode;
    if (i >= wp.batch * per_sample) { return; }
    let b = i / per_sample;
    let m = (i % per_sample) / wp.per_mode;
    let k = i % wp.per_mode;
    var g = 0.0;
    if (m == winner[b]) {
        g = dloss[0] * wp.scale * sign(pred(i) - truth(b * wp.per_mode + k));
    }
    grad[i] = g;
}

// Row b of x [B, M]: (max, sum_m exp(x_m - max), sum_m y_m).
fn xent_row(b: u32) -> vec3<f32> {
    let base = b * wp.modes;
    var mx = pred(base);
    for (var m = 1u; m < wp.modes; m++) {
        mx = max(mx, pred(base + m));
    }
    var s = 0.0;
    var ys = 0.0;
    for (var m = 0u; m < wp.modes; m++) {
        s += exp(pred(base + m) - mx);
        ys += truth(base + m);
    }
    return vec3<f32>(mx, s, ys);
}

// row_loss[b] = sum_m y[b, m] (logsumexp_m x[b, .] - x[b, m]) = -sum_m y log softmax(x)_m.
@compute @workgroup_size(WG)
fn xent_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = element_index(wg, lid, nwg);
    if (b >= wp.batch) { return; }
    let r = xent_row(b);
    let lse = r.x + log(r.y);
    var l = 0.0;
    for (var m = 0u; m < wp.modes; m++) {
        let i = b * wp.modes + m;
        l += truth(i) * (lse - pred(i));
    }
    row_loss[b] = l;
}

// d/dx[b, m] of scale * sum_b row_loss[b]: scale * (sum_m' y[b, m'] softmax(x)_m - y[b, m]).
@compute @workgroup_size(WG)
fn xent_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = element_index(wg, lid, nwg);
    if (i >= wp.batch * wp.modes) { return; }
    let r = xent_row(i / wp.modes);
    let prob = exp(pred(i) - r.x) / r.y;
    xent_grad[i] = xent_dloss[0] * wp.scale * (r.z * prob - truth(i));
}
