// Fused multi-head attention, forward and backward, FlashAttention style: the Tq x Tk score
// matrix is never stored. Q [B, Tq, *], K and V [B, Tk, *], head h at columns
// off + h*DH .. off + (h+1)*DH of rows that are `stride` floats apart, so q, k and v may be
// column ranges of one packed qkv tensor (the same buffer bound three times).
//
// forward:   S = scale Q K^T (masked keys -inf), P = softmax_rows(S), O = P V,
//            LSE = log sum_j exp S (-inf for a row whose keys are all masked; its O is 0).
//            Online softmax over blocks of BK keys keeps only running max, sum and O.
// backward:  stats = (LSE, D = rowsum(dO * O)) per row            (attention_backward_stats)
//            P = exp(S - LSE), dS = P (dO V^T - D)
//            dQ = scale dS K        (attention_backward_dq: over query blocks, loops keys)
//            dK = scale dS^T Q, dV = P^T dO (attention_backward_dkv: over key blocks, loops
//            queries). Each gradient element is summed by one invocation in a fixed order:
//            no atomics, deterministic.
//
// Work split: workgroup (x: block of WG*TQ query rows (keys for dkv), y: head, z: batch).
// Invocation `lid` owns rows first + i*WG, i < TQ (TK for dkv) and accumulates O (dq; dk, dv)
// in place in the output buffer: no private row arrays, which lavapipe spills to slow
// per-lane scratch and compiles for minutes. Every invocation of a workgroup walks the same
// keys (queries), so those loads have uniform addresses. Loops run over the head dim
// outermost so that each per-lane row read feeds a block of BK keys (BQ queries) whose
// TQ x BK scores live in registers. Rows past the end are clamped for loads and never stored.
//
// Host-defined constants (prepended): DH head dim; WG invocations per workgroup; TQ query
// rows per invocation and BK keys per block (forward, dq); TK key rows per invocation and BQ
// queries per block (dkv). Scale is folded into q on load.

struct Params {
    batch: u32,
    tq: u32,
    tk: u32,
    heads: u32,
    scale: f32,
    has_mask: u32,
    // row stride and column offset (elements) of each operand
    q_stride: u32,
    q_off: u32,
    k_stride: u32,
    k_off: u32,
    v_stride: u32,
    v_off: u32,
    // O and dO: contiguous [B, Tq, heads*DH]
    o_stride: u32,
    // gradients: dq (dq kernel) or dk (dkv kernel) at binding 7, dv at binding 8
    ga_stride: u32,
    ga_off: u32,
    gb_stride: u32,
    gb_off: u32,
    // -inf, the LSE of a row with no attended key: from the host, because WGSL forbids a
    // non-finite constant (bitcast<f32>(0xff800000u) is a shader-creation error in tint)
    lse_empty: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q_in: array<f32>;
@group(0) @binding(2) var<storage, read> k_in: array<f32>;
@group(0) @binding(3) var<storage, read> v_in: array<f32>;
@group(0) @binding(4) var<storage, read> mask_in: array<u32>;
// forward outputs
@group(0) @binding(5) var<storage, read_write> o_out: array<f32>;
@group(0) @binding(6) var<storage, read_write> lse_out: array<f32>;
// backward inputs and outputs
@group(0) @binding(5) var<storage, read> do_in: array<f32>;
@group(0) @binding(6) var<storage, read> stats_in: array<vec2<f32>>;
@group(0) @binding(7) var<storage, read_write> grad_a: array<f32>;
@group(0) @binding(8) var<storage, read_write> grad_b: array<f32>;

const DH4: u32 = (DH + 3u) / 4u;
// Running-max start and masked-score value: finite so that exp(m - m_new) is never NaN.
const NEG: f32 = -1.0e30;

// Four consecutive head-dim elements from d4*4 (zero past DH when DH % 4 != 0). One function
// per buffer: an entry point may only touch the globals of its own binding layout.
fn ld_q(base: u32, d4: u32) -> vec4<f32> {
    let i = base + d4 * 4u;
    if (DH % 4u == 0u) {
        return vec4<f32>(q_in[i], q_in[i + 1u], q_in[i + 2u], q_in[i + 3u]);
    }
    var r = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c++) {
        if (d4 * 4u + c < DH) {
            r[c] = q_in[i + c];
        }
    }
    return r;
}

