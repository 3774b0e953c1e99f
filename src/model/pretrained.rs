//! Pretrained backbones: a safetensors file with timm names (`vit_small_patch14_reg4_dinov2`
//! as timm saves it) or one of our own checkpoints, checked against the names and shapes the
//! model expects, with `pos_embed` resized to the training grid as timm resizes it.
//!
//! Works on names, shapes and host f32 data only, so the model decides where tensors go.
//! timm's reg4 DINOv2 is `no_embed_class=True`: `pos_embed` is (1, 37*37, D), patches only.
//! Files of `no_embed_class=False` models (plain DINOv2: (1, 1 + 37*37, D)) carry class
//! positions first; those are folded into `cls_token` (and `reg_token`) as timm's forward
//! would add them, since our encoder adds `pos_embed` to patches only.
use crate::checkpoint::{self, Checkpoint};
use crate::error::{Error, Result};
use crate::rng::Rng;
use crate::tensor::DType;
use safetensors::tensor::{Dtype, TensorView};
use std::collections::{HashMap, HashSet};
use std::path::Path;

/// How `pos_embed` is resampled to another grid (PyTorch `F.interpolate`, `align_corners=False`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Interpolation {
    /// `mode='bicubic', antialias=False`: Keys cubic with A = -0.75 on 4 taps, source
    /// indices clamped at the border.
    Bicubic,
    /// `mode='bicubic', antialias=True`, the default of timm's `resample_abs_pos_embed` and
    /// `checkpoint_filter_fn` (the path `timm.create_model(pretrained=True, img_size=...)`
    /// takes): PIL's cubic with a = -0.5, support widened by the scale when shrinking, taps
    /// outside the grid dropped and the remaining weights renormalised.
    BicubicAntialias,
}

/// One output index's source taps: (source index, weight).
type Taps = Vec<(usize, f64)>;

/// The cubic convolution kernel of PyTorch's `cubic_convolution1/2` (and PIL's filter).
fn cubic(x: f64, a: f64) -> f64 {
    let x = x.abs();
    if x <= 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a
    } else {
        0.0
    }
}

/// `upsample_bicubic2d` without antialias along one axis, in f64. (PyTorch's float32 path
/// rounds to ~2e-6 on 37 -> 82; its float64 path agrees with this to 1e-14.)
fn taps_bicubic(n_in: usize, n_out: usize) -> Vec<Taps> {
    let scale = n_in as f64 / n_out as f64;
    let last = n_in as i64 - 1;
    (0..n_out)
        .map(|i| {
            // area_pixel_compute_source_index (cubic keeps negative indices), then
            // guard_index_and_lambda
            let real = scale * (i as f64 + 0.5) - 0.5;
            let idx = (real.floor() as i64).min(last);
            let t = (real - idx as f64).clamp(0.0, 1.0);
            (0..4i64)
                .map(|k| {
                    let src = (idx - 1 + k).clamp(0, last) as usize;
                    (src, cubic(k as f64 - 1.0 - t, -0.75))
                })
                .collect()
        })
        .collect()
}

/// `_upsample_bicubic2d_aa` along one axis (PyTorch's `_compute_indices_min_size_weights_aa`).
fn taps_antialias(n_in: usize, n_out: usize) -> Vec<Taps> {
    let scale = n_in as f64 / n_out as f64;
    let (support, inv) = if scale >= 1.0 {
        (2.0 * scale, 1.0 / scale)
    } else {
        (2.0, 1.0)
    };
    let max_taps = support.ceil() as i64 * 2 + 1;
    (0..n_out)
        .map(|i| {
            let center = scale * (i as f64 + 0.5);
            // `as` truncates toward zero, like the C++ static_cast
            let lo = ((center - support + 0.5) as i64).max(0);
            let hi = ((center + support + 0.5) as i64).min(n_in as i64);
            let size = (hi - lo).clamp(0, max_taps);
            let mut taps: Taps = (lo..lo + size)
                .map(|j| (j as usize, cubic((j as f64 - center + 0.5) * inv, -0.5)))
                .collect();
            let total: f64 = taps.iter().map(|t| t.1).sum();
            if total != 0.0 {
                taps.iter_mut().for_each(|t| t.1 /= total);
            }
            taps
        })
        .collect()
}

