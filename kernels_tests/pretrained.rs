//! Pretrained backbone loading: the bicubic pos_embed resize against hand-worked cases and an
//! independent numpy reimplementation (and PyTorch itself when installed), then key checking
//! and loading on small timm-style files written here (no download).
mod common;

use ntr::model::pretrained::{
    is_backbone, load_backbone, resize_pos_embed, resize_pos_embed_with, timm_vit_expected,
    write_f32_safetensors, write_timm_backbone, Expected, Interpolation, LoadOptions, Loaded,
    POS_EMBED_GRID_KEY,
};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

const MODES: [Interpolation; 2] = [Interpolation::Bicubic, Interpolation::BicubicAntialias];

fn scratch_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ntr-pretrained-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// A grid of `dim`-vectors (row-major) from f(row, column, channel).
fn grid(h: usize, w: usize, dim: usize, f: impl Fn(usize, usize, usize) -> f64) -> Vec<f32> {
    let mut v = Vec::with_capacity(h * w * dim);
    for y in 0..h {
        for x in 0..w {
            for d in 0..dim {
                v.push(f(y, x, d) as f32);
            }
        }
    }
    v
}

#[test]
fn constant_grid_stays_constant() {
    for mode in MODES {
        for (from, to) in [
            ((5, 5), (3, 8)),
            ((2, 3), (7, 4)),
            ((9, 9), (2, 2)),
            ((1, 1), (3, 2)),
        ] {
            let data = grid(
                from.0,
                from.1,
                2,
                |_, _, d| if d == 0 { 0.75 } else { -2.5 },
            );
            let out = resize_pos_embed_with(&data, from, to, 2, mode).unwrap();
            let want = grid(to.0, to.1, 2, |_, _, d| if d == 0 { 0.75 } else { -2.5 });
            common::assert_close(
                &format!("{mode:?} {from:?} -> {to:?}"),
                &f64s(&out),
                &f64s(&want),
                1e-6,
                0.0,
            );
        }
    }
}

#[test]
fn same_grid_is_the_identity() {
    let data = grid(4, 6, 3, |y, x, d| (y * 31 + x * 7 + d) as f64 * 0.01 - 0.3);
    for mode in MODES {
        assert_eq!(
            resize_pos_embed_with(&data, (4, 6), (4, 6), 3, mode).unwrap(),
            data
        );
    }
}

/// A ramp in the source index, so the resized value at output i should be its source
/// coordinate s = (i + 0.5) * in / out - 0.5 wherever all taps lie inside the grid.
fn ramp_error(
    mode: Interpolation,
    n_in: usize,
    n_out: usize,
    interior: std::ops::Range<usize>,
) -> f64 {
    let data = grid(1, n_in, 1, |_, x, _| x as f64);
    let out = resize_pos_embed_with(&data, (1, n_in), (1, n_out), 1, mode).unwrap();
    interior
        .map(|i| {
            let s = (i as f64 + 0.5) * n_in as f64 / n_out as f64 - 0.5;
            (out[i] as f64 - s).abs()
        })
        .fold(0.0, f64::max)
}

#[test]
fn linear_ramp_stays_linear_in_the_interior() {
    // antialias=True is PIL's cubic, a = -0.5 (Keys): exact on ramps away from the border
    assert!(ramp_error(Interpolation::BicubicAntialias, 5, 12, 4..8) < 1e-6);
    assert!(ramp_error(Interpolation::BicubicAntialias, 12, 5, 2..3) < 1e-6);
    // antialias=False uses A = -0.75, exact on ramps only where the source coordinate is a
    // sample or a midpoint (here: shrinking by 2), and off elsewhere, which pins A
    assert!(ramp_error(Interpolation::Bicubic, 12, 6, 1..5) < 1e-6);
    let off = ramp_error(Interpolation::Bicubic, 5, 12, 4..8);
    assert!(
        off > 1e-2,
        "A = -0.75 should not reproduce a ramp at t = 3/8: {off}"
    );
}

