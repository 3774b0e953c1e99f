// Token-axis ops on [B, T, D] row-major tensors: concat/slice, gather/scatter by index, mask
// token, positional embedding, LayerScale. Forward beside backward. Every kernel writes each
// output element from exactly one invocation with a fixed summation order (no atomics), so
// results are bit-identical run to run. Linear indices span x and y workgroups
// (device::split_groups). Each entry point has its own params struct at binding 0; globals
// that share a binding slot are never used by the same entry point.

const WG: u32 = 256u;

fn index(wg: vec3<u32>, lid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return (wg.x + wg.y * nwg.x) * WG + lid.x;
}

// ---- concat_place: write up to 4 parts into output tokens t_begin .. end3 ----
// Part k covers output tokens [end_{k-1}, end_k) (end_{-1} = t_begin) and has batch bp_k;
// output sample b reads the part's sample b % bp_k (bp = 1 broadcasts a parameter). Unused
// parts have end_k = end3, so their branch is never taken. concat_one (below) places one
// part per dispatch on CPU adapters: llvmpipe runs every branch's read under a lane mask,
// four reads per element here.
struct ConcatParams {
    n: u32, // B * (end3 - t_begin) * D
    d: u32,
    t_out: u32,
    t_begin: u32,
    end0: u32,
    end1: u32,
    end2: u32,
    end3: u32,
    bp0: u32,
    bp1: u32,
    bp2: u32,
    bp3: u32,
}
@group(0) @binding(0) var<uniform> cp: ConcatParams;
//@input part0 1
//@input part1 2
//@input part2 3
//@input part3 4
@group(0) @binding(5) var<storage, read_write> cat_out: array<f32>;

fn part_index(b: u32, t_local: u32, t_part: u32, bp: u32, d: u32) -> u32 {
    return ((b % bp) * t_part + t_local) * cp.d + d;
}

// (sample b, output token t, channel d) of element i of the `span` placed tokens.
fn placed(i: u32, span: u32) -> vec3<u32> {
    let r = i / cp.d;
    return vec3<u32>(r / span, cp.t_begin + r % span, i % cp.d);
}

@compute @workgroup_size(WG)
fn concat_place(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= cp.n) { return; }
    let at = placed(i, cp.end3 - cp.t_begin);
    let b = at.x;
    let t = at.y;
    let d = at.z;
    var v: f32;
    if (t < cp.end0) {
        v = part0(part_index(b, t - cp.t_begin, cp.end0 - cp.t_begin, cp.bp0, d));
    } else if (t < cp.end1) {
        v = part1(part_index(b, t - cp.end0, cp.end1 - cp.end0, cp.bp1, d));
    } else if (t < cp.end2) {
        v = part2(part_index(b, t - cp.end1, cp.end2 - cp.end1, cp.bp2, d));
    } else {
        v = part3(part_index(b, t - cp.end2, cp.end3 - cp.end2, cp.bp3, d));
    }
    cat_out[(b * cp.t_out + t) * cp.d + d] = v;
}

// concat_one: concat_place of part 0 alone (end0 = end3), one dispatch per part.
@compute @workgroup_size(WG)
fn concat_one(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= cp.n) { return; }
    let span = cp.end0 - cp.t_begin;
    let at = placed(i, span);
    let v = part0(part_index(at.x, at.y - cp.t_begin, span, cp.bp0, at.z));
    cat_out[(at.x * cp.t_out + at.y) * cp.d + at.z] = v;
}

// concat_one with four elements an invocation where D % 4 == 0: a texel a quad and one vec4
// store (llvmpipe loops over the lanes once per store).
@group(0) @binding(5) var<storage, read_write> cat_out4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn concat_one_quads(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = index(wg, lid, nwg);
    let i = 4u * q;
    if (i >= cp.n) { return; }
    let span = cp.end0 - cp.t_begin;
    let at = placed(i, span);
    let v = part04(part_index(at.x, at.y - cp.t_begin, span, cp.bp0, at.z) / 4u);
    cat_out4[((at.x * cp.t_out + at.y) * cp.d + at.z) / 4u] = v;
}

// ---- slice_sum: out[bo, t, :] = sum_{j < nsum} src[j * b_out + bo, offset + t, :] ----
// nsum = 1: a plain token slice. b_out < B: the gradient of a parameter broadcast with
// b % b_out, summed over the batch in increasing j (also dpos of the positional embedding).
struct SliceParams {
    n: u32, // b_out * t_out * D
    d: u32,
    t_out: u32,
    t_in: u32,
    offset: u32,
    b_out: u32,
    nsum: u32,
}
@group(0) @binding(0) var<uniform> sp: SliceParams;
//@input slice_src 1
@group(0) @binding(2) var<storage, read_write> slice_out: array<f32>;