/// Resize a (1, Hf*Wf, D) patch positional embedding (row-major grid) to (1, Ht*Wt, D) as
/// `F.interpolate(size=to, mode='bicubic', align_corners=False, antialias=False)` does on its
/// (1, D, Hf, Wf) view. Identity when `from == to`.
pub fn resize_pos_embed(
    data: &[f32],
    from: (usize, usize),
    to: (usize, usize),
    dim: usize,
) -> Result<Vec<f32>> {
    resize_pos_embed_with(data, from, to, dim, Interpolation::Bicubic)
}

/// [`resize_pos_embed`] with a chosen interpolation. Computed in f64, rounded once to f32.
pub fn resize_pos_embed_with(
    data: &[f32],
    from: (usize, usize),
    to: (usize, usize),
    dim: usize,
    mode: Interpolation,
) -> Result<Vec<f32>> {
    let (hf, wf) = from;
    let (ht, wt) = to;
    if hf * wf * dim != data.len() || hf * wf * ht * wt * dim == 0 {
        return crate::error::shape_err(
            "resize_pos_embed",
            format!(
                "{} values for grid {hf}x{wf} of dim {dim} resized to {ht}x{wt} \
                 (grids and dim must be non-empty and data Hf*Wf*D long)",
                data.len()
            ),
        );
    }
    if from == to {
        return Ok(data.to_vec());
    }
    let taps = match mode {
        Interpolation::Bicubic => taps_bicubic,
        Interpolation::BicubicAntialias => taps_antialias,
    };
    let (ty, tx) = (taps(hf, ht), taps(wf, wt));
    // columns first into (Hf, Wt, D), then rows
    let mut across = vec![0f64; hf * wt * dim];
    for y in 0..hf {
        for (x, row_taps) in tx.iter().enumerate() {
            let out = &mut across[(y * wt + x) * dim..][..dim];
            for &(sx, w) in row_taps {
                let src = &data[(y * wf + sx) * dim..][..dim];
                out.iter_mut()
                    .zip(src)
                    .for_each(|(o, &s)| *o += w * s as f64);
            }
        }
    }
    let mut out = vec![0f64; ht * wt * dim];
    for (y, col_taps) in ty.iter().enumerate() {
        for &(sy, w) in col_taps {
            let src = &across[sy * wt * dim..][..wt * dim];
            let dst = &mut out[y * wt * dim..][..wt * dim];
            dst.iter_mut().zip(src).for_each(|(o, &s)| *o += w * s);
        }
    }
    Ok(out.into_iter().map(|v| v as f32).collect())
}

/// A tensor the model expects from a checkpoint.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Expected {
    pub name: String,
    pub shape: Vec<usize>,
}

impl Expected {
    pub fn new(name: impl Into<String>, shape: &[usize]) -> Expected {
        Expected {
            name: name.into(),
            shape: shape.to_vec(),
        }
    }
}

/// Tensors of timm's DINOv2 files that the NTR model does not use: a classifier head, pooling
/// norms, and DINOv2's own iBOT `mask_token` (NTR's `mask_token` is a fresh parameter).
pub const TIMM_UNUSED: &[&str] = &["head.*", "fc_norm.*", "norm_pre.*", "mask_token"];

const BLOCK_TENSORS: &[&str] = &[
    "norm1.weight",
    "norm1.bias",
    "attn.qkv.weight",
    "attn.qkv.bias",
    "attn.proj.weight",
    "attn.proj.bias",
    "ls1.gamma",
    "norm2.weight",
    "norm2.bias",
    "mlp.fc1.weight",
    "mlp.fc1.bias",
    "mlp.fc2.weight",
    "mlp.fc2.bias",
    "ls2.gamma",
];

/// Whether `name` is a tensor of the timm ViT backbone itself (not LoRA, scene tokens, the
/// planner or the reconstruction branch).
pub fn is_backbone(name: &str) -> bool {
    const TOP: &[&str] = &[
        "cls_token",
        "reg_token",
        "pos_embed",
        "patch_embed.proj.weight",
        "patch_embed.proj.bias",
        "norm.weight",
        "norm.bias",
    ];
    if TOP.contains(&name) {
        return true;
    }
    let Some(rest) = name.strip_prefix("blocks.") else {
        return false;
    };
    match rest.split_once('.') {
        Some((i, t)) => i.parse::<usize>().is_ok() && BLOCK_TENSORS.contains(&t),
        None => false,
    }
}