fn ld_k(base: u32, d4: u32) -> vec4<f32> {
    let i = base + d4 * 4u;
    if (DH % 4u == 0u) {
        return vec4<f32>(k_in[i], k_in[i + 1u], k_in[i + 2u], k_in[i + 3u]);
    }
    var r = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c++) {
        if (d4 * 4u + c < DH) {
            r[c] = k_in[i + c];
        }
    }
    return r;
}

fn ld_v(base: u32, d4: u32) -> vec4<f32> {
    let i = base + d4 * 4u;
    if (DH % 4u == 0u) {
        return vec4<f32>(v_in[i], v_in[i + 1u], v_in[i + 2u], v_in[i + 3u]);
    }
    var r = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c++) {
        if (d4 * 4u + c < DH) {
            r[c] = v_in[i + c];
        }
    }
    return r;
}

fn ld_do(base: u32, d4: u32) -> vec4<f32> {
    let i = base + d4 * 4u;
    if (DH % 4u == 0u) {
        return vec4<f32>(do_in[i], do_in[i + 1u], do_in[i + 2u], do_in[i + 3u]);
    }
    var r = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c++) {
        if (d4 * 4u + c < DH) {
            r[c] = do_in[i + c];
        }
    }
    return r;
}

fn ld_o(base: u32, d4: u32) -> vec4<f32> {
    let i = base + d4 * 4u;
    if (DH % 4u == 0u) {
        return vec4<f32>(o_out[i], o_out[i + 1u], o_out[i + 2u], o_out[i + 3u]);
    }
    var r = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c++) {
        if (d4 * 4u + c < DH) {
            r[c] = o_out[i + c];
        }
    }
    return r;
}

fn ld_ga(base: u32, d4: u32) -> vec4<f32> {
    let i = base + d4 * 4u;
    if (DH % 4u == 0u) {
        return vec4<f32>(grad_a[i], grad_a[i + 1u], grad_a[i + 2u], grad_a[i + 3u]);
    }
    var r = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c++) {
        if (d4 * 4u + c < DH) {
            r[c] = grad_a[i + c];
        }
    }
    return r;
}

fn ld_gb(base: u32, d4: u32) -> vec4<f32> {
    let i = base + d4 * 4u;
    if (DH % 4u == 0u) {
        return vec4<f32>(grad_b[i], grad_b[i + 1u], grad_b[i + 2u], grad_b[i + 3u]);
    }
    var r = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c++) {
        if (d4 * 4u + c < DH) {
            r[c] = grad_b[i + c];
        }
    }
    return r;
}

// Store four head-dim elements from d4*4, skipping those past DH.
fn st_o(base: u32, d4: u32, v: vec4<f32>) {
    for (var c = 0u; c < 4u; c++) {
        if (DH % 4u == 0u || d4 * 4u + c < DH) {
            o_out[base + d4 * 4u + c] = v[c];
        }
    }
}

fn st_ga(base: u32, d4: u32, v: vec4<f32>) {
    for (var c = 0u; c < 4u; c++) {
        if (DH % 4u == 0u || d4 * 4u + c < DH) {
            grad_a[base + d4 * 4u + c] = v[c];
        }
    }
}

fn st_gb(base: u32, d4: u32, v: vec4<f32>) {
    for (var c = 0u; c < 4u; c++) {
        if (DH % 4u == 0u || d4 * 4u + c < DH) {
            grad_b[base + d4 * 4u + c] = v[c];
        }
    }
}

fn hsum(v: vec4<f32>) -> f32 {
    return (v.x + v.y) + (v.z + v.w);
}

fn key_ok(b: u32, j: u32) -> bool {
    return j < p.tk && (p.has_mask == 0u || mask_in[b * p.tk + min(j, p.tk - 1u)] != 0u);
}

// Element offset of head `h` in row `row` of batch `b` of an operand with `t` rows.
fn row_base(b: u32, t: u32, row: u32, stride: u32, off: u32, h: u32) -> u32 {
    return (b * t + row) * stride + off + h * DH;
}