@compute @workgroup_size(WG)
fn slice_sum(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= sp.n) { return; }
    let d = i % sp.d;
    let r = i / sp.d;
    let t = r % sp.t_out;
    let bo = r / sp.t_out;
    var s = 0.0;
    for (var j = 0u; j < sp.nsum; j++) {
        s += slice_src(((j * sp.b_out + bo) * sp.t_in + sp.offset + t) * sp.d + d);
    }
    slice_out[i] = s;
}

// slice_sum with four elements an invocation where D % 4 == 0 (the same sums, element by
// element).
@group(0) @binding(2) var<storage, read_write> slice_out4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn slice_sum_quads(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = index(wg, lid, nwg);
    let i = 4u * q;
    if (i >= sp.n) { return; }
    let r = i / sp.d;
    let t = r % sp.t_out;
    let bo = r / sp.t_out;
    var s = vec4<f32>(0.0);
    for (var j = 0u; j < sp.nsum; j++) {
        s += slice_src4((((j * sp.b_out + bo) * sp.t_in + sp.offset + t) * sp.d + i % sp.d) / 4u);
    }
    slice_out4[q] = s;
}

// ---- slice_backward: out [B, T, D] = dy [B, S, D] at tokens start .. start + S, 0 elsewhere
// (every element written once: no zero fill before it) ----
struct PadParams {
    n: u32, // B * T * D
    d: u32,
    t: u32,
    s: u32,
    start: u32,
}
@group(0) @binding(0) var<uniform> padp: PadParams;
//@input pad_dy 1
@group(0) @binding(2) var<storage, read_write> pad_out: array<f32>;

@compute @workgroup_size(WG)
fn slice_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= padp.n) { return; }
    let r = i / padp.d;
    let t = r % padp.t;
    var v = 0.0;
    if (t >= padp.start && t < padp.start + padp.s) {
        v = pad_dy(((r / padp.t) * padp.s + t - padp.start) * padp.d + i % padp.d);
    }
    pad_out[i] = v;
}

// The same four elements at a time where D % 4 == 0 (a quad never straddles a row): one vec4
// read and store per invocation.
@group(0) @binding(2) var<storage, read_write> pad_out4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn slice_backward_quads(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q4 = index(wg, lid, nwg);
    let i = 4u * q4;
    if (i >= padp.n) { return; }
    let r = i / padp.d;
    let t = r % padp.t;
    var v = vec4<f32>(0.0);
    if (t >= padp.start && t < padp.start + padp.s) {
        v = pad_dy4((((r / padp.t) * padp.s + t - padp.start) * padp.d + i % padp.d) / 4u);
    }
    pad_out4[q4] = v;
}

// ---- add_pos: y = x, plus pos[t - offset, :] on tokens offset .. offset + p_len ----
struct PosParams {
    n: u32,
    d: u32,
    t: u32,
    offset: u32,
    p_len: u32,
}
@group(0) @binding(0) var<uniform> pp: PosParams;
//@input pos_x 1
//@input pos_table 2
@group(0) @binding(3) var<storage, read_write> pos_out: array<f32>;

@compute @workgroup_size(WG)
fn add_pos(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= pp.n) { return; }
    let d = i % pp.d;
    let t = (i / pp.d) % pp.t;
    var v = pos_x(i);
    if (t >= pp.offset && t < pp.offset + pp.p_len) {
        v += pos_table((t - pp.offset) * pp.d + d);
    }
    pos_out[i] = v;
}

// add_pos with four elements an invocation where D % 4 == 0 (a quad never straddles a
// token): one texel of x and of the table, one vec4 store (llvmpipe loops over the lanes
// once per store, not once per element).
@group(0) @binding(3) var<storage, read_write> pos_out4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn add_pos_quads(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = index(wg, lid, nwg);
    let i = 4u * q;
    if (i >= pp.n) { return; }
    let t = (i / pp.d) % pp.t;
    var v = pos_x4(q);
    if (t >= pp.offset && t < pp.offset + pp.p_len) {
        v += pos_table4(((t - pp.offset) * pp.d + i % pp.d) / 4u);
    }
    pos_out4[q] = v;
}

// ---- row-wise ops with a per-channel vector: mask token and LayerScale forward ----
struct RowParams {
    n: u32,
    d: u32,
}
@group(0) @binding(0) var<uniform> rp: RowParams;
//@input row_x 1
@group(0) @binding(2) var<storage, read> row_mask: array<u32>;
//@input row_token 3
@group(0) @binding(4) var<storage, read_write> row_out: array<f32>;
// LayerScale uses (x, gamma, out) at bindings 1..3; x and gamma are `//@input`s.
//@input ls_x 1
//@input ls_gamma 2
@group(0) @binding(3) var<storage, read_write> ls_out: array<f32>;