/// The backbone tensors of a timm ViT (pre-norm, LayerScale, MLP 4D, `no_embed_class`) with
/// `registers` register tokens and patch positions for `grid` (rows, columns).
pub fn timm_vit_expected(
    dim: usize,
    depth: usize,
    patch: usize,
    grid: (usize, usize),
    registers: usize,
) -> Vec<Expected> {
    let mut e = vec![Expected::new("cls_token", &[1, 1, dim])];
    if registers > 0 {
        e.push(Expected::new("reg_token", &[1, registers, dim]));
    }
    e.push(Expected::new("pos_embed", &[1, grid.0 * grid.1, dim]));
    e.push(Expected::new(
        "patch_embed.proj.weight",
        &[dim, 3, patch, patch],
    ));
    e.push(Expected::new("patch_embed.proj.bias", &[dim]));
    for i in 0..depth {
        for t in BLOCK_TENSORS {
            let shape = match *t {
                "attn.qkv.weight" => vec![3 * dim, dim],
                "attn.qkv.bias" => vec![3 * dim],
                "attn.proj.weight" => vec![dim, dim],
                "mlp.fc1.weight" => vec![4 * dim, dim],
                "mlp.fc1.bias" => vec![4 * dim],
                "mlp.fc2.weight" => vec![dim, 4 * dim],
                _ => vec![dim],
            };
            e.push(Expected::new(format!("blocks.{i}.{t}"), &shape));
        }
    }
    e.push(Expected::new("norm.weight", &[dim]));
    e.push(Expected::new("norm.bias", &[dim]));
    e
}

/// What a load accepts.
#[derive(Clone, Debug)]
pub struct LoadOptions {
    /// Expected tensors outside the backbone ([`is_backbone`]) may be absent from the file:
    /// the model keeps its own initialisation for them.
    pub allow_missing_non_backbone: bool,
    /// File tensors to skip: exact names, or `prefix.*`.
    pub ignore: Vec<String>,
    /// A `pos_embed` of another grid is resized (otherwise it is a shape mismatch).
    pub resize_pos_embed: bool,
    pub interpolation: Interpolation,
    /// The file's patch grid (rows, columns); otherwise the file's metadata
    /// [`POS_EMBED_GRID_KEY`], else the training grid when the counts agree, else square.
    pub source_grid: Option<(usize, usize)>,
}

impl LoadOptions {
    /// A timm backbone file: the rest of the model may be absent, known-unused timm tensors
    /// are skipped, `pos_embed` is resized as timm does (bicubic, antialias).
    pub fn timm() -> LoadOptions {
        LoadOptions {
            allow_missing_non_backbone: true,
            ignore: TIMM_UNUSED.iter().map(|s| s.to_string()).collect(),
            resize_pos_embed: true,
            interpolation: Interpolation::BicubicAntialias,
            source_grid: None,
        }
    }

    /// One of our own checkpoints: every expected tensor present, nothing else, same grid.
    pub fn own_checkpoint() -> LoadOptions {
        LoadOptions {
            allow_missing_non_backbone: false,
            ignore: Vec::new(),
            resize_pos_embed: false,
            interpolation: Interpolation::BicubicAntialias,
            source_grid: None,
        }
    }

    fn ignores(&self, name: &str) -> bool {
        self.ignore.iter().any(|p| match p.strip_suffix('*') {
            Some(prefix) => name.starts_with(prefix),
            None => name == p,
        })
    }
}

/// A named host tensor: name, row-major f32 data, shape (what a load returns and a test
/// file is written from).
pub type Loaded = (String, Vec<f32>, Vec<usize>);

/// How the file's `pos_embed` maps to the training grid.
struct PosPlan {
    /// leading class/register positions to fold into `cls_token` / `reg_token`
    prefix: usize,
    from: (usize, usize),
}