/// out = M X M^T per channel for a 2x2 grid and a 3x1 interpolation matrix M.
fn two_by_two(m: [[f64; 2]; 3], x: [[f64; 2]; 2]) -> Vec<f64> {
    let mut out = Vec::new();
    for mi in &m {
        for mj in &m {
            out.push(
                (0..2)
                    .flat_map(|a| (0..2).map(move |b| mi[a] * x[a][b] * mj[b]))
                    .sum(),
            );
        }
    }
    out
}

#[test]
fn two_by_two_to_three_by_three_by_hand() {
    // scale 2/3: output 0 reads source coordinate -1/6 (t = 5/6, taps -2..1 clamped to 0, 0,
    // 0, 1); with A = -0.75 the weights are -5/288, 139/864, 815/864, -25/288, so source 0
    // gets 939/864 and source 1 gets -75/864. Output 1 is the midpoint (-3/32 + 19/32 each).
    let plain = [
        [939.0 / 864.0, -75.0 / 864.0],
        [0.5, 0.5],
        [-75.0 / 864.0, 939.0 / 864.0],
    ];
    // antialias: a = -0.5, taps outside the grid dropped: output 0 centre 1/3 sees source 0 at
    // distance 1/6 (weight 202.5/216) and source 1 at 7/6 (-12.5/216), renormalised by 190/216
    let aa = [
        [81.0 / 76.0, -5.0 / 76.0],
        [0.5, 0.5],
        [-5.0 / 76.0, 81.0 / 76.0],
    ];
    let x0 = [[1.0, 2.0], [3.0, 4.0]];
    let x1 = [[-1.0, 0.0], [5.0, 2.0]];
    let data: Vec<f32> = [1.0, -1.0, 2.0, 0.0, 3.0, 5.0, 4.0, 2.0].to_vec();
    for (mode, m) in [
        (Interpolation::Bicubic, plain),
        (Interpolation::BicubicAntialias, aa),
    ] {
        let out = f64s(&resize_pos_embed_with(&data, (2, 2), (3, 3), 2, mode).unwrap());
        let (c0, c1) = (two_by_two(m, x0), two_by_two(m, x1));
        let got0: Vec<f64> = out.iter().step_by(2).copied().collect();
        let got1: Vec<f64> = out.iter().skip(1).step_by(2).copied().collect();
        common::assert_close(&format!("{mode:?} channel 0"), &got0, &c0, 1e-6, 0.0);
        common::assert_close(&format!("{mode:?} channel 1"), &got1, &c1, 1e-6, 0.0);
    }
    // the default entry point is antialias=False, as the brief's F.interpolate call
    let out = resize_pos_embed(&data, (2, 2), (3, 3), 2).unwrap();
    assert!((out[0] as f64 - two_by_two(plain, x0)[0]).abs() < 1e-6);
}

#[test]
fn bad_resize_input_is_an_error_naming_the_shapes() {
    let msg = resize_pos_embed(&[0.0; 10], (2, 3), (4, 4), 2)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("10 values") && msg.contains("2x3") && msg.contains("dim 2"),
        "{msg}"
    );
    assert!(resize_pos_embed(&[], (0, 3), (4, 4), 2).is_err());
    assert!(resize_pos_embed(&[0.0; 6], (1, 3), (0, 4), 2).is_err());
}

/// (file grid, training grid, dim)
type Case = ((usize, usize), (usize, usize), usize);

const CASES: [Case; 4] = [
    ((7, 7), (4, 9), 3),
    ((4, 4), (9, 6), 2),
    ((37, 37), (48, 82), 2),
    ((6, 5), (2, 3), 4),
];