@compute @workgroup_size(WG)
fn attention_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let h = wg.y;
    let b = wg.z;
    let first = wg.x * WG * TQ + lid.x;
    // per query row: q and O row offsets; O accumulates in place (unnormalised)
    var qb: array<u32, TQ>;
    var ob: array<u32, TQ>;
    var mine: array<bool, TQ>;
    var m: array<f32, TQ>;
    var l: array<f32, TQ>;
    for (var i = 0u; i < TQ; i++) {
        // rows past Tq are clamped and never stored, so every lane runs the same loops
        mine[i] = first + i * WG < p.tq;
        let row = min(first + i * WG, p.tq - 1u);
        qb[i] = row_base(b, p.tq, row, p.q_stride, p.q_off, h);
        ob[i] = row_base(b, p.tq, row, p.o_stride, 0u, h);
        if (mine[i]) {
            for (var d4 = 0u; d4 < DH4; d4++) {
                st_o(ob[i], d4, vec4<f32>(0.0));
            }
        }
        m[i] = NEG;
        l[i] = 0.0;
    }
    for (var k0 = 0u; k0 < p.tk; k0 += BK) {
        // s[i * BK + jj]: score of query i with key k0 + jj, then its unnormalised probability.
        // d outermost: each per-lane q read feeds BK keys (uniform loads).
        var s: array<f32, TQ * BK>;
        for (var d4 = 0u; d4 < DH4; d4++) {
            var qv: array<vec4<f32>, TQ>;
            for (var i = 0u; i < TQ; i++) {
                qv[i] = ld_q(qb[i], d4) * p.scale;
            }
            for (var jj = 0u; jj < BK; jj++) {
                let kb = row_base(b, p.tk, min(k0 + jj, p.tk - 1u), p.k_stride, p.k_off, h);
                let kv = ld_k(kb, d4);
                for (var i = 0u; i < TQ; i++) {
                    s[i * BK + jj] += dot(qv[i], kv);
                }
            }
        }
        var ok: array<bool, BK>;
        for (var jj = 0u; jj < BK; jj++) {
            ok[jj] = key_ok(b, k0 + jj);
            for (var i = 0u; i < TQ; i++) {
                s[i * BK + jj] = select(NEG, s[i * BK + jj], ok[jj]);
            }
        }
        var corr: array<f32, TQ>;
        for (var i = 0u; i < TQ; i++) {
            var mx = m[i];
            for (var jj = 0u; jj < BK; jj++) {
                mx = max(mx, s[i * BK + jj]);
            }
            corr[i] = exp(m[i] - mx);
            var sum = 0.0;
            for (var jj = 0u; jj < BK; jj++) {
                let e = select(0.0, exp(s[i * BK + jj] - mx), ok[jj]);
                s[i * BK + jj] = e;
                sum += e;
            }
            l[i] = l[i] * corr[i] + sum;
            m[i] = mx;
        }
        for (var d4 = 0u; d4 < DH4; d4++) {
            var acc: array<vec4<f32>, TQ>;
            for (var i = 0u; i < TQ; i++) {
                acc[i] = ld_o(ob[i], d4) * corr[i];
            }
            for (var jj = 0u; jj < BK; jj++) {
                let vb = row_base(b, p.tk, min(k0 + jj, p.tk - 1u), p.v_stride, p.v_off, h);
                let vv = ld_v(vb, d4);
                for (var i = 0u; i < TQ; i++) {
                    acc[i] = fma(vec4<f32>(s[i * BK + jj]), vv, acc[i]);
                }
            }
            for (var i = 0u; i < TQ; i++) {
                if (mine[i]) {
                    st_o(ob[i], d4, acc[i]);
                }
            }
        }
    }
    for (var i = 0u; i < TQ; i++) {
        let row = first + i * WG;
        if (row < p.tq) {
            let has = l[i] > 0.0;
            let inv = select(0.0, 1.0 / l[i], has);
            let base = row_base(b, p.tq, row, p.o_stride, 0u, h);
            for (var d4 = 0u; d4 < DH4; d4++) {
                st_o(base, d4, ld_o(base, d4) * inv);
            }
            lse_out[(b * p.heads + h) * p.tq + row] = select(p.lse_empty, m[i] + log(l[i]), has);
        }
    }
}

// stats[(b*H + h)*Tq + i] = (LSE, rowsum(dO * O)); one invocation per row, 64 per workgroup.
// Bindings: 1 O, 2 dO, 3 LSE, 4 stats.
//@input so_in 1
//@input sdo_in 2
@group(0) @binding(3) var<storage, read> slse_in: array<f32>;
@group(0) @binding(4) var<storage, read_write> stats_out: array<vec2<f32>>;

