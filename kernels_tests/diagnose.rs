//! `ntr diagnose`: the last block's scene-token attention against a plain-Rust f64
//! computation of the same block (random weights, non-zero LoRA on q and v, padded keys
//! holding random values), the hook that hands out the last block's input, the token
//! statistics of a tiny checkpoint (in range, deterministic, the metric of the encoder's
//! scene tokens) and the command's JSON and pictures.
//!
//! Tolerance of the attention: atol 1e-5 + rtol 1e-4 per probability (q and k come from the
//! GPU's f32 LayerNorm and matmuls; the reference is f64 throughout).
mod common;
use ntr::autodiff::Graph;
use ntr::data::Sample;
use ntr::diagnose::{self, pictures::grid_size, scene_attention};
use ntr::metrics::tokens::per_view_stats;
use ntr::model::{Arm, Config, Model, ModelConfig};
use ntr::train::{optimizer::Optimizer, state};
use ntr::world::{self, gen, WorldConfig};
use std::path::{Path, PathBuf};

/// 2 cameras at 32x16 (a 2x4 patch grid), 4 scene tokens: 17 tokens, padded to 20.
fn tiny() -> ModelConfig {
    common::tiny_model(&["front", "left"], 6)
}

/// Every parameter of `model` random (LoRA B included, which starts at zero).
fn randomise(model: &Model, seed: u64) {
    let mut rng = common::Rng::new(seed);
    for p in model.params() {
        let n = p.value.numel();
        p.value.write(&common::to_f32(&rng.vec(n, 0.5))).unwrap();
    }
}

fn layernorm(x: &[f64], w: &[f64], b: &[f64], eps: f64) -> Vec<f64> {
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    x.iter()
        .enumerate()
        .map(|(i, v)| (v - mean) / (var + eps).sqrt() * w[i] + b[i])
        .collect()
}

/// The block's qkv row of one token: W h + b, plus B (A h) on each adapter's columns.
fn qkv_row(block: &ntr::nn::vit::Block, h: &[f64]) -> Vec<f64> {
    let w = common::download(&block.qkv.weight.value);
    let b = common::download(&block.qkv.bias.as_ref().unwrap().value);
    let d = h.len();
    let mut y: Vec<f64> = (0..3 * d)
        .map(|c| b[c] + (0..d).map(|e| w[c * d + e] * h[e]).sum::<f64>())
        .collect();
    for l in &block.qkv.lora {
        let (a, bb) = (common::download(&l.a.value), common::download(&l.b.value));
        let r = a.len() / d;
        let ah: Vec<f64> = (0..r)
            .map(|k| (0..d).map(|e| a[k * d + e] * h[e]).sum())
            .collect();
        for c in 0..bb.len() / r {
            y[l.col + c] += (0..r).map(|k| bb[c * r + k] * ah[k]).sum::<f64>();
        }
    }
    y
}

#[test]
fn attention_matches_an_f64_block() {
    ntr::device::gpu();
    let cfg = tiny();
    let model = Model::planner_only(&cfg, 1).unwrap();
    randomise(&model, 2);
    let enc = &model.encoder;
    let block = enc.blocks.last().unwrap();
    assert!(
        block.qkv.lora.len() == 2 && enc.padding() > 0,
        "LoRA and padding under test"
    );
    let (s, d, keys) = (3, enc.dim, enc.tokens() + enc.padding());
    // padding rows random too: only the key mask keeps them out
    let mut rng = common::Rng::new(3);
    let x = rng.vec(s * keys * d, 1.0);
    let att = scene_attention(enc, &common::upload(&x, &[s, keys, d]), 1..3).unwrap();
    assert_eq!((att.sequences, att.scene_tokens, att.keys), (2, 4, 20));

    let (nw, nb) = (
        common::download(&block.norm1.weight.value),
        common::download(&block.norm1.bias.value),
    );
    let (heads, dh) = (block.heads, d / block.heads);
    for (si, seq) in (1..3).enumerate() {
        let qkv: Vec<Vec<f64>> = (0..keys)
            .map(|j| {
                let row = &x[(seq * keys + j) * d..][..d];
                qkv_row(block, &layernorm(row, &nw, &nb, block.norm1.eps as f64))
            })
            .collect();
        for i in 0..enc.scene_tokens {
            let mut want = vec![0.0; keys];
            for h in 0..heads {
                let logit = |j: usize| {
                    (0..dh)
                        .map(|e| qkv[i][h * dh + e] * qkv[j][d + h * dh + e])
                        .sum::<f64>()
                        / (dh as f64).sqrt()
                };
                let real = enc.tokens();
                let m = (0..real).map(logit).fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = (0..real).map(|j| (logit(j) - m).exp()).sum();
                for (j, w) in want.iter_mut().enumerate().take(real) {
                    *w += (logit(j) - m).exp() / z / heads as f64;
                }
            }
            let got = att.row(si, i);
            let sum: f64 = got.iter().sum();
            assert!((sum - 1.0).abs() < 1e-9, "row {i} sums to {sum}");
            assert!(
                got[enc.tokens()..].iter().all(|&p| p == 0.0),
                "padding attended"
            );
            let (p0, np) = (att.first_patch, att.patches);
            assert_eq!((p0, np), (9, 8));
            let patches: Vec<f64> = att.patch_weights(si, i).iter().map(|&p| p as f64).collect();
            common::assert_close(
                &format!("seq {seq} token {i} -> patches"),
                &patches,
                &want[p0..p0 + np],
                1e-5,
                1e-4,
            );
            common::assert_close(&format!("seq {seq} token {i}"), got, &want, 1e-5, 1e-4);
        }
    }
    // sequences out of range name the shape
    let err = scene_attention(enc, &common::upload(&x, &[s, keys, d]), 2..4)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("scene attention") && err.contains("[3, 20, 16]"),
        "{err}"
    );
}

