// Elementwise ops, forward beside backward. One invocation per 4 elements (4 q .. 4 q + 3,
// the tail guarded), so that inputs read as one texel on CPU adapters (`//@input`, see
// device::unroll); the linear index spans x and y workgroups (device::split_groups).
// GELU is exact (erf, PyTorch's default): erf by Abramowitz-Stegun 7.1.26, |error| <= 1.5e-7.

struct Params {
    n: u32,
    s: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
//@input a 1
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

const WG: u32 = 256u;

fn quad(wg: vec3<u32>, lid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return (wg.x + wg.y * nwg.x) * WG + lid.x;
}

fn put(q: u32, v: vec4<f32>) {
    for (var c = 0u; c < 4u; c++) {
        if (4u * q + c < p.n) {
            out[4u * q + c] = v[c];
        }
    }
}

const INV_SQRT_2: f32 = 0.7071067811865476;
const INV_SQRT_2PI: f32 = 0.3989422804014327;

// erf(x) by Abramowitz and Stegun 7.1.26 (absolute error <= 1.5e-7 in exact arithmetic), odd
// extension; WGSL has no erf. exp(-x^2) underflows to 0 for large |x|, so no clamp is needed.
fn erf4(x: vec4<f32>) -> vec4<f32> {
    let z = abs(x);
    let t = 1.0 / (1.0 + 0.3275911 * z);
    let poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))));
    return sign(x) * (1.0 - poly * exp(-z * z));
}

// GELU(x) = x Phi(x), Phi(x) = (1 + erf(x / sqrt 2)) / 2.
@compute @workgroup_size(WG)
fn gelu_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = quad(wg, lid, nwg);
    if (4u * q >= p.n) { return; }
    let x = a_quad(q, p.n);
    put(q, 0.5 * x * (1.0 + erf4(x * INV_SQRT_2)));
}

// NaN lanes, by their bits (float compares may be folded as if NaN did not exist). ReLU's max
// and the sigmoid's clamp would turn a NaN into a number; they keep it, as PyTorch does.
fn is_nan4(x: vec4<f32>) -> vec4<bool> {
    return (bitcast<vec4<u32>>(x) & vec4<u32>(0x7fffffffu)) > vec4<u32>(0x7f800000u);
}

@compute @workgroup_size(WG)
fn relu_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = quad(wg, lid, nwg);
    if (4u * q >= p.n) { return; }
    let x = a_quad(q, p.n);
    put(q, select(max(x, vec4<f32>(0.0)), x, is_nan4(x)));
}

@compute @workgroup_size(WG)
fn sigmoid_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = quad(wg, lid, nwg);
    if (4u * q >= p.n) { return; }
    let x = a_quad(q, p.n);
    put(q, select(1.0 / (1.0 + exp(-clamp(x, vec4<f32>(-80.0), vec4<f32>(80.0)))), x, is_nan4(x)));
}

@compute @workgroup_size(WG)
fn scale_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = quad(wg, lid, nwg);
    if (4u * q >= p.n) { return; }
    put(q, p.s * a_quad(q, p.n));
}

// out += s * a (gradient accumulation, residual branches).
@compute @workgroup_size(WG)
fn axpy_inplace(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = quad(wg, lid, nwg);
    if (4u * q >= p.n) { return; }
    let v = a_quad(q, p.n);
    for (var c = 0u; c < 4u; c++) {
        let i = 4u * q + c;
        if (i < p.n) {
            out[i] = out[i] + p.s * v[c];
        }
    }
}

// out = s (a is unused; bound to a dummy buffer).
@compute @workgroup_size(WG)
fn fill(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = quad(wg, lid, nwg);
    if (4u * q >= p.n) { return; }
    put(q, vec4<f32>(p.s));
}

// ---- two-input ops: a, b -> out2 (binding 2 is an input here; WGSL allows one binding
// slot to hold different variables as long as no entry point uses both) ----
//@input b 2
@group(0) @binding(3) var<storage, read_write> out2: array<f32>;

fn put2(q: u32, v: vec4<f32>) {
    for (var c = 0u; c < 4u; c++) {
        if (4u * q + c < p.n) {
            out2[4u * q + c] = v[c];
        }
    }
}

@compute @workgroup_size(WG)
fn add_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = quad(wg, lid, nwg);
    if (4u * q >= p.n) { return; }
    put2(q, a_quad(q, p.n) + b_quad(q, p.n));
}

// Backward of the unary ops: a = saved input (or output for sigmoid), b = dy, out2 = dx.
@compute @workgroup_size(WG)
fn gelu_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = quad(wg, lid, nwg);
    if (4u * q >= p.n) { return; }
    let x = a_quad(q, p.n);
    // d/dx x Phi(x) = Phi(x) + x phi(x), phi the standard normal density
    let cdf = 0.5 * (1.0 + erf4(x * INV_SQRT_2));
    let pdf = INV_SQRT_2PI * exp(-0.5 * x * x);
    put2(q, b_quad(q, p.n) * (cdf + x * pdf));
}

@compute @workgroup_size(WG)
fn relu_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = quad(wg, lid, nwg);
    if (4u * q >= p.n) { return; }
    put2(q, select(vec4<f32>(0.0), b_quad(q, p.n), a_quad(q, p.n) > vec4<f32>(0.0)));
}

@compute @workgroup_size(WG)
fn sigmoid_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = quad(wg, lid, nwg);
    if (4u * q >= p.n) { return; }
    let y = a_quad(q, p.n);
    put2(q, b_quad(q, p.n) * y * (1.0 - y));
}