@compute @workgroup_size(64)
fn attention_backward_stats(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = (wg.x + wg.y * nwg.x) * 64u + lid.x;
    let bh = idx / p.tq;
    if (bh >= p.batch * p.heads) {
        return;
    }
    let row = idx % p.tq;
    let b = bh / p.heads;
    let h = bh % p.heads;
    let base = row_base(b, p.tq, row, p.o_stride, 0u, h);
    var acc = 0.0;
    if (DH % 4u == 0u) {
        // base is a multiple of 4 too: rows hold heads * DH floats
        for (var d4 = 0u; d4 < DH / 4u; d4++) {
            acc += dot(so_in4(base / 4u + d4), sdo_in4(base / 4u + d4));
        }
    } else {
        for (var d = 0u; d < DH; d++) {
            acc = fma(so_in(base + d), sdo_in(base + d), acc);
        }
    }
    stats_out[idx] = vec2<f32>(slse_in[idx], acc);
}

@compute @workgroup_size(WG)
fn attention_backward_dq(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let h = wg.y;
    let b = wg.z;
    let first = wg.x * WG * TQ + lid.x;
    // per query row: q, dO and dq row offsets, LSE, rowsum(dO * O); dq accumulates in place
    var qb: array<u32, TQ>;
    var ob: array<u32, TQ>;
    var gb: array<u32, TQ>;
    var mine: array<bool, TQ>;
    var lse: array<f32, TQ>;
    var drow: array<f32, TQ>;
    for (var i = 0u; i < TQ; i++) {
        mine[i] = first + i * WG < p.tq;
        let row = min(first + i * WG, p.tq - 1u);
        qb[i] = row_base(b, p.tq, row, p.q_stride, p.q_off, h);
        ob[i] = row_base(b, p.tq, row, p.o_stride, 0u, h);
        gb[i] = row_base(b, p.tq, row, p.ga_stride, p.ga_off, h);
        let st = stats_in[(b * p.heads + h) * p.tq + row];
        lse[i] = st.x;
        drow[i] = st.y;
        if (mine[i]) {
            for (var d4 = 0u; d4 < DH4; d4++) {
                st_ga(gb[i], d4, vec4<f32>(0.0));
            }
        }
    }
    for (var k0 = 0u; k0 < p.tk; k0 += BK) {
        // ds[i * BK + jj] for query i and key k0 + jj, from the scores and dp = dO . v
        var ds: array<f32, TQ * BK>;
        var dp: array<f32, TQ * BK>;
        for (var d4 = 0u; d4 < DH4; d4++) {
            var qv: array<vec4<f32>, TQ>;
            var dov: array<vec4<f32>, TQ>;
            for (var i = 0u; i < TQ; i++) {
                qv[i] = ld_q(qb[i], d4) * p.scale;
                dov[i] = ld_do(ob[i], d4);
            }
            for (var jj = 0u; jj < BK; jj++) {
                let jc = min(k0 + jj, p.tk - 1u);
                let kv = ld_k(row_base(b, p.tk, jc, p.k_stride, p.k_off, h), d4);
                let vv = ld_v(row_base(b, p.tk, jc, p.v_stride, p.v_off, h), d4);
                for (var i = 0u; i < TQ; i++) {
                    ds[i * BK + jj] += dot(qv[i], kv);
                    dp[i * BK + jj] += dot(dov[i], vv);
                }
            }
        }
        for (var jj = 0u; jj < BK; jj++) {
            let ok = key_ok(b, k0 + jj);
            for (var i = 0u; i < TQ; i++) {
                // select, not multiply: exp may be inf for a fully masked row (LSE = -inf)
                let pr = select(0.0, exp(ds[i * BK + jj] - lse[i]), ok);
                ds[i * BK + jj] = p.scale * pr * (dp[i * BK + jj] - drow[i]);
            }
        }
        for (var d4 = 0u; d4 < DH4; d4++) {
            var acc: array<vec4<f32>, TQ>;
            for (var i = 0u; i < TQ; i++) {
                acc[i] = ld_ga(gb[i], d4);
            }
            for (var jj = 0u; jj < BK; jj++) {
                let kb = row_base(b, p.tk, min(k0 + jj, p.tk - 1u), p.k_stride, p.k_off, h);
                let kv = ld_k(kb, d4);
                for (var i = 0u; i < TQ; i++) {
                    acc[i] = fma(vec4<f32>(ds[i * BK + jj]), kv, acc[i]);
                }
            }
            for (var i = 0u; i < TQ; i++) {
                if (mine[i]) {
                    st_ga(gb[i], d4, acc[i]);
                }
            }
        }
    }
}