/// The traced forward's extra output is the last block's input: that block and the final
/// norm on it give the encoder's scene tokens.
#[test]
fn traced_forward_hands_out_the_last_block_input() {
    ntr::device::gpu();
    let model = Model::planner_only(&tiny(), 4).unwrap();
    randomise(&model, 5);
    let enc = &model.encoder;
    let mut rng = common::Rng::new(6);
    let images: Vec<f64> = rng
        .vec(2 * 2 * 3 * 16 * 32, 0.5)
        .iter()
        .map(|v| v + 0.5)
        .collect();
    let images = common::upload(&images, &[2, 2, 3, 16, 32]);
    let g = Graph::new();
    let (out, last) = enc.forward_traced(&g, &images, None).unwrap();
    assert_eq!(last.shape(), [4, 20, 16]);
    let mask = ntr::Tensor::from_u32(&enc.key_mask_row().repeat(4), &[4, 20]).unwrap();
    let y = enc
        .blocks
        .last()
        .unwrap()
        .forward_masked(&g, &last, None, Some(&mask))
        .unwrap();
    let y = enc.norm.forward(&g, &y).unwrap();
    let scene = g.slice_tokens(&y, 0, enc.scene_tokens).unwrap();
    common::assert_close(
        "scene tokens from the last block input",
        &common::download(&scene.value),
        &common::download(&out.scene.value),
        1e-6,
        0.0,
    );
    let plain = enc.forward(&Graph::new(), &images, None).unwrap();
    assert_eq!(plain.scene.value.to_vec(), out.scene.value.to_vec());
}

fn scene() -> Vec<Sample> {
    let wc = WorldConfig {
        cameras: 2,
        width: 64,
        height: 32,
        horizon: 6,
        dt: 0.5,
        samples_per_scene: 3,
        ..WorldConfig::default()
    };
    world::generate_scene(5, &wc).unwrap()
}