/// Compare our resize with `bicubic_ref.py` on `backend` within `tol` (absolute); returns the
/// largest difference, or None when python3 lacks `modules`.
fn compare_with_python(backend: &str, modules: &str, require: &str, tol: f64) -> Option<f64> {
    let dir = scratch_dir(backend);
    let mut rng = common::Rng::new(7);
    let mut worst = 0.0f64;
    for mode in MODES {
        for (from, to, dim) in CASES {
            let data = common::to_f32(&rng.vec(from.0 * from.1 * dim, 1.0));
            let (src, dst) = (dir.join("in.bin"), dir.join("out.bin"));
            let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
            std::fs::write(&src, bytes).unwrap();
            let args: Vec<String> = [from.0, from.1, to.0, to.1, dim]
                .iter()
                .map(|v| v.to_string())
                .collect();
            let name = if mode == Interpolation::Bicubic {
                "bicubic"
            } else {
                "antialias"
            };
            let mut paths: Vec<&Path> = vec![src.as_path(), dst.as_path()];
            paths.extend(args.iter().map(Path::new));
            paths.extend([Path::new(name), Path::new(backend)]);
            common::run_python(modules, require, "bicubic_ref.py", &paths)?;
            let want: Vec<f64> = std::fs::read(&dst)
                .unwrap()
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect();
            let got = f64s(&resize_pos_embed_with(&data, from, to, dim, mode).unwrap());
            let what = format!("{backend} {mode:?} {from:?} -> {to:?} dim {dim}");
            common::assert_close(&what, &got, &want, tol, 0.0);
            let diff = got
                .iter()
                .zip(&want)
                .map(|(g, w)| (g - w).abs())
                .fold(0.0, f64::max);
            eprintln!("{what}: max |ntr - {backend}| = {diff:.3e}");
            worst = worst.max(diff);
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
    Some(worst)
}

#[test]
fn resize_matches_an_independent_numpy_reference() {
    // f64 reference, our f64 result rounded once to f32: half an f32 ulp of values below 2
    let worst = compare_with_python("numpy", "numpy", "NTR_REQUIRE_PY_NUMPY", 1.2e-7);
    if let Some(worst) = worst {
        eprintln!("numpy reference: max difference {worst:.3e}");
    }
}

/// PyTorch's own F.interpolate, when torch is installed (CI does not install it): exact to f32
/// rounding against its float64 path; its float32 path (what timm runs) carries ~2e-6 of its
/// own rounding on the 37x37 grid.
#[test]
fn resize_matches_torch_when_installed() {
    for (backend, tol) in [("torch64", 1.2e-7), ("torch32", 1e-5)] {
        let worst = compare_with_python(backend, "torch, numpy", "NTR_REQUIRE_PY_TORCH", tol);
        if let Some(worst) = worst {
            eprintln!("{backend} F.interpolate: max difference {worst:.3e}");
        }
    }
}

// ---- key checking and loading ----

const DIM: usize = 8;
const DEPTH: usize = 2;
const PATCH: usize = 2;
const REGS: usize = 4;
/// The file's grid (DINOv2: 37x37) and the training grid (rows, columns).
const FILE_GRID: (usize, usize) = (5, 5);
const TRAIN_GRID: (usize, usize) = (3, 4);

type Written = Vec<Loaded>;

/// The model's expected list: the backbone at the training grid plus tensors of our own.
fn model_expected() -> Vec<Expected> {
    let mut e = timm_vit_expected(DIM, DEPTH, PATCH, TRAIN_GRID, REGS);
    e.push(Expected::new("blocks.0.attn.qkv.q.lora_a", &[4, DIM]));
    e.push(Expected::new("scene_embeds", &[2, 3, DIM]));
    e.push(Expected::new("mask_token", &[1, 1, DIM]));
    e
}

fn timm_file(dir: &Path, name: &str) -> (PathBuf, Written) {
    let path = dir.join(name);
    let written = write_timm_backbone(&path, DIM, DEPTH, 2, PATCH, FILE_GRID, REGS, 5).unwrap();
    (path, written)
}

fn tensor<'a>(list: &'a Written, name: &str) -> &'a [f32] {
    &list.iter().find(|t| t.0 == name).unwrap().1
}