@compute @workgroup_size(WG)
fn attention_backward_dkv(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let h = wg.y;
    let b = wg.z;
    let first = wg.x * WG * TK + lid.x;
    // per key row: k, v, dk, dv row offsets; dk and dv accumulate in place
    var kb: array<u32, TK>;
    var vb: array<u32, TK>;
    var gkb: array<u32, TK>;
    var gvb: array<u32, TK>;
    var ok: array<bool, TK>;
    var mine: array<bool, TK>;
    for (var jj = 0u; jj < TK; jj++) {
        let j = first + jj * WG;
        mine[jj] = j < p.tk;
        ok[jj] = key_ok(b, j);
        let jc = min(j, p.tk - 1u);
        kb[jj] = row_base(b, p.tk, jc, p.k_stride, p.k_off, h);
        vb[jj] = row_base(b, p.tk, jc, p.v_stride, p.v_off, h);
        gkb[jj] = row_base(b, p.tk, jc, p.ga_stride, p.ga_off, h);
        gvb[jj] = row_base(b, p.tk, jc, p.gb_stride, p.gb_off, h);
        if (mine[jj]) {
            for (var d4 = 0u; d4 < DH4; d4++) {
                st_ga(gkb[jj], d4, vec4<f32>(0.0));
                st_gb(gvb[jj], d4, vec4<f32>(0.0));
            }
        }
    }
    for (var i0 = 0u; i0 < p.tq; i0 += BQ) {
        // pr, ds[jj * BQ + ii]: probability and score gradient of key jj with query i0 + ii
        var pr: array<f32, TK * BQ>;
        var ds: array<f32, TK * BQ>;
        for (var d4 = 0u; d4 < DH4; d4++) {
            var kv: array<vec4<f32>, TK>;
            var vv: array<vec4<f32>, TK>;
            for (var jj = 0u; jj < TK; jj++) {
                kv[jj] = ld_k(kb[jj], d4);
                vv[jj] = ld_v(vb[jj], d4);
            }
            for (var ii = 0u; ii < BQ; ii++) {
                let ic = min(i0 + ii, p.tq - 1u);
                let qv = ld_q(row_base(b, p.tq, ic, p.q_stride, p.q_off, h), d4) * p.scale;
                let dov = ld_do(row_base(b, p.tq, ic, p.o_stride, 0u, h), d4);
                for (var jj = 0u; jj < TK; jj++) {
                    pr[jj * BQ + ii] += dot(kv[jj], qv);
                    ds[jj * BQ + ii] += dot(vv[jj], dov);
                }
            }
        }
        for (var ii = 0u; ii < BQ; ii++) {
            let i = i0 + ii;
            let st = stats_in[(b * p.heads + h) * p.tq + min(i, p.tq - 1u)];
            for (var jj = 0u; jj < TK; jj++) {
                let pj = select(0.0, exp(pr[jj * BQ + ii] - st.x), ok[jj] && i < p.tq);
                pr[jj * BQ + ii] = pj;
                ds[jj * BQ + ii] = pj * (ds[jj * BQ + ii] - st.y);
            }
        }
        for (var d4 = 0u; d4 < DH4; d4++) {
            var qv: array<vec4<f32>, BQ>;
            var dov: array<vec4<f32>, BQ>;
            for (var ii = 0u; ii < BQ; ii++) {
                let ic = min(i0 + ii, p.tq - 1u);
                qv[ii] = ld_q(row_base(b, p.tq, ic, p.q_stride, p.q_off, h), d4) * p.scale;
                dov[ii] = ld_do(row_base(b, p.tq, ic, p.o_stride, 0u, h), d4);
            }
            for (var jj = 0u; jj < TK; jj++) {
                var a = ld_ga(gkb[jj], d4);
                var c = ld_gb(gvb[jj], d4);
                for (var ii = 0u; ii < BQ; ii++) {
                    a = fma(vec4<f32>(ds[jj * BQ + ii]), qv[ii], a);
                    c = fma(vec4<f32>(pr[jj * BQ + ii]), dov[ii], c);
                }
                if (mine[jj]) {
                    st_ga(gkb[jj], d4, a);
                    st_gb(gvb[jj], d4, c);
                }
            }
        }
    }
}


