// LayerNorm over the last axis: y = (x - mean) * rstd * gamma + beta, rows x D.
// Forward saves mean and rstd per row; backward recomputes xhat from them.
// One invocation per row (on lavapipe each invocation is a SIMD lane, so a row per lane
// beats a workgroup reduction); parameter gradients are column sums done in two fixed-order
// stages (chunks of CHUNK rows, then over chunks) so they are deterministic.

struct Params {
    rows: u32,
    d: u32,
    eps: f32,
    chunks: u32,
    // layernorm_backward_params_final only: add into dgamma and dbeta
    accumulate: u32,
}

@group(0) @binding(0) var<uniform> p: Params;

const WG: u32 = 64u;
const CHUNK: u32 = 256u;

fn row_index(wg: vec3<u32>, lid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return (wg.x + wg.y * nwg.x) * WG + lid.x;
}

// Inputs are read with `//@input` accessors (textures on CPU adapters). Rows are walked in
// quads (x4) when D % 4 == 0, else element by element; `quads` is 0 in the latter case.
fn quads() -> u32 {
    return select(0u, p.d / 4u, p.d % 4u == 0u);
}

fn hsum(v: vec4<f32>) -> f32 {
    return (v.x + v.y) + (v.z + v.w);
}

// ---- forward: x, gamma, beta -> y, mean, rstd ----
//@input x 1
//@input gamma 2
//@input beta 3
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@group(0) @binding(5) var<storage, read_write> mean_out: array<f32>;
@group(0) @binding(6) var<storage, read_write> rstd_out: array<f32>;

@compute @workgroup_size(WG)
fn layernorm_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = row_index(wg, lid, nwg);
    if (r >= p.rows) { return; }
    let base = r * p.d;
    let nq = quads();
    let b4 = base / 4u;
    var s = 0.0;
    for (var q = 0u; q < nq; q++) { s += hsum(x4(b4 + q)); }
    for (var i = nq * 4u; i < p.d; i++) { s += x(base + i); }
    let mean = s / f32(p.d);
    var v = 0.0;
    for (var q = 0u; q < nq; q++) { let c = x4(b4 + q) - mean; v += dot(c, c); }
    for (var i = nq * 4u; i < p.d; i++) { let c = x(base + i) - mean; v += c * c; }
    let rstd = inverseSqrt(v / f32(p.d) + p.eps);
    for (var q = 0u; q < nq; q++) {
        let o = (x4(b4 + q) - mean) * rstd * gamma4(q) + beta4(q);
        for (var c = 0u; c < 4u; c++) { y[base + 4u * q + c] = o[c]; }
    }
    for (var i = nq * 4u; i < p.d; i++) {
        y[base + i] = (x(base + i) - mean) * rstd * gamma(i) + beta(i);
    }
    mean_out[r] = mean;
    rstd_out[r] = rstd;
}

// ---- backward, input gradient: x, gamma, mean, rstd, dy -> dx ----
// dx = rstd * (dy*g - mean(dy*g) - xhat * mean(dy*g*xhat))
//@input gamma_b 2
@group(0) @binding(3) var<storage, read> mean_in: array<f32>;
@group(0) @binding(4) var<storage, read> rstd_in: array<f32>;
//@input dy 5
@group(0) @binding(6) var<storage, read_write> dx: array<f32>;

// (no accumulating form: llvmpipe would run its load and second store for every element)
fn put_dx(i: u32, v: f32) {
    dx[i] = v;
}