// y = token where mask[row] != 0, else x (the row keeps its slot, so a positional embedding
// added afterwards still lands on it).
@compute @workgroup_size(WG)
fn mask_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= rp.n) { return; }
    row_out[i] = select(row_x(i), row_token(i % rp.d), row_mask[i / rp.d] != 0u);
}

// mask_forward with four elements an invocation where D % 4 == 0.
@group(0) @binding(4) var<storage, read_write> row_out4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn mask_forward_quads(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = index(wg, lid, nwg);
    let i = 4u * q;
    if (i >= rp.n) { return; }
    row_out4[q] = select(row_x4(q), row_token4((i % rp.d) / 4u), row_mask[i / rp.d] != 0u);
}

// One invocation per 4 elements: a texel of x and one of gamma when D % 4 == 0.
@compute @workgroup_size(WG)
fn layer_scale_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = index(wg, lid, nwg);
    if (4u * q >= rp.n) { return; }
    if (rp.d % 4u == 0u) {
        let v = ls_x4(q) * ls_gamma4((4u * q % rp.d) / 4u);
        for (var c = 0u; c < 4u; c++) { ls_out[4u * q + c] = v[c]; }
        return;
    }
    for (var c = 0u; c < 4u; c++) {
        let i = 4u * q + c;
        if (i < rp.n) { ls_out[i] = ls_x(i) * ls_gamma(i % rp.d); }
    }
}

// ---- fused backward + column partial sums ----
// One invocation per (row chunk c, channel d): writes dx for the chunk's rows of column d and
// partial[c, d] = that chunk's contribution to the per-channel gradient. The host sums the
// partials over chunks with matmul's bias_backward (fixed order), so no atomics anywhere.
// With want_dx = 0 (a frozen input) dx is not written (a small scratch is bound there).
struct ReduceParams {
    n: u32, // chunks * D
    d: u32,
    rows: u32,
    chunk: u32,
    want_dx: u32,
}
@group(0) @binding(0) var<uniform> redp: ReduceParams;
// layer_scale_backward: x, gamma, dy -> dx, partial (x and gamma as in the forward)
//@input lsb_dy 3
@group(0) @binding(4) var<storage, read_write> lsb_dx: array<f32>;
@group(0) @binding(5) var<storage, read_write> lsb_partial: array<f32>;

@compute @workgroup_size(WG)
fn layer_scale_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= redp.n) { return; }
    let d = i % redp.d;
    let c = i / redp.d;
    let g = ls_gamma(d);
    let r1 = min((c + 1u) * redp.chunk, redp.rows);
    var s = 0.0;
    for (var r = c * redp.chunk; r < r1; r++) {
        let e = r * redp.d + d;
        let dy = lsb_dy(e);
        if (redp.want_dx != 0u) { lsb_dx[e] = dy * g; }
        s += dy * ls_x(e);
    }
    lsb_partial[i] = s;
}

// mask_backward: mask, dy -> dx (dy where kept, 0 where masked), partial (dy summed over masked rows)
@group(0) @binding(1) var<storage, read> mb_mask: array<u32>;
//@input mb_dy 2
@group(0) @binding(3) var<storage, read_write> mb_dx: array<f32>;
@group(0) @binding(4) var<storage, read_write> mb_partial: array<f32>;

@compute @workgroup_size(WG)
fn mask_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= redp.n) { return; }
    let d = i % redp.d;
    let c = i / redp.d;
    let r1 = min((c + 1u) * redp.chunk, redp.rows);
    var s = 0.0;
    for (var r = c * redp.chunk; r < r1; r++) {
        let e = r * redp.d + d;
        let dy = mb_dy(e);
        let masked = mb_mask[r] != 0u;
        if (redp.want_dx != 0u) { mb_dx[e] = select(dy, 0.0, masked); }
        s += select(0.0, dy, masked);
    }
    mb_partial[i] = s;
}

// mask_backward with four channels an invocation where D % 4 == 0 (the same sums, channel by
// channel); partial and dx as vec4s.
@group(0) @binding(3) var<storage, read_write> mb_dx4: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> mb_partial4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn mask_backward_quads(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = index(wg, lid, nwg);
    let i = 4u * t;
    if (i >= redp.n) { return; }
    let d4 = redp.d / 4u;
    let dq = (i % redp.d) / 4u;
    let c = i / redp.d;
    let r1 = min((c + 1u) * redp.chunk, redp.rows);
    var s = vec4<f32>(0.0);
    for (var r = c * redp.chunk; r < r1; r++) {
        let e4 = r * d4 + dq;
        let dy = mb_dy4(e4);
        let masked = mb_mask[r] != 0u;
        if (redp.want_dx != 0u) { mb_dx4[e4] = select(dy, vec4<f32>(0.0), masked); }
        s += select(vec4<f32>(0.0), dy, masked);
    }
    mb_partial4[t] = s;
}