// ---- FlashAttention-2 style (Tuning::attn_flash, GPUs) ----
// One invocation per row (a query for the forward and dQ, a key for dK/dV), WG rows per
// workgroup, the row's operands and accumulators in private arrays (registers on a GPU,
// whose compiler unrolls these constant loops; written as loops, not //@for blocks, so that
// llvmpipe compiles them in seconds for the tests). The
// other side is walked in tiles of BT rows that the workgroup loads into workgroup memory
// first (K and V for the forward and dQ, Q scaled and dO for dK/dV), so every invocation
// reads them from there instead of from global memory; the forward takes each tile's
// scores together (one running-max correction per tile). The same arithmetic as the
// kernels above, up to the order of the sums; outputs are written once, at the end.
// Host-defined: FA = 1 and BT, with 2 * BT * DH4 vec4s within the workgroup memory.
//@if FA
var<workgroup> tile_a: array<vec4<f32>, BT * DH4>;
var<workgroup> tile_b: array<vec4<f32>, BT * DH4>;

// Keys k0 .. k0 + BT into the tiles (k, v), clamped past Tk (the caller masks them). One
// function per side: the forward may not name do_in, which shares o_out's binding.
fn load_kv(b: u32, h: u32, k0: u32, li: u32) {
    for (var e = li; e < BT * DH4; e += WG) {
        let r = min(k0 + e / DH4, p.tk - 1u);
        tile_a[e] = ld_k(row_base(b, p.tk, r, p.k_stride, p.k_off, h), e % DH4);
        tile_b[e] = ld_v(row_base(b, p.tk, r, p.v_stride, p.v_off, h), e % DH4);
    }
}

// Queries i0 .. i0 + BT into the tiles (q scaled, dO), clamped past Tq.
fn load_qdo(b: u32, h: u32, i0: u32, li: u32) {
    for (var e = li; e < BT * DH4; e += WG) {
        let r = min(i0 + e / DH4, p.tq - 1u);
        tile_a[e] = ld_q(row_base(b, p.tq, r, p.q_stride, p.q_off, h), e % DH4) * p.scale;
        tile_b[e] = ld_do(row_base(b, p.tq, r, p.o_stride, 0u, h), e % DH4);
    }
}

@compute @workgroup_size(WG)
fn attention_forward_flash(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let h = wg.y;
    let b = wg.z;
    let row = wg.x * WG + li;
    let qb = row_base(b, p.tq, min(row, p.tq - 1u), p.q_stride, p.q_off, h);
    var q: array<vec4<f32>, DH4>;
    var acc: array<vec4<f32>, DH4>;
    for (var d = 0u; d < DH4; d++) {
        q[d] = ld_q(qb, d) * p.scale;
        acc[d] = vec4<f32>(0.0);
    }
    var m = NEG;
    var l = 0.0;
    for (var k0 = 0u; k0 < p.tk; k0 += BT) {
        load_kv(b, h, k0, li);
        workgroupBarrier();
        // the tile's scores (masked: NEG), then one correction of the running sums
        var s: array<f32, BT>;
        var mx = m;
        for (var j = 0u; j < BT; j++) {
            var sj = 0.0;
            for (var d = 0u; d < DH4; d++) {
                sj += dot(q[d], tile_a[j * DH4 + d]);
            }
            s[j] = select(NEG, sj, key_ok(b, k0 + j));
            mx = max(mx, s[j]);
        }
        let corr = exp(m - mx);
        l *= corr;
        for (var d = 0u; d < DH4; d++) {
            acc[d] *= corr;
        }
        for (var j = 0u; j < BT; j++) {
            let e = select(0.0, exp(s[j] - mx), key_ok(b, k0 + j));
            l += e;
            for (var d = 0u; d < DH4; d++) {
                acc[d] = fma(vec4<f32>(e), tile_b[j * DH4 + d], acc[d]);
            }
        }
        m = mx;
        workgroupBarrier();
    }
    if (row < p.tq) {
        let has = l > 0.0;
        let inv = select(0.0, 1.0 / l, has);
        let ob = row_base(b, p.tq, row, p.o_stride, 0u, h);
        for (var d = 0u; d < DH4; d++) {
            st_o(ob, d, acc[d] * inv);
        }
        lse_out[(b * p.heads + h) * p.tq + row] = select(p.lse_empty, m + log(l), has);
    }
}