fn plan_pos_embed(
    ckpt: &Checkpoint,
    file: &[usize],
    want: &[usize],
    grid: (usize, usize),
    opts: &LoadOptions,
) -> std::result::Result<PosPlan, String> {
    let dim = *want.last().unwrap_or(&0);
    if want != [1, grid.0 * grid.1, dim] {
        return Err(format!(
            "`pos_embed`: the model expects {want:?}, which is not (1, {}x{}, D) for its grid",
            grid.0, grid.1
        ));
    }
    let bad = || format!("`pos_embed`: expected (1, positions, {dim}), file has {file:?}");
    if file.len() != 3 || file[0] != 1 || file[2] != dim {
        return Err(bad());
    }
    let n = file[1];
    // class positions are allowed only for tokens the file has: cls, then its registers
    let has_cls = ckpt.shape("cls_token").is_some();
    let regs = ckpt
        .shape("reg_token")
        .map_or(0, |s| s.get(1).copied().unwrap_or(0));
    let prefixes: Vec<usize> = if has_cls {
        vec![0, 1, 1 + regs]
    } else {
        vec![0]
    };
    let given = match opts.source_grid {
        Some(g) => Some(g),
        None => metadata_grid(ckpt)?,
    };
    let (prefix, from) = if let Some((h, w)) = given {
        match prefixes.iter().find(|&&p| p + h * w == n) {
            Some(&p) => (p, (h, w)),
            None => {
                return Err(format!(
                    "`pos_embed`: file has {n} positions, not source grid {h}x{w} \
                     plus 0 or the file's class/register tokens ({prefixes:?})"
                ))
            }
        }
    } else if n == grid.0 * grid.1 {
        (0, grid)
    } else {
        let square = prefixes.iter().find_map(|&p| {
            let s = ((n.saturating_sub(p)) as f64).sqrt().round() as usize;
            (s > 0 && p + s * s == n).then_some((p, (s, s)))
        });
        square.ok_or_else(|| {
            format!(
                "`pos_embed`: file has {n} positions, neither the training grid {}x{} nor a \
                 square grid after {prefixes:?} class/register positions; set source_grid",
                grid.0, grid.1
            )
        })?
    };
    if from != grid && !opts.resize_pos_embed {
        return Err(format!(
            "`pos_embed`: file grid {}x{}, model grid {}x{}, and resizing is off",
            from.0, from.1, grid.0, grid.1
        ));
    }
    Ok(PosPlan { prefix, from })
}

/// Metadata key of our checkpoints giving the `pos_embed` grid as `ROWSxCOLUMNS`: without it
/// a file whose position count equals the training grid's is taken to be of that grid.
pub const POS_EMBED_GRID_KEY: &str = "pos_embed_grid";

fn metadata_grid(ckpt: &Checkpoint) -> std::result::Result<Option<(usize, usize)>, String> {
    let Some(v) = ckpt.metadata.get(POS_EMBED_GRID_KEY) else {
        return Ok(None);
    };
    let parsed = v
        .split_once('x')
        .and_then(|(h, w)| Some((h.trim().parse().ok()?, w.trim().parse().ok()?)));
    match parsed {
        Some((h, w)) if h > 0 && w > 0 => Ok(Some((h, w))),
        _ => Err(format!(
            "metadata `{POS_EMBED_GRID_KEY}` is `{v}`, expected ROWSxCOLUMNS such as 37x37"
        )),
    }
}

/// Check `ckpt` against `expected` and return the expected tensors it holds, in `expected`
/// order, with `pos_embed` resized to `grid` (rows, columns). Every missing, unexpected,
/// mis-typed and mis-shaped tensor is listed in one error.
pub fn load_tensors(
    ckpt: &Checkpoint,
    expected: &[Expected],
    grid: (usize, usize),
    opts: &LoadOptions,
) -> Result<Vec<Loaded>> {
    let in_file = |name: &str| ckpt.shape(name).is_some() && !opts.ignores(name);
    let (mut missing, mut wrong) = (Vec::new(), Vec::new());
    let mut pos_plan = None;
    for e in expected {
        let Some(shape) = ckpt.shape(&e.name).filter(|_| in_file(&e.name)) else {
            if is_backbone(&e.name) || !opts.allow_missing_non_backbone {
                missing.push(format!("`{}` {:?}", e.name, e.shape));
            }
            continue;
        };
        if let Some(dtype) = ckpt.dtype(&e.name).filter(|d| *d != DType::F32) {
            wrong.push(format!("`{}`: file dtype {dtype:?}, expected F32", e.name));
        } else if e.name == "pos_embed" {
            match plan_pos_embed(ckpt, shape, &e.shape, grid, opts) {
                Ok(p) => pos_plan = Some(p),
                Err(m) => wrong.push(m),
            }
        } else if shape != e.shape.as_slice() {
            wrong.push(format!(
                "`{}`: expected {:?}, file has {shape:?}",
                e.name, e.shape
            ));
        }
    }
    let wanted: HashSet<&str> = expected.iter().map(|e| e.name.as_str()).collect();
    let unexpected: Vec<String> = ckpt
        .names()
        .into_iter()
        .filter(|n| in_file(n) && !wanted.contains(n))
        .map(|n| format!("`{n}` {:?}", ckpt.shape(n).unwrap_or(&[])))
        .collect();
    if !(missing.is_empty() && unexpected.is_empty() && wrong.is_empty()) {
        let mut msg = format!("backbone {}:", ckpt.path.display());
        for (what, list) in [
            ("missing", &missing),
            ("unexpected", &unexpected),
            ("mis-shaped", &wrong),
        ] {
            if !list.is_empty() {
                msg += &format!("\n  {what} ({}): {}", list.len(), list.join(", "));
            }
        }
        return Err(Error::Checkpoint(msg));
    }
    let mut out: Vec<Loaded> = Vec::new();
    for e in expected.iter().filter(|e| in_file(&e.name)) {
        out.push((e.name.clone(), ckpt.f32_data(&e.name)?, e.shape.clone()));
    }
    if let Some(plan) = pos_plan {
        fold_and_resize(&mut out, &plan, grid, opts.interpolation)?;
    }
    Ok(out)
}