// ---- gather rows by index and its deterministic scatter-add backward ----
struct GatherParams {
    n: u32, // B * M * D
    d: u32,
    m: u32,
    t: u32,
    bx: u32, // batch of the gathered tensor (1 broadcasts it over the index batch)
    offset: u32, // gather_forward: rows idx + offset (0 elsewhere)
}
@group(0) @binding(0) var<uniform> gp: GatherParams;
//@input g_src 1
@group(0) @binding(2) var<storage, read> g_idx: array<u32>;
@group(0) @binding(3) var<storage, read_write> g_out: array<f32>;

// out[b, m, :] = x[b % bx, idx[b, m] + offset, :]; a row >= T yields zeros.
@compute @workgroup_size(WG)
fn gather_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= gp.n) { return; }
    let d = i % gp.d;
    let r = i / gp.d;
    let b = r / gp.m;
    let t = g_idx[r] + gp.offset;
    var v = 0.0;
    if (t < gp.t && t >= gp.offset) {
        v = g_src(((b % gp.bx) * gp.t + t) * gp.d + d);
    }
    g_out[i] = v;
}

// gather_forward with four elements an invocation where D % 4 == 0: one index load and one
// texel for the four.
@group(0) @binding(3) var<storage, read_write> g_out4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn gather_forward_quads(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = index(wg, lid, nwg);
    let i = 4u * q;
    if (i >= gp.n) { return; }
    let r = i / gp.d;
    let b = r / gp.m;
    let t = g_idx[r] + gp.offset;
    var v = vec4<f32>(0.0);
    if (t < gp.t && t >= gp.offset) {
        v = g_src4((((b % gp.bx) * gp.t + t) * gp.d + i % gp.d) / 4u);
    }
    g_out4[q] = v;
}

// link[b, m] = the next m' > m with idx[b, m'] == idx[b, m] (M if none), with bit 31 set when
// some m' < m has the same index. This chains duplicates so the scatter below sums them in
// increasing m from one invocation per destination row.
@group(0) @binding(1) var<storage, read> l_idx: array<u32>;
@group(0) @binding(2) var<storage, read_write> l_link: array<u32>;

const HAS_PRED: u32 = 0x80000000u;

@compute @workgroup_size(WG)
fn gather_link(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= gp.n) { return; } // n = B * M here
    let mi = i % gp.m;
    let base = i - mi;
    let t = l_idx[i];
    var flag = 0u;
    for (var j = 0u; j < mi; j++) {
        if (l_idx[base + j] == t) {
            flag = HAS_PRED;
            break;
        }
    }
    var next = gp.m;
    for (var j = mi + 1u; j < gp.m; j++) {
        if (l_idx[base + j] == t) {
            next = j;
            break;
        }
    }
    l_link[i] = next | flag;
}

// dx[b, idx[b, m], :] = sum of dy[b, m', :] over the chain starting at the first m (dx is
// zero-filled by the host, so rows nobody gathered stay 0).
//@input s_dy 1
@group(0) @binding(2) var<storage, read> s_idx: array<u32>;
@group(0) @binding(3) var<storage, read> s_link: array<u32>;
@group(0) @binding(4) var<storage, read_write> s_dx: array<f32>;

@compute @workgroup_size(WG)
fn gather_scatter(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= gp.n) { return; }
    let d = i % gp.d;
    let r = i / gp.d;
    let t = s_idx[r];
    if ((s_link[r] & HAS_PRED) != 0u || t >= gp.t) { return; }
    let mi = r % gp.m;
    let base = r - mi;
    var s = 0.0;
    var j = mi;
    loop {
        s += s_dy((base + j) * gp.d + d);
        j = s_link[base + j] & ~HAS_PRED;
        if (j >= gp.m) { break; }
    }
    s_dx[((base / gp.m) * gp.t + t) * gp.d + d] = s;
}

// gather_scatter with four elements an invocation where D % 4 == 0 (the same chain, the same
// sums element by element).
@group(0) @binding(4) var<storage, read_write> s_dx4: array<vec4<f32>>;

@compute @workgroup_size(WG)
fn gather_scatter_quads(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = index(wg, lid, nwg);
    let i = 4u * q;
    if (i >= gp.n) { return; }
    let r = i / gp.d;
    let t = s_idx[r];
    if ((s_link[r] & HAS_PRED) != 0u || t >= gp.t) { return; }
    let mi = r % gp.m;
    let base = r - mi;
    let d4 = gp.d / 4u;
    let c = (i % gp.d) / 4u;
    var s = vec4<f32>(0.0);
    var j = mi;
    loop {
        s += s_dy4((base + j) * d4 + c);
        j = s_link[base + j] & ~HAS_PRED;
        if (j >= gp.m) { break; }
    }
    s_dx4[((base / gp.m) * gp.t + t) * d4 + c] = s;
}
