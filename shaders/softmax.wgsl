// Softmax over the last axis of a rows x cols matrix, forward and backward.
// One workgroup of WG invocations per row (rows beyond 65535 workgroups spill into y, see
// device::split_groups). Each invocation walks the row with stride WG, then a fixed-order
// tree reduction in workgroup memory combines the partials, so results are deterministic.
//
// forward:  y = exp(x - max x) / sum exp(x - max x)
// backward: dx = y * (dy - sum(dy * y))

struct Params {
    rows: u32,
    cols: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
//@input x 1
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

const WG: u32 = 64u;
var<workgroup> red: array<f32, WG>;

fn row_index(wg: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wg.x + wg.y * nwg.x;
}

// Tree reduction of red[] (max when take_max, else sum); every invocation gets the result.
fn reduce(lid: u32, v: f32, take_max: bool) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lid < s) {
            let a = red[lid];
            let b = red[lid + s];
            red[lid] = select(a + b, max(a, b), take_max);
        }
        workgroupBarrier();
    }
    let r = red[0];
    workgroupBarrier();
    return r;
}

@compute @workgroup_size(WG)
fn softmax_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = row_index(wg, nwg);
    // The whole workgroup takes the same branch, so the barriers stay uniform.
    if (row >= p.rows) {
        return;
    }
    let base = row * p.cols;
    var mx = -3.4e38;
    for (var c = lid.x; c < p.cols; c += WG) {
        mx = max(mx, x(base + c));
    }
    mx = reduce(lid.x, mx, true);
    var sum = 0.0;
    for (var c = lid.x; c < p.cols; c += WG) {
        sum += exp(x(base + c) - mx);
    }
    sum = reduce(lid.x, sum, false);
    let inv = 1.0 / sum;
    for (var c = lid.x; c < p.cols; c += WG) {
        y[base + c] = exp(x(base + c) - mx) * inv;
    }
}

// backward: y (saved output) at binding 1, dy at 2, dx at 3.
//@input dy 2
@group(0) @binding(3) var<storage, read_write> dx: array<f32>;

@compute @workgroup_size(WG)
fn softmax_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = row_index(wg, nwg);
    if (row >= p.rows) {
        return;
    }
    let base = row * p.cols;
    var dot = 0.0;
    for (var c = lid.x; c < p.cols; c += WG) {
        dot += dy(base + c) * x(base + c);
    }
    dot = reduce(lid.x, dot, false);
    for (var c = lid.x; c < p.cols; c += WG) {
        dx[base + c] = x(base + c) * (dy(base + c) - dot);
    }
}