@compute @workgroup_size(WG)
fn layernorm_backward_input(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = row_index(wg, lid, nwg);
    if (r >= p.rows) { return; }
    let base = r * p.d;
    let nq = quads();
    let b4 = base / 4u;
    let mean = mean_in[r];
    let rstd = rstd_in[r];
    var s1 = 0.0;
    var s2 = 0.0;
    for (var q = 0u; q < nq; q++) {
        let g = dy4(b4 + q) * gamma_b4(q);
        s1 += hsum(g);
        s2 += dot(g, (x4(b4 + q) - mean) * rstd);
    }
    for (var i = nq * 4u; i < p.d; i++) {
        let g = dy(base + i) * gamma_b(i);
        s1 += g;
        s2 += g * (x(base + i) - mean) * rstd;
    }
    s1 = s1 / f32(p.d);
    s2 = s2 / f32(p.d);
    for (var q = 0u; q < nq; q++) {
        let xhat = (x4(b4 + q) - mean) * rstd;
        let v = rstd * (dy4(b4 + q) * gamma_b4(q) - s1 - xhat * s2);
        for (var c = 0u; c < 4u; c++) { put_dx(base + 4u * q + c, v[c]); }
    }
    for (var i = nq * 4u; i < p.d; i++) {
        let xhat = (x(base + i) - mean) * rstd;
        put_dx(base + i, rstd * (dy(base + i) * gamma_b(i) - s1 - xhat * s2));
    }
}

// ---- backward, parameter gradients stage 1: per chunk of rows, partial [chunks, 2, D] ----
@group(0) @binding(2) var<storage, read> mean_p: array<f32>;
@group(0) @binding(3) var<storage, read> rstd_p: array<f32>;
//@input dy_p 4
@group(0) @binding(5) var<storage, read_write> partial: array<f32>;

@compute @workgroup_size(WG)
fn layernorm_backward_params_partial(@builtin(global_invocation_id) gid: vec3<u32>) {
    let col = gid.x;
    let chunk = gid.y;
    if (col >= p.d) { return; }
    let r0 = chunk * CHUNK;
    let r1 = min(r0 + CHUNK, p.rows);
    var dg = 0.0;
    var db = 0.0;
    for (var r = r0; r < r1; r++) {
        let g = dy_p(r * p.d + col);
        dg += g * (x(r * p.d + col) - mean_p[r]) * rstd_p[r];
        db += g;
    }
    partial[(chunk * 2u) * p.d + col] = dg;
    partial[(chunk * 2u + 1u) * p.d + col] = db;
}

// Stage 1 with four columns an invocation where D % 4 == 0: per row one texel of x and of
// dy, and the row's mean and 1/std once for the four (a row's statistics are the same for
// every lane, and llvmpipe loads each per lane); the same sums, column by column.
//@input mean_q 2
//@input rstd_q 3
@group(0) @binding(5) var<storage, read_write> partial4: array<vec4<f32>>;

@compute @workgroup_size(16)
fn layernorm_backward_params_partial_quads(@builtin(global_invocation_id) gid: vec3<u32>) {
    let q = gid.x;
    let chunk = gid.y;
    let d4 = p.d / 4u;
    if (q >= d4) { return; }
    let r0 = chunk * CHUNK;
    let r1 = min(r0 + CHUNK, p.rows);
    var dg = vec4<f32>(0.0);
    var db = vec4<f32>(0.0);
    for (var r = r0; r < r1; r++) {
        let g = dy_p4(r * d4 + q);
        dg += g * (x4(r * d4 + q) - mean_q(r)) * rstd_q(r);
        db += g;
    }
    partial4[(chunk * 2u) * d4 + q] = dg;
    partial4[(chunk * 2u + 1u) * d4 + q] = db;
}

// ---- stage 2: sum partials over chunks into dgamma, dbeta ----
@group(0) @binding(1) var<storage, read> partial_in: array<f32>;
@group(0) @binding(2) var<storage, read_write> dgamma: array<f32>;
@group(0) @binding(3) var<storage, read_write> dbeta: array<f32>;

@compute @workgroup_size(WG)
fn layernorm_backward_params_final(@builtin(global_invocation_id) gid: vec3<u32>) {
    let col = gid.x;
    if (col >= p.d) { return; }
    var dg = 0.0;
    var db = 0.0;
    for (var c = 0u; c < p.chunks; c++) {
        dg += partial_in[(c * 2u) * p.d + col];
        db += partial_in[(c * 2u + 1u) * p.d + col];
    }
    if (p.accumulate != 0u) {
        dg += dgamma[col];
        db += dbeta[col];
    }
    dgamma[col] = dg;
    dbeta[col] = db;
}

