// Elementwise ops, forward beside backward. One invocation per element; the linear index
// spans x and y workgroups (see device::split_groups). GELU is the tanh approximation.

struct Params {
    n: u32,
    s: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

const WG: u32 = 256u;

fn index(wg: vec3<u32>, lid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return (wg.x + wg.y * nwg.x) * WG + lid.x;
}

const SQRT_2_OVER_PI: f32 = 0.7978845608028654;
const GELU_C: f32 = 0.044715;

fn tanh_safe(x: f32) -> f32 {
    // tanh(x) = 1 - 2 / (exp(2x) + 1), clamped so exp cannot overflow.
    let e = exp(2.0 * clamp(x, -15.0, 15.0));
    return 1.0 - 2.0 / (e + 1.0);
}

@compute @workgroup_size(WG)
fn gelu_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= p.n) { return; }
    let x = a[i];
    let t = tanh_safe(SQRT_2_OVER_PI * (x + GELU_C * x * x * x));
    out[i] = 0.5 * x * (1.0 + t);
}

@compute @workgroup_size(WG)
fn relu_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= p.n) { return; }
    out[i] = max(a[i], 0.0);
}

@compute @workgroup_size(WG)
fn sigmoid_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= p.n) { return; }
    out[i] = 1.0 / (1.0 + exp(-clamp(a[i], -80.0, 80.0)));
}

@compute @workgroup_size(WG)
fn scale_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= p.n) { return; }
    out[i] = p.s * a[i];
}

// out += s * a (gradient accumulation, residual branches).
@compute @workgroup_size(WG)
fn axpy_inplace(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= p.n) { return; }
    out[i] = out[i] + p.s * a[i];
}

// ---- two-input ops: a, b -> out2 (binding 2 is read-only here; WGSL allows one binding
// slot to hold different variables as long as no entry point uses both) ----
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> out2: array<f32>;

@compute @workgroup_size(WG)
fn add_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= p.n) { return; }
    out2[i] = a[i] + b[i];
}

// Backward of the unary ops: a = saved input (or output for sigmoid), out = dy, out2 = dx.
@compute @workgroup_size(WG)
fn gelu_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= p.n) { return; }
    let x = a[i];
    let u = SQRT_2_OVER_PI * (x + GELU_C * x * x * x);
    let t = tanh_safe(u);
    let du = SQRT_2_OVER_PI * (1.0 + 3.0 * GELU_C * x * x);
    out2[i] = b[i] * (0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * du);
}

@compute @workgroup_size(WG)
fn relu_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= p.n) { return; }
    out2[i] = select(0.0, b[i], a[i] > 0.0);
}

@compute @workgroup_size(WG)
fn sigmoid_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= p.n) { return; }
    let y = a[i];
    out2[i] = b[i] * y * (1.0 - y);
}

// out = s (a is unused; bound to a dummy buffer).
@compute @workgroup_size(WG)
fn fill(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= p.n) { return; }
    out[i] = p.s;
}