@compute @workgroup_size(WG)
fn attention_backward_dq_flash(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let h = wg.y;
    let b = wg.z;
    let row = wg.x * WG + li;
    let rc = min(row, p.tq - 1u);
    let qb = row_base(b, p.tq, rc, p.q_stride, p.q_off, h);
    let ob = row_base(b, p.tq, rc, p.o_stride, 0u, h);
    let st = stats_in[(b * p.heads + h) * p.tq + rc];
    var q: array<vec4<f32>, DH4>;
    var dov: array<vec4<f32>, DH4>;
    var acc: array<vec4<f32>, DH4>;
    for (var d = 0u; d < DH4; d++) {
        q[d] = ld_q(qb, d) * p.scale;
        dov[d] = ld_do(ob, d);
        acc[d] = vec4<f32>(0.0);
    }
    for (var k0 = 0u; k0 < p.tk; k0 += BT) {
        load_kv(b, h, k0, li);
        workgroupBarrier();
        for (var j = 0u; j < BT; j++) {
            var s = 0.0;
            var dp = 0.0;
            for (var d = 0u; d < DH4; d++) {
                s += dot(q[d], tile_a[j * DH4 + d]);
                dp += dot(dov[d], tile_b[j * DH4 + d]);
            }
            // select, not multiply: exp may be inf for a fully masked row (LSE = -inf)
            let ds = p.scale * select(0.0, exp(s - st.x), key_ok(b, k0 + j)) * (dp - st.y);
            for (var d = 0u; d < DH4; d++) {
                acc[d] = fma(vec4<f32>(ds), tile_a[j * DH4 + d], acc[d]);
            }
        }
        workgroupBarrier();
    }
    if (row < p.tq) {
        let gb = row_base(b, p.tq, row, p.ga_stride, p.ga_off, h);
        for (var d = 0u; d < DH4; d++) {
            st_ga(gb, d, acc[d]);
        }
    }
}

@compute @workgroup_size(WG)
fn attention_backward_dkv_flash(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let h = wg.y;
    let b = wg.z;
    let j = wg.x * WG + li;
    let jc = min(j, p.tk - 1u);
    let ok = key_ok(b, j);
    let kb = row_base(b, p.tk, jc, p.k_stride, p.k_off, h);
    let vb = row_base(b, p.tk, jc, p.v_stride, p.v_off, h);
    var kv: array<vec4<f32>, DH4>;
    var vv: array<vec4<f32>, DH4>;
    var dk: array<vec4<f32>, DH4>;
    var dv: array<vec4<f32>, DH4>;
    for (var d = 0u; d < DH4; d++) {
        kv[d] = ld_k(kb, d);
        vv[d] = ld_v(vb, d);
        dk[d] = vec4<f32>(0.0);
        dv[d] = vec4<f32>(0.0);
    }
    for (var i0 = 0u; i0 < p.tq; i0 += BT) {
        load_qdo(b, h, i0, li);
        workgroupBarrier();
        for (var i = 0u; i < BT; i++) {
            let st = stats_in[(b * p.heads + h) * p.tq + min(i0 + i, p.tq - 1u)];
            var s = 0.0;
            var dp = 0.0;
            for (var d = 0u; d < DH4; d++) {
                s += dot(kv[d], tile_a[i * DH4 + d]);
                dp += dot(vv[d], tile_b[i * DH4 + d]);
            }
            let pr = select(0.0, exp(s - st.x), ok && i0 + i < p.tq);
            let ds = pr * (dp - st.y);
            for (var d = 0u; d < DH4; d++) {
                dk[d] = fma(vec4<f32>(ds), tile_a[i * DH4 + d], dk[d]);
                dv[d] = fma(vec4<f32>(pr), tile_b[i * DH4 + d], dv[d]);
            }
        }
        workgroupBarrier();
    }
    if (j < p.tk) {
        let gkb = row_base(b, p.tk, j, p.ga_stride, p.ga_off, h);
        let gvb = row_base(b, p.tk, j, p.gb_stride, p.gb_off, h);
        for (var d = 0u; d < DH4; d++) {
            st_ga(gkb, d, dk[d]);
            st_gb(gvb, d, dv[d]);
        }
    }
}
//@end