/// A data root with one 3-sample scene in `test/` and an empty `val/`, and a checkpoint in
/// `<dir>/run/checkpoints/` of a tiny model with random weights.
fn fixture(name: &str) -> (PathBuf, PathBuf) {
    let dir = std::env::temp_dir().join(format!("ntr_diagnose_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    for split in ["test", "val"] {
        std::fs::create_dir_all(dir.join("data").join(split)).unwrap();
    }
    gen::write_scene(&dir.join("data/test/scene-0.mcap"), &scene()).unwrap();
    let mut cfg = Config::load("small").unwrap();
    cfg.model = tiny();
    cfg.validate().unwrap();
    let model = Model::new(&cfg.model, Arm::EmaSemantic, 3).unwrap();
    randomise(&model, 8);
    let opt = Optimizer::new(&cfg.train, &model.trainable()).unwrap();
    let ck = state::save(&dir.join("run/checkpoints"), 0, &cfg, &model, &opt, 1, &[]).unwrap();
    (dir, ck)
}

fn data(dir: &Path) -> PathBuf {
    dir.join("data")
}

#[test]
fn token_diagnostics_are_in_range_and_deterministic() {
    ntr::device::gpu();
    let (dir, ck) = fixture("tokens");
    let r = diagnose::token_diagnostics(&ck, Some(&data(&dir)), "test", 2, None).unwrap();
    assert_eq!(r.samples, 3);
    assert_eq!(r.cameras, ["front", "left"]);
    assert_eq!(r.per_view.len(), 2);
    for s in r.per_view.iter().chain([&r.mean]) {
        assert!(
            s.similarity.is_finite() && (-1.0..=1.0).contains(&s.similarity),
            "{s:?}"
        );
        assert!(
            s.effective_rank >= 1.0 && s.effective_rank <= 4.0 + 1e-9,
            "{s:?}"
        );
    }
    let k = r.per_view.len() as f64;
    let mean_sim = r.per_view.iter().map(|s| s.similarity).sum::<f64>() / k;
    assert!((r.mean.similarity - mean_sim).abs() < 1e-12);
    // another batch size, same numbers
    let again = diagnose::token_diagnostics(&ck, Some(&data(&dir)), "test", 3, None).unwrap();
    assert_eq!(again.per_view, r.per_view);
    assert_eq!(again.mean, r.mean);

    // one sample: the metric of the encoder's scene tokens of that sample
    let one = diagnose::token_diagnostics(&ck, Some(&data(&dir)), "test", 2, Some(1)).unwrap();
    assert_eq!(one.samples, 1);
    let cfg = tiny();
    let model = Model::planner_only(&cfg, 0).unwrap();
    let ckpt = ntr::checkpoint::Checkpoint::load(&ck).unwrap();
    ntr::model::saved::load_model(&ckpt, &model).unwrap();
    let mut full = Config::load("small").unwrap();
    full.model = cfg.clone();
    let loader = ntr::model::data::loader(&full, &data(&dir), "test", 1, false).unwrap();
    let hb = loader.epoch(0).next().unwrap().unwrap();
    let gb = hb.upload().unwrap();
    let scene = model
        .encoder
        .forward(&Graph::new(), &gb.images, None)
        .unwrap()
        .scene;
    let (each, mean) = per_view_stats(&scene.value.to_vec(), 2, 4, 16).unwrap();
    assert_eq!(one.per_view, each);
    assert!((one.mean.effective_rank - mean.effective_rank).abs() < 1e-12);

    let err = diagnose::token_diagnostics(&ck, Some(&data(&dir)), "val", 2, None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("val") && err.contains("no .mcap files"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

fn load_png(path: &Path) -> image::RgbImage {
    image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8()
}

#[test]
fn command_writes_the_report_and_pictures() {
    ntr::device::gpu();
    let (dir, ck) = fixture("run");
    let (ck_arg, data_arg) = (ck.display().to_string(), data(&dir).display().to_string());
    let on = [
        "diagnose",
        "--checkpoint",
        &ck_arg,
        "--data",
        &data_arg,
        "--split",
        "test",
    ];
    common::ntr_binary(&[&on[..], &["--samples", "2", "--batch", "2"]].concat());
    // default out: next to the run's checkpoints
    let out = dir.join("run/diagnose");
    assert_eq!(diagnose::default_out(&ck), out);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("diagnose.json")).unwrap()).unwrap();
    assert_eq!(json["tokens"]["samples"].as_u64(), Some(3));
    assert_eq!(json["tokens"]["per_view"].as_array().unwrap().len(), 2);
    assert_eq!(json["attention_block"].as_u64(), Some(1));
    let pics = json["pictures"].as_array().unwrap();
    assert_eq!(pics.len(), 2);
    let samples = scene();
    let (w, h) = (64, 32);
    for (k, p) in pics.iter().enumerate() {
        assert_eq!(p["sample"].as_u64(), Some(k as u64));
        let att = load_png(Path::new(p["attention"].as_str().unwrap()));
        assert_eq!(att.dimensions(), grid_size(w, h, 2, 4));
        // column 0 is the plain front image; the token tiles carry the heat map
        let s = &samples[k];
        let px = |x: u32, y: u32| att.get_pixel(x, y).0;
        let plain = |x: u32, y: u32| {
            let i = ((y * w + x) * 3) as usize;
            [
                s.cameras[0].rgb[i],
                s.cameras[0].rgb[i + 1],
                s.cameras[0].rgb[i + 2],
            ]
        };
        assert!(
            (0..h).all(|y| (0..w).all(|x| px(x, y) == plain(x, y))),
            "image tile"
        );
        let x0 = w + diagnose::pictures::GAP;
        let changed = (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .filter(|&(x, y)| px(x0 + x, y) != plain(x, y))
            .count();
        assert!(changed > 0, "token 0 tile shows no attention");
        let td = load_png(Path::new(p["topdown"].as_str().unwrap()));
        assert_eq!(td.dimensions(), (480, 640));
        assert!(p["selected"].as_u64().unwrap() < 4);
    }
    // more pictures than samples: all of them, in an explicit folder
    let out2 = dir.join("explicit");
    let out2_arg = out2.display().to_string();
    let more = [
        "--out",
        &out2_arg,
        "--samples",
        "5",
        "--batch",
        "2",
        "--max-samples",
        "3",
    ];
    common::ntr_binary(&[&on[..], &more[..]].concat());
    for k in 0..3 {
        assert!(out2.join(format!("attention-{k:02}.png")).is_file());
        assert!(out2.join(format!("topdown-{k:02}.png")).is_file());
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
