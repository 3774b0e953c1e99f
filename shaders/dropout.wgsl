// Dropout and drop-path with a counter-based RNG: whether unit u (an element for dropout, a
// sample's whole [T, D] block for drop-path) is kept is a pure function of
// (u, step, key0, key1), so backward regenerates forward's mask without storing it and any
// step can be replayed. Both are y = x * keep(i / per) * scale; backward is the same kernel
// applied to dy.
//
// Hash: pcg4d from Jarzynski & Olano, "Hash Functions for GPU Rendering" (JCGT 2020), lanes
// (unit, step, key0, key1); keep iff lane x >= threshold = round(p * 2^32). The host mirrors
// this in kernels_tests/dropout.rs.

struct Params {
    n: u32,
    per: u32,
    threshold: u32,
    scale: f32,
    key0: u32,
    key1: u32,
    step: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
//@input x 1
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

const WG: u32 = 256u;

// The invocation's index over the dispatch (an element, or a quad in the `_quads` kernels).
fn index(wg: vec3<u32>, lid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return (wg.x + wg.y * nwg.x) * WG + lid.x;
}

fn pcg4d(seed: vec4<u32>) -> vec4<u32> {
    var v = seed * 1664525u + 1013904223u;
    v.x += v.y * v.w;
    v.y += v.z * v.x;
    v.z += v.x * v.y;
    v.w += v.y * v.z;
    v ^= v >> vec4<u32>(16u);
    v.x += v.y * v.w;
    v.y += v.z * v.x;
    v.z += v.x * v.y;
    v.w += v.y * v.z;
    return v;
}

// dropout_apply's keep-and-scale of one element (a dropped NaN stays NaN, x * 0 in PyTorch,
// so it still reaches the loss).
fn apply_one(i: u32, v: f32) -> f32 {
    let h = pcg4d(vec4<u32>(i / p.per, p.step, p.key0, p.key1)).x;
    let nan = (bitcast<u32>(v) & 0x7fffffffu) > 0x7f800000u;
    return select(0.0, v * p.scale, h >= p.threshold || nan);
}

@compute @workgroup_size(WG)
fn dropout_apply(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= p.n) { return; }
    y[i] = apply_one(i, x(i));
}

// Two masks in a row, y = mask2(mask1(h)) (+ res with dropout_residual): a residual
// branch's dropout then drop-path and the residual add in one pass (forward), or the
// branch's gradient, drop-path's mask then dropout's (backward). Each stage is the same f32
// arithmetic as dropout_apply (a stage with threshold 0 and scale 1 keeps v exactly), and
// res + v as elementwise add, so the result has the composed kernels' bits.
struct Params2 {
    n: u32,
    step: u32,
    per1: u32,
    threshold1: u32,
    scale1: f32,
    key0_1: u32,
    key1_1: u32,
    per2: u32,
    threshold2: u32,
    scale2: f32,
    key0_2: u32,
    key1_2: u32,
}

@group(0) @binding(0) var<uniform> q: Params2;

fn keep_or_nan(v: f32, unit: u32, threshold: u32, key0: u32, key1: u32) -> bool {
    let h = pcg4d(vec4<u32>(unit, q.step, key0, key1)).x;
    return h >= threshold || (bitcast<u32>(v) & 0x7fffffffu) > 0x7f800000u;
}

fn two_masks(i: u32, v0: f32) -> f32 {
    let v1 = select(0.0, v0 * q.scale1, keep_or_nan(v0, i / q.per1, q.threshold1, q.key0_1, q.key1_1));
    return select(0.0, v1 * q.scale2, keep_or_nan(v1, i / q.per2, q.threshold2, q.key0_2, q.key1_2));
}

@compute @workgroup_size(WG)
fn dropout_twice(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= q.n) { return; }
    y[i] = two_masks(i, x(i));
}

//@input res 3
@compute @workgroup_size(WG)
fn dropout_residual(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= q.n) { return; }
    y[i] = res(i) + two_masks(i, x(i));
}

// The three kernels with four elements an invocation where n % 4 == 0: one texel of each
// input and one vec4 store per quad (llvmpipe gathers a whole texel for a scalar read and
// loops over the lanes once per store), the same per-element arithmetic.
@group(0) @binding(2) var<storage, read_write> y4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn dropout_apply_quads(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = index(wg, lid, nwg);
    let i = 4u * t;
    if (i >= p.n) { return; }
    let v = x4(t);
    y4[t] = vec4<f32>(apply_one(i, v.x), apply_one(i + 1u, v.y), apply_one(i + 2u, v.z), apply_one(i + 3u, v.w));
}

fn two_masks4(i: u32, v: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(two_masks(i, v.x), two_masks(i + 1u, v.y), two_masks(i + 2u, v.z), two_masks(i + 3u, v.w));
}

@compute @workgroup_size(WG)
fn dropout_twice_quads(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = index(wg, lid, nwg);
    if (4u * t >= q.n) { return; }
    y4[t] = two_masks4(4u * t, x4(t));
}

@compute @workgroup_size(WG)
fn dropout_residual_quads(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = index(wg, lid, nwg);
    if (4u * t >= q.n) { return; }
    y4[t] = res4(t) + two_masks4(4u * t, x4(t));
}