fn rewrite(path: &Path, tensors: &Written) {
    write_f32_safetensors(path, tensors, &HashMap::new()).unwrap();
}

#[test]
fn timm_backbone_loads_with_pos_embed_resized() {
    let dir = scratch_dir("load");
    let (path, written) = timm_file(&dir, "vit.safetensors");
    let loaded = load_backbone(&path, &model_expected(), TRAIN_GRID, &LoadOptions::timm()).unwrap();
    // every backbone tensor, none of ours (the model keeps its initialisation for those)
    let names: Vec<&str> = loaded.iter().map(|t| t.0.as_str()).collect();
    let backbone: Vec<String> = timm_vit_expected(DIM, DEPTH, PATCH, TRAIN_GRID, REGS)
        .into_iter()
        .map(|e| e.name)
        .collect();
    assert_eq!(names, backbone);
    for (name, data, shape) in &loaded {
        assert!(is_backbone(name), "{name}");
        if name == "pos_embed" {
            assert_eq!(shape, &[1, 12, DIM]);
            let want = resize_pos_embed_with(
                tensor(&written, name),
                FILE_GRID,
                TRAIN_GRID,
                DIM,
                Interpolation::BicubicAntialias,
            )
            .unwrap();
            assert_eq!(data, &want);
            assert_ne!(data[..DIM], tensor(&written, name)[..DIM]);
        } else {
            assert_eq!(data.as_slice(), tensor(&written, name), "{name}");
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn one_error_lists_every_missing_unexpected_and_misshaped_tensor() {
    let dir = scratch_dir("errors");
    let (path, mut written) = timm_file(&dir, "bad.safetensors");
    written.retain(|t| t.0 != "blocks.1.norm2.bias");
    written.push(("extra.weight".into(), vec![0.0; 4], vec![2, 2]));
    let fc1 = written
        .iter_mut()
        .find(|t| t.0 == "blocks.0.mlp.fc1.weight")
        .unwrap();
    fc1.2 = vec![3 * DIM, DIM];
    fc1.1.truncate(3 * DIM * DIM);
    rewrite(&path, &written);
    let msg = load_backbone(&path, &model_expected(), TRAIN_GRID, &LoadOptions::timm())
        .unwrap_err()
        .to_string();
    for part in [
        "bad.safetensors",
        "missing (1): `blocks.1.norm2.bias` [8]",
        "unexpected (1): `extra.weight` [2, 2]",
        "mis-shaped (1): `blocks.0.mlp.fc1.weight`: expected [32, 8], file has [24, 8]",
    ] {
        assert!(msg.contains(part), "`{part}` not in: {msg}");
    }
    // without the allowance our own tensors are missing too
    let strict = LoadOptions {
        allow_missing_non_backbone: false,
        ..LoadOptions::timm()
    };
    let msg = load_backbone(&path, &model_expected(), TRAIN_GRID, &strict)
        .unwrap_err()
        .to_string();
    for name in [
        "blocks.1.norm2.bias",
        "blocks.0.attn.qkv.q.lora_a",
        "scene_embeds",
        "mask_token",
    ] {
        assert!(msg.contains(&format!("`{name}`")), "{name} not in: {msg}");
    }
    assert!(msg.contains("missing (4)"), "{msg}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn known_unused_timm_tensors_are_skipped() {
    let dir = scratch_dir("unused");
    let (path, mut written) = timm_file(&dir, "head.safetensors");
    written.push(("head.weight".into(), vec![0.5; 3 * DIM], vec![3, DIM]));
    written.push(("head.bias".into(), vec![0.5; 3], vec![3]));
    // DINOv2's own mask token, (1, D): not NTR's (1, 1, D) parameter of the same name
    written.push(("mask_token".into(), vec![0.25; DIM], vec![1, DIM]));
    rewrite(&path, &written);
    let loaded = load_backbone(&path, &model_expected(), TRAIN_GRID, &LoadOptions::timm()).unwrap();
    assert!(loaded.iter().all(|t| is_backbone(&t.0)));
    let own = LoadOptions {
        allow_missing_non_backbone: true,
        ..LoadOptions::own_checkpoint()
    };
    let msg = load_backbone(&path, &model_expected(), TRAIN_GRID, &own)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("unexpected (2): `head.bias` [3], `head.weight` [3, 8]"),
        "{msg}"
    );
    assert!(
        msg.contains("`mask_token`: expected [1, 1, 8], file has [1, 8]"),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn class_positions_in_pos_embed_fold_into_the_tokens() {
    let dir = scratch_dir("classpos");
    let (path, written) = timm_file(&dir, "cls.safetensors");
    let patches = tensor(&written, "pos_embed").to_vec();
    let want_pos = resize_pos_embed_with(
        &patches,
        FILE_GRID,
        TRAIN_GRID,
        DIM,
        Interpolation::BicubicAntialias,
    )
    .unwrap();
    let row = |k: usize| (0..DIM).map(move |d| 0.01 * (k * DIM + d) as f32);
    // no_embed_class=False files: 1 class position (plain DINOv2), or 1 + registers
    for prefix in [1, 1 + REGS] {
        let mut w = written.clone();
        let pos = w.iter_mut().find(|t| t.0 == "pos_embed").unwrap();
        let head: Vec<f32> = (0..prefix).flat_map(row).collect();
        pos.1 = [head, patches.clone()].concat();
        pos.2 = vec![1, prefix + 25, DIM];
        rewrite(&path, &w);
        let loaded =
            load_backbone(&path, &model_expected(), TRAIN_GRID, &LoadOptions::timm()).unwrap();
        let get = |n: &str| &loaded.iter().find(|t| t.0 == n).unwrap().1;
        assert_eq!(get("pos_embed"), &want_pos, "prefix {prefix}");
        let cls: Vec<f32> = tensor(&w, "cls_token")
            .iter()
            .zip(row(0))
            .map(|(a, b)| a + b)
            .collect();
        assert_eq!(get("cls_token"), &cls, "prefix {prefix}");
        let regs: Vec<f32> = if prefix == 1 {
            tensor(&w, "reg_token").to_vec()
        } else {
            let add: Vec<f32> = (1..prefix).flat_map(row).collect();
            tensor(&w, "reg_token")
                .iter()
                .zip(add)
                .map(|(a, b)| a + b)
                .collect()
        };
        assert_eq!(get("reg_token"), &regs, "prefix {prefix}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn own_checkpoint_round_trips_and_refuses_another_grid() {
    let dir = scratch_dir("own");
    let path = dir.join("own.safetensors");
    let mut rng = ntr::rng::Rng::new(3);
    let tensors: Written = model_expected()
        .into_iter()
        .map(|e| {
            let n = e.shape.iter().product();
            let data = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
            (e.name, data, e.shape)
        })
        .collect();
    let grid_meta = HashMap::from([(POS_EMBED_GRID_KEY.to_string(), "3x4".to_string())]);
    write_f32_safetensors(&path, &tensors, &grid_meta).unwrap();
    let opts = LoadOptions::own_checkpoint();
    let loaded = load_backbone(&path, &model_expected(), TRAIN_GRID, &opts).unwrap();
    assert_eq!(loaded, tensors);
    // a model of another grid with as many positions (2x6): the metadata tells them apart,
    // and resizing is off for our own checkpoints
    let mut other = timm_vit_expected(DIM, DEPTH, PATCH, (2, 6), REGS);
    other.extend(
        model_expected()
            .into_iter()
            .filter(|e| !is_backbone(&e.name)),
    );
    let msg = load_backbone(&path, &other, (2, 6), &opts)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("file grid 3x4, model grid 2x6, and resizing is off"),
        "{msg}"
    );
    let resize = LoadOptions {
        resize_pos_embed: true,
        ..opts
    };
    let loaded = load_backbone(&path, &other, (2, 6), &resize).unwrap();
    let pos = &loaded.iter().find(|t| t.0 == "pos_embed").unwrap();
    assert_eq!(pos.2, vec![1, 12, DIM]);
    let want = resize_pos_embed_with(
        tensor(&tensors, "pos_embed"),
        TRAIN_GRID,
        (2, 6),
        DIM,
        Interpolation::BicubicAntialias,
    )
    .unwrap();
    assert_eq!(pos.1, want);
    // without the metadata, 12 positions for a 4x4 model is no square: the grid must be given
    rewrite(&path, &tensors);
    let mut square = timm_vit_expected(DIM, DEPTH, PATCH, (4, 4), REGS);
    square.extend(
        model_expected()
            .into_iter()
            .filter(|e| !is_backbone(&e.name)),
    );
    let msg = load_backbone(&path, &square, (4, 4), &resize)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("12 positions") && msg.contains("source_grid"),
        "{msg}"
    );
    let given = LoadOptions {
        source_grid: Some(TRAIN_GRID),
        ..resize.clone()
    };
    assert!(load_backbone(&path, &square, (4, 4), &given).is_ok());
    let bad = HashMap::from([(POS_EMBED_GRID_KEY.to_string(), "3by4".to_string())]);
    write_f32_safetensors(&path, &tensors, &bad).unwrap();
    let msg = load_backbone(&path, &square, (4, 4), &resize)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("metadata `pos_embed_grid` is `3by4`"), "{msg}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn integer_tensor_where_f32_is_expected_is_named() {
    let dir = scratch_dir("dtype");
    let (path, written) = timm_file(&dir, "u32.safetensors");
    let bytes: Vec<Vec<u8>> = written
        .iter()
        .map(|t| t.1.iter().flat_map(|v| v.to_le_bytes()).collect())
        .collect();
    let views: Vec<_> = written
        .iter()
        .zip(&bytes)
        .map(|(t, b)| {
            let dtype = if t.0 == "norm.bias" {
                safetensors::Dtype::U32
            } else {
                safetensors::Dtype::F32
            };
            (
                t.0.as_str(),
                safetensors::tensor::TensorView::new(dtype, t.2.clone(), b).unwrap(),
            )
        })
        .collect();
    std::fs::write(&path, safetensors::serialize(views, None).unwrap()).unwrap();
    let msg = load_backbone(&path, &model_expected(), TRAIN_GRID, &LoadOptions::timm())
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("`norm.bias`: file dtype U32, expected F32"),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn test_backbones_are_deterministic_per_seed() {
    let dir = scratch_dir("seed");
    let a = write_timm_backbone(&dir.join("a"), DIM, 1, 2, PATCH, (2, 2), 0, 9).unwrap();
    let b = write_timm_backbone(&dir.join("b"), DIM, 1, 2, PATCH, (2, 2), 0, 9).unwrap();
    let c = write_timm_backbone(&dir.join("c"), DIM, 1, 2, PATCH, (2, 2), 0, 10).unwrap();
    assert_eq!(a, b);
    assert_ne!(a, c);
    assert_eq!(
        std::fs::read(dir.join("a")).unwrap(),
        std::fs::read(dir.join("b")).unwrap()
    );
    assert!(a.iter().all(|t| t.0 != "reg_token"));
    let msg = write_timm_backbone(&dir.join("d"), DIM, 1, 3, PATCH, (2, 2), 0, 9)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("heads 3 do not divide dim 8"), "{msg}");
    assert!(!is_backbone("blocks.0.attn.qkv.q.lora_a") && is_backbone("blocks.11.ls2.gamma"));
    assert!(!is_backbone("blocks.x.norm1.weight") && !is_backbone("scene_embeds"));
    std::fs::remove_dir_all(&dir).unwrap();
}
