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

@compute @workgroup_size(WG)
fn dropout_apply(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = (wg.x + wg.y * nwg.x) * WG + lid.x;
    if (i >= p.n) { return; }
    let h = pcg4d(vec4<u32>(i / p.per, p.step, p.key0, p.key1)).x;
    let v = x(i);
    // a dropped NaN stays NaN (x * 0 in PyTorch), so it still reaches the loss
    let nan = (bitcast<u32>(v) & 0x7fffffffu) > 0x7f800000u;
    y[i] = select(0.0, v * p.scale, h >= p.threshold || nan);
}
