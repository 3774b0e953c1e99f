// Training-step kernels, one invocation per element, all in place: AdamW (PyTorch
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

fn old_param(i: u32) -> f32 {
//@if TEX
    return param_in(i);
//@end
//@if 1 - TEX
    return param[i];
//@end
}

fn old_m(i: u32) -> f32 {
//@if TEX
    return m_in(i);
//@end
//@if 1 - TEX
    return m[i];
//@end
}

fn old_v(i: u32) -> f32 {
//@if TEX
    return v_in(i);
//@end
//@if 1 - TEX
    return v[i];
//@end
}

// ema_update: teacher = binding 1 (its old values at binding 6), online = binding 2.
// scale_by_inplace: x = binding 1, the scalar = binding 2.

const WG: u32 = 256u;

fn index(wg: vec3<u32>, lid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return (wg.x + wg.y * nwg.x) * WG + lid.x;
}

fn is_nonfinite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) == 0x7f800000u;
}

@compute @workgroup_size(WG)
fn adamw_step(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= ap.n) { return; }
    var g = grad(i);
    if (ap.has_scale != 0u) {
        let s = grad_scale[0];
        if (is_nonfinite(s)) { return; }
        g = g * s;
    }
    let mi = ap.beta1 * old_m(i) + ap.one_minus_beta1 * g;
    let vi = ap.beta2 * old_v(i) + ap.one_minus_beta2 * g * g;
    m[i] = mi;
    v[i] = vi;
    let denom = sqrt(vi) / ap.bc2_sqrt + ap.eps;
    param[i] = old_param(i) * ap.decay - ap.step_size * mi / denom;
}

// teacher = mu * teacher + (1 - mu) * online
@compute @workgroup_size(WG)
fn ema_update(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= ep.n) { return; }
    param[i] = ep.mu * old_param(i) + ep.one_minus_mu * grad(i);
}

// x *= s[0]: applies the clip factor without reading it back.
@compute @workgroup_size(WG)
fn scale_by_inplace(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= ep.n) { return; }
    param[i] = param[i] * grad(0u);
}
