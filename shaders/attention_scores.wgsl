// Attention through materialized scores, for CPU adapters (kernels::attention_scores): the
// products are matmuls; S = Q K^T [rows = B*H*Tq, Tk] comes from the matmul and these turn it into
// probabilities in place. TEX = 1 reads S (and dP) from flat texture copies: on llvmpipe a texel
// fetch is ~8x cheaper than a storage-buffer load. Tk % 4 == 0 (the host pads other key
// counts with zero keys and says how many are real: `valid`). MASK = 1: a key padding mask
// (sc_mask) applies too; MASK = 2: the same mask read from a flat texture copy of its u32
// bits (`valid` % 4 == 0, so a texel holds four keys of one batch entry), where the buffer's
// four per-lane loads per texel cost the softmax most of its time on llvmpipe.
//
// scores_softmax:  P = softmax_rows(scale S) over unmasked keys, LSE per row (-inf and P = 0
//                  for a row with no unmasked key).
// scores_backward: P = exp(scale S - LSE) and dS = scale P (dP - D), D = rowsum(dO * O),
//                  written over S and dP.
// scores_backward_saved: the same dS from the forward's P (kept, binding 1; padded and masked
//                  keys are 0 there), written over dP.
struct ScoreParams {
    rows: u32,
    tk: u32,
    // rows per batch entry (H * Tq): the mask's batch index is row / rows_per_batch
    rows_per_batch: u32,
    scale: f32,
    // global index of this call's first row (calls may cover a chunk of the batch)
    row0: u32,
    // keys 0..valid are keys (the mask has `valid` entries per batch entry); columns
    // valid..tk are padding to a multiple of 4, never attended
    valid: u32,
    // -inf, the LSE of a row with no attended key: from the host, because WGSL forbids a
    // non-finite constant (bitcast<f32>(0xff800000u) is a shader-creation error in tint)
    lse_empty: f32,
}
@group(0) @binding(0) var<uniform> sp: ScoreParams;
@group(0) @binding(1) var sc_tex: texture_storage_2d<rgba32float, read>;
@group(0) @binding(2) var dp_tex: texture_storage_2d<rgba32float, read>;
@group(0) @binding(3) var<storage, read_write> sc_rw: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> dp_rw: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> sc_stats: array<vec2<f32>>;
//@if 1 - MASK / 2
@group(0) @binding(6) var<storage, read> sc_mask: array<u32>;
//@end
//@if MASK / 2
@group(0) @binding(6) var sc_mask_tex: texture_storage_2d<rgba32float, read>;
//@end
@group(0) @binding(7) var<storage, read_write> sc_lse: array<f32>;

// Texel of vec4 index t in a flat texture copy (device::FLAT_TEXELS = TEXW per row).
fn flat(t: u32) -> vec2<u32> {
    return vec2<u32>(t % TEXW, t / TEXW);
}

fn score4(r: u32, j4: u32) -> vec4<f32> {
//@if TEX
    return textureLoad(sc_tex, flat(r * (sp.tk / 4u) + j4));
//@end
//@if 1 - TEX
    return sc_rw[r * (sp.tk / 4u) + j4];
//@end
}

fn dp4(r: u32, j4: u32) -> vec4<f32> {
//@if TEX
    return textureLoad(dp_tex, flat(r * (sp.tk / 4u) + j4));
//@end
//@if 1 - TEX
    return dp_rw[r * (sp.tk / 4u) + j4];
//@end
}

// Running-max start and masked-score value: finite so that exp(m - m_new) is never NaN.
const NEG: f32 = -1.0e30;

fn hsum(v: vec4<f32>) -> f32 {
    return (v.x + v.y) + (v.z + v.w);
}

// Which of keys 4 j4 .. 4 j4 + 3 of batch entry b are attended.
fn keys_ok4(b: u32, j4: u32) -> vec4<bool> {
    let j = vec4<u32>(j4 * 4u) + vec4<u32>(0u, 1u, 2u, 3u);
    let real = j < vec4<u32>(sp.valid);
    // MASK is a constant: llvmpipe would run the mask's loads under a lane mask anyway
    if (MASK == 0u) {
        return real;
    }
    // padding columns read the row's last mask entries (and are not attended anyway)
//@if MASK / 2
    let t = b * (sp.valid / 4u) + min(j4, sp.valid / 4u - 1u);
    let m = bitcast<vec4<u32>>(textureLoad(sc_mask_tex, flat(t))) != vec4<u32>(0u);
//@end
//@if 1 - MASK / 2
    let i = vec4<u32>(b * sp.valid) + min(j, vec4<u32>(sp.valid - 1u));
    let m = vec4<bool>(sc_mask[i.x] != 0u, sc_mask[i.y] != 0u, sc_mask[i.z] != 0u, sc_mask[i.w] != 0u);
//@end
    return real & m;
}

fn score_row(wg: vec3<u32>, lid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return (wg.x + wg.y * nwg.x) * 64u + lid.x;
}

@compute @workgroup_size(64)
fn scores_softmax(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = score_row(wg, lid, nwg);
    if (r >= sp.rows) {
        return;
    }
    let b = (sp.row0 + r) / sp.rows_per_batch;
    let tk4 = sp.tk / 4u;
    let neg = vec4<f32>(NEG);
    // one pass for the running max and the sum rescaled to it, one to write P
    var mx = NEG;
    var sum = 0.0;
    for (var j4 = 0u; j4 < tk4; j4++) {
        let ok = keys_ok4(b, j4);
        let s = select(neg, score4(r, j4) * sp.scale, ok);
        let mn = max(mx, max(max(s.x, s.y), max(s.z, s.w)));
        sum = sum * exp(mx - mn) + hsum(select(vec4<f32>(0.0), exp(s - mn), ok));
        mx = mn;
    }
    let has = sum > 0.0;
    let inv = select(0.0, 1.0 / sum, has);
    for (var j4 = 0u; j4 < tk4; j4++) {
        let e = select(vec4<f32>(0.0), exp(score4(r, j4) * sp.scale - mx), keys_ok4(b, j4));
        sc_rw[r * tk4 + j4] = e * inv;
    }
    sc_lse[sp.row0 + r] = select(sp.lse_empty, mx + log(sum), has);
}

@compute @workgroup_size(64)
fn scores_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = score_row(wg, lid, nwg);
    if (r >= sp.rows) {
        return;
    }
    let b = (sp.row0 + r) / sp.rows_per_batch;
    let st = sc_stats[sp.row0 + r];
    let tk4 = sp.tk / 4u;
    for (var j4 = 0u; j4 < tk4; j4++) {
        // select, not multiply: exp may be inf for a fully masked row (LSE = -inf)
        let pr = select(vec4<f32>(0.0), exp(score4(r, j4) * sp.scale - st.x), keys_ok4(b, j4));
        let ds = sp.scale * pr * (dp4(r, j4) - st.y);
        sc_rw[r * tk4 + j4] = pr;
        dp_rw[r * tk4 + j4] = ds;
    }
}

@compute @workgroup_size(64)
fn scores_backward_saved(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = score_row(wg, lid, nwg);
    if (r >= sp.rows) {
        return;
    }
    let st = sc_stats[sp.row0 + r];
    let tk4 = sp.tk / 4u;
    for (var j4 = 0u; j4 < tk4; j4++) {
        dp_rw[r * tk4 + j4] = sp.scale * score4(r, j4) * (dp4(r, j4) - st.y);
    }
}
