// Patch embedding helpers: im2col / col2im for a Conv2d with kernel = stride = P and no
// padding (patches do not overlap, so both are permutations), and image normalisation.
// The matmul itself is kernels::matmul. Layouts: images [B, C, H, W]; cols
// [B * Hp * Wp, C * P * P] with rows in patch order (py, px) and columns in (c, ky, kx) order,
// the flattening of a PyTorch conv weight [D, C, P, P].

struct Params {
    n: u32, // B * C * H * W
    c: u32,
    h: u32,
    w: u32,
    p: u32,
}

@group(0) @binding(0) var<uniform> pr: Params;
//@input src 1
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

const WG: u32 = 256u;

fn index(wg: vec3<u32>, lid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return (wg.x + wg.y * nwg.x) * WG + lid.x;
}

// Position in cols of image element i = ((b * C + c) * H + y) * W + x.
fn col_index(i: u32) -> u32 {
    let x = i % pr.w;
    let y = (i / pr.w) % pr.h;
    let c = (i / (pr.w * pr.h)) % pr.c;
    let b = i / (pr.w * pr.h * pr.c);
    let hp = pr.h / pr.p;
    let wp = pr.w / pr.p;
    let row = (b * hp + y / pr.p) * wp + x / pr.p;
    let col = (c * pr.p + y % pr.p) * pr.p + x % pr.p;
    return row * (pr.c * pr.p * pr.p) + col;
}

// One invocation per image element in both directions: reads (im2col) or writes (col2im)
// stay contiguous along the image rows.
@compute @workgroup_size(WG)
fn im2col(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= pr.n) { return; }
    dst[col_index(i)] = src(i);
}

@compute @workgroup_size(WG)
fn col2im(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= pr.n) { return; }
    dst[i] = src(col_index(i));
}

// ---- normalise RGB HWC (u8 packed 4 per word, or f32 in [0, 1]) to f32 CHW ----
// out[b, c, y, x] = (in[b, y, x, c] / (255 if u8) - mean[c]) / std[c].
struct NormParams {
    n: u32, // B * 3 * H * W
    h: u32,
    w: u32,
    is_u8: u32,
    mean0: f32,
    mean1: f32,
    mean2: f32,
    std0: f32,
    std1: f32,
    std2: f32,
}
@group(0) @binding(0) var<uniform> np: NormParams;
@group(0) @binding(1) var<storage, read> raw: array<u32>;
@group(0) @binding(2) var<storage, read_write> norm_out: array<f32>;

@compute @workgroup_size(WG)
fn normalize_hwc(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(wg, lid, nwg);
    if (i >= np.n) { return; }
    let hw = np.h * np.w;
    let c = (i / hw) % 3u;
    let b = i / (3u * hw);
    var s = (b * hw + i % hw) * 3u + c;
    if (np.is_u8 == 2u) { s = i; } // f32 [B, 3, H, W]: already channel-major
    var v: f32;
    if (np.is_u8 == 1u) {
        v = f32((raw[s / 4u] >> (8u * (s % 4u))) & 255u) / 255.0;
    } else {
        v = bitcast<f32>(raw[s]);
    }
    var means = array<f32, 3>(np.mean0, np.mean1, np.mean2);
    var stds = array<f32, 3>(np.std0, np.std1, np.std2);
    norm_out[i] = (v - means[c]) / stds[c];
}

// ---- normalise f32 CHW images in [0, 1] straight into cols (normalize_chw, then im2col) ----
// cols[row, col] = (image[b, c, y, x] - mean[c]) / std[c], rows in patch order, columns in
// (c, ky, kx) order. One invocation per 4 consecutive cols elements: with P and W multiples
// of 4 they are 4 neighbouring pixels of one image row, read as one texel (one vec4 load).
struct ColsParams {
    n: u32, // B * C * H * W = cols elements
    c: u32,
    h: u32,
    w: u32,
    p: u32,
    mean0: f32,
    mean1: f32,
    mean2: f32,
    std0: f32,
    std1: f32,
    std2: f32,
}
@group(0) @binding(0) var<uniform> cp: ColsParams;

// Image element of cols element o.
fn image_of_col(o: u32) -> u32 {
    let cpp = cp.c * cp.p * cp.p;
    let row = o / cpp;
    let col = o % cpp;
    let kx = col % cp.p;
    let ky = (col / cp.p) % cp.p;
    let ch = col / (cp.p * cp.p);
    let wp = cp.w / cp.p;
    let hp = cp.h / cp.p;
    let px = row % wp;
    let py = (row / wp) % hp;
    let b = row / (wp * hp);
    return ((b * cp.c + ch) * cp.h + py * cp.p + ky) * cp.w + px * cp.p + kx;
}

fn channel_of_col(o: u32) -> u32 {
    return (o % (cp.c * cp.p * cp.p)) / (cp.p * cp.p);
}

@compute @workgroup_size(WG)
fn normalize_im2col(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = index(wg, lid, nwg);
    if (4u * q >= cp.n) { return; }
    for (var k = 0u; k < 4u; k++) {
        let o = 4u * q + k;
        if (o < cp.n) {
            let ch = channel_of_col(o);
            dst[o] = (src(image_of_col(o)) - mean_of(ch)) / std_of(ch);
        }
    }
}

// The same where a quad of cols is four neighbouring pixels of one channel (the host checks
// P % 4 == 0, W % 4 == 0 and n % 4 == 0), read as one texel. An entry point of its own, not a
// branch: llvmpipe would run the general path too, under a lane mask.
@compute @workgroup_size(WG)
fn normalize_im2col_quads(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = index(wg, lid, nwg);
    if (4u * q >= cp.n) { return; }
    let ch = channel_of_col(4u * q);
    let v = src4(image_of_col(4u * q) / 4u);
    let out = (v - vec4<f32>(mean_of(ch))) / vec4<f32>(std_of(ch));
    for (var k = 0u; k < 4u; k++) {
        dst[4u * q + k] = out[k];
    }
}

// The channel's mean and std without a private array (which llvmpipe keeps in memory).
fn mean_of(ch: u32) -> f32 {
    return select(select(cp.mean2, cp.mean1, ch == 1u), cp.mean0, ch == 0u);
}

fn std_of(ch: u32) -> f32 {
    return select(select(cp.std2, cp.std1, ch == 1u), cp.std0, ch == 0u);
}
