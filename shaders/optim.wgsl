// Training-step kernels, one invocation per 4 elements, all in place: AdamW (PyTorch
// semantics), EMA of a parameter set, and scaling by a GPU scalar (gradient clipping).
//
// AdamW, with the host's step t >= 1 folded into step_size = lr / (1 - beta1^t) and
// bc2_sqrt = sqrt(1 - beta2^t):
//   p = p * (1 - lr * wd)                      decoupled weight decay
//   m = beta1 m + (1 - beta1) g,  v = beta2 v + (1 - beta2) g^2
//   p = p - step_size * m / (sqrt(v) / bc2_sqrt + eps)
// g = grad * grad_scale[0] when has_scale; a non-finite grad_scale (the clip factor of a
// step whose gradients hold NaN/Inf, see reduce.wgsl norm_finalize) skips the update.

struct AdamParams {
    n: u32,
    decay: f32,
    beta1: f32,
    one_minus_beta1: f32,
    beta2: f32,
    one_minus_beta2: f32,
    step_size: f32,
    bc2_sqrt: f32,
    eps: f32,
    has_scale: u32,
}

struct EmaParams {
    n: u32,
    mu: f32,
    one_minus_mu: f32,
}

@group(0) @binding(0) var<uniform> ap: AdamParams;
@group(0) @binding(0) var<uniform> ep: EmaParams;

@group(0) @binding(1) var<storage, read_write> param: array<f32>;
//@input grad 2
@group(0) @binding(3) var<storage, read_write> m: array<f32>;
@group(0) @binding(4) var<storage, read_write> v: array<f32>;
@group(0) @binding(5) var<storage, read> grad_scale: array<f32>;
// With TEX = 1 (CPU adapters) the old values of param, m and v are read from texture copies
// (on llvmpipe reading a read-write buffer is as slow as any storage read); with TEX = 0
// these bind the gradient again and are not read.
//@input param_in 6
//@input m_in 7
//@input v_in 8

// Old values of elements 4 q .. 4 q + 3 (zeros past n).
fn old_param(q: u32, n: u32) -> vec4<f32> {
//@if TEX
    return param_in_quad(q, n);
//@end
//@if 1 - TEX
    var o = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c++) { if (4u * q + c < n) { o[c] = param[4u * q + c]; } }
    return o;
//@end
}

fn old_m(q: u32, n: u32) -> vec4<f32> {
//@if TEX
    return m_in_quad(q, n);
//@end
//@if 1 - TEX
    var o = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c++) { if (4u * q + c < n) { o[c] = m[4u * q + c]; } }
    return o;
//@end
}

fn old_v(q: u32, n: u32) -> vec4<f32> {
//@if TEX
    return v_in_quad(q, n);
//@end
//@if 1 - TEX
    var o = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c++) { if (4u * q + c < n) { o[c] = v[4u * q + c]; } }
    return o;
//@end
}

// ema_update: teacher = binding 1 (its old values at binding 6), online = binding 2.
// scale_by_inplace: x = binding 1, the scalar = binding 2.

const WG: u32 = 256u;

// One invocation per 4 elements (4 q .. 4 q + 3, the tail guarded): an input quad is one
// texel on CPU adapters.
fn quad(wg: vec3<u32>, lid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return (wg.x + wg.y * nwg.x) * WG + lid.x;
}

fn put_param(q: u32, n: u32, x: vec4<f32>) {
    for (var c = 0u; c < 4u; c++) { if (4u * q + c < n) { param[4u * q + c] = x[c]; } }
}

fn is_nonfinite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) == 0x7f800000u;
}

@compute @workgroup_size(WG)
fn adamw_step(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = quad(wg, lid, nwg);
    let n = ap.n;
    if (4u * q >= n) { return; }
    var g = grad_quad(q, n);
    if (ap.has_scale != 0u) {
        let s = grad_scale[0];
        if (is_nonfinite(s)) { return; }
        g = g * s;
    }
    let mi = ap.beta1 * old_m(q, n) + ap.one_minus_beta1 * g;
    let vi = ap.beta2 * old_v(q, n) + ap.one_minus_beta2 * g * g;
    let denom = sqrt(vi) / ap.bc2_sqrt + ap.eps;
    let pi = old_param(q, n) * ap.decay - ap.step_size * mi / denom;
    for (var c = 0u; c < 4u; c++) {
        let i = 4u * q + c;
        if (i < n) {
            m[i] = mi[c];
            v[i] = vi[c];
        }
    }
    put_param(q, n, pi);
}

// teacher = mu * teacher + (1 - mu) * online
@compute @workgroup_size(WG)
fn ema_update(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = quad(wg, lid, nwg);
    let n = ep.n;
    if (4u * q >= n) { return; }
    put_param(q, n, ep.mu * old_param(q, n) + ep.one_minus_mu * grad_quad(q, n));
}

// x *= s[0]: applies the clip factor without reading it back.
@compute @workgroup_size(WG)
fn scale_by_inplace(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = quad(wg, lid, nwg);
    let n = ep.n;
    if (4u * q >= n) { return; }
    put_param(q, n, old_param(q, n) * grad(0u));
}