/// Move `pos_embed`'s class/register positions into those tokens, resize the patch positions.
fn fold_and_resize(
    out: &mut [Loaded],
    plan: &PosPlan,
    grid: (usize, usize),
    mode: Interpolation,
) -> Result<()> {
    let find = |out: &[Loaded], n: &str| out.iter().position(|t| t.0 == n);
    let p = find(out, "pos_embed").expect("pos_embed was planned");
    let dim = out[p].2[2];
    let pos = std::mem::take(&mut out[p].1);
    let (head, patches) = pos.split_at(plan.prefix * dim);
    for (token, rows) in [("cls_token", 0..1), ("reg_token", 1..plan.prefix)] {
        if rows.is_empty() || head.is_empty() {
            continue;
        }
        let t = find(out, token).ok_or_else(|| {
            Error::Checkpoint(format!(
                "pos_embed has a position for `{token}`, which the model does not load"
            ))
        })?;
        let add = &head[rows.start * dim..rows.end * dim];
        out[t].1.iter_mut().zip(add).for_each(|(v, a)| *v += a);
    }
    out[p].1 = resize_pos_embed_with(patches, plan.from, grid, dim, mode)?;
    Ok(())
}

/// Read a backbone (timm names) or one of our checkpoints at `path` and return the expected
/// tensors it holds, checked and ready for the model's parameters (see [`load_tensors`]).
pub fn load_backbone(
    path: &Path,
    expected: &[Expected],
    grid: (usize, usize),
    opts: &LoadOptions,
) -> Result<Vec<Loaded>> {
    load_tensors(&Checkpoint::load(path)?, expected, grid, opts)
}

/// Write f32 tensors (name, data, shape) as a safetensors file, atomically.
pub fn write_f32_safetensors(
    path: &Path,
    tensors: &[Loaded],
    metadata: &HashMap<String, String>,
) -> Result<()> {
    let bad = |m: String| Error::Checkpoint(format!("safetensors {}: {m}", path.display()));
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, d, _)| d.iter().flat_map(|v| v.to_le_bytes()).collect())
        .collect();
    let views = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, _, shape), b)| {
            TensorView::new(Dtype::F32, shape.clone(), b)
                .map(|v| (name.as_str(), v))
                .map_err(|e| bad(format!("tensor `{name}` {shape:?}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let file =
        safetensors::serialize(views, Some(metadata.clone())).map_err(|e| bad(e.to_string()))?;
    checkpoint::write_atomic(path, &file)
}

/// Write a small timm-style ViT backbone (the tensors of [`timm_vit_expected`] for a patch
/// grid `grid`, values uniform in [-0.1, 0.1) from `seed`, one stream per name) for tests;
/// returns what it wrote.
#[allow(clippy::too_many_arguments)]
pub fn write_timm_backbone(
    path: &Path,
    dim: usize,
    depth: usize,
    heads: usize,
    patch: usize,
    grid: (usize, usize),
    registers: usize,
    seed: u64,
) -> Result<Vec<Loaded>> {
    if heads == 0 || !dim.is_multiple_of(heads) {
        return Err(Error::Misuse(format!(
            "write_timm_backbone: heads {heads} do not divide dim {dim}"
        )));
    }
    let rng = Rng::new(seed);
    let tensors: Vec<_> = timm_vit_expected(dim, depth, patch, grid, registers)
        .into_iter()
        .map(|e| {
            let mut r = rng.fork(&e.name);
            let n = e.shape.iter().product();
            let data = (0..n).map(|_| r.range(-0.1, 0.1)).collect();
            (e.name, data, e.shape)
        })
        .collect();
    // one metadata entry, as timm writes: several would be serialised in HashMap order, and
    // the same seed would not give the same bytes
    let meta = HashMap::from([("format".to_string(), "pt".to_string())]);
    write_f32_safetensors(path, &tensors, &meta)?;
    Ok(tensors)
}