// ---- one workgroup per row (Tuning::ln_workgroup, GPUs) ----
// The same forward and input gradient with a row's WG invocations splitting its quads (or
// elements) and combining their partial sums in workgroup memory, in a fixed tree order so
// that the result does not depend on scheduling. A GPU has far more lanes than a batch has
// rows; on lavapipe a row per lane is faster.
var<workgroup> red: array<f32, WG>;

// The sum of every invocation's v, the same value in each.
fn wg_sum(v: f32, li: u32) -> f32 {
    red[li] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s / 2u) {
        if (li < s) {
            red[li] += red[li + s];
        }
        workgroupBarrier();
    }
    let total = red[0];
    workgroupBarrier();
    return total;
}

@compute @workgroup_size(WG)
fn layernorm_forward_wg(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = wg.x + wg.y * nwg.x;
    if (r >= p.rows) { return; }
    let base = r * p.d;
    let nq = quads();
    let b4 = base / 4u;
    var s = 0.0;
    for (var q = li; q < nq; q += WG) { s += hsum(x4(b4 + q)); }
    for (var i = nq * 4u + li; i < p.d; i += WG) { s += x(base + i); }
    let mean = wg_sum(s, li) / f32(p.d);
    var v = 0.0;
    for (var q = li; q < nq; q += WG) { let c = x4(b4 + q) - mean; v += dot(c, c); }
    for (var i = nq * 4u + li; i < p.d; i += WG) { let c = x(base + i) - mean; v += c * c; }
    let rstd = inverseSqrt(wg_sum(v, li) / f32(p.d) + p.eps);
    for (var q = li; q < nq; q += WG) {
        let o = (x4(b4 + q) - mean) * rstd * gamma4(q) + beta4(q);
        for (var c = 0u; c < 4u; c++) { y[base + 4u * q + c] = o[c]; }
    }
    for (var i = nq * 4u + li; i < p.d; i += WG) {
        y[base + i] = (x(base + i) - mean) * rstd * gamma(i) + beta(i);
    }
    if (li == 0u) {
        mean_out[r] = mean;
        rstd_out[r] = rstd;
    }
}

@compute @workgroup_size(WG)
fn layernorm_backward_input_wg(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = wg.x + wg.y * nwg.x;
    if (r >= p.rows) { return; }
    let base = r * p.d;
    let nq = quads();
    let b4 = base / 4u;
    let mean = mean_in[r];
    let rstd = rstd_in[r];
    var s1 = 0.0;
    var s2 = 0.0;
    for (var q = li; q < nq; q += WG) {
        let g = dy4(b4 + q) * gamma_b4(q);
        s1 += hsum(g);
        s2 += dot(g, (x4(b4 + q) - mean) * rstd);
    }
    for (var i = nq * 4u + li; i < p.d; i += WG) {
        let g = dy(base + i) * gamma_b(i);
        s1 += g;
        s2 += g * (x(base + i) - mean) * rstd;
    }
    s1 = wg_sum(s1, li) / f32(p.d);
    s2 = wg_sum(s2, li) / f32(p.d);
    for (var q = li; q < nq; q += WG) {
        let xhat = (x4(b4 + q) - mean) * rstd;
        let v = rstd * (dy4(b4 + q) * gamma_b4(q) - s1 - xhat * s2);
        for (var c = 0u; c < 4u; c++) { put_dx(base + 4u * q + c, v[c]); }
    }
    for (var i = nq * 4u + li; i < p.d; i += WG) {
        let xhat = (x(base + i) - mean) * rstd;
        put_dx(base + i, rstd * (dy(base + i) * gamma_b(i) - s1 - xhat * s2));
    }
}
