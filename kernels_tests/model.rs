//! The NTR model as a whole (docs/model.md): every trainable tensor's gradient against central
//! finite differences of the total loss in each arm, the teacher and frozen tensors getting
//! no gradient, the planner-only path equal to the training model's eval output bit for bit,
//! the dump's AdamW and EMA against a plain-Rust f64 computation, and bad configs.
//!
//! Finite differences run on the GPU in f32 (the model has no f64 twin): central
//! differences with h = 3e-3 on a tiny config whose losses are O(1); tolerance
//! |fd - grad| <= 2e-3 + 0.05 |grad|, a handful of entries per tensor. The scorer reads the
//! proposals through a stop-gradient, so its targets are held fixed while differencing.
mod common;
use common::Rng;
use ntr::autodiff::{Graph, Param};
use ntr::data::loader::Batch;
use ntr::model::omega::{self, Prior};
use ntr::model::{Arm, Config, Model, ModelConfig, OmegaTensors, ScoreTargets};
use ntr::Tensor;

fn tiny() -> ModelConfig {
    common::tiny_model(&["front", "back"], 3)
}

struct Fixture {
    batch: Batch,
    omega: Option<OmegaTensors>,
    targets: ScoreTargets,
}

fn fixture(cfg: &ModelConfig, arm: Arm, b: usize, seed: u64) -> Fixture {
    let mut rng = Rng::new(seed);
    let v = cfg.views();
    let (h, w) = (cfg.image_height, cfg.image_width);
    let img: Vec<f32> = (0..b * v * 3 * h * w)
        .map(|_| (rng.uniform() * 0.5 + 0.5) as f32)
        .collect();
    let ego: Vec<f32> = (0..b * 11).map(|_| rng.uniform() as f32).collect();
    let traj: Vec<f32> = (0..b * cfg.poses * 3)
        .map(|_| 2.0 * rng.uniform() as f32)
        .collect();
    let k = ntr::data::CATEGORIES.len();
    let masks: Vec<f32> = (0..b * v * k * cfg.patches())
        .map(|_| (rng.uniform().max(0.0)) as f32)
        .collect();
    let n6 = b * cfg.proposals * 6;
    let targets = ScoreTargets {
        targets: (0..n6)
            .map(|_| (rng.uniform() * 0.5 + 0.5) as f32)
            .collect(),
        weights: vec![1.0; n6],
        imitation: match cfg.imitates() {
            true => (0..b * cfg.proposals)
                .map(|_| rng.uniform() as f32)
                .collect(),
            false => Vec::new(),
        },
    };
    let prior = Prior {
        masks: &masks,
        alpha: &cfg.prior_alpha,
        noise: cfg.prior_noise,
    };
    let omega = arm.reconstructs().then(|| {
        let mut r = ntr::rng::Rng::new(seed);
        let o = omega::choose(
            b * v,
            v,
            cfg.patches(),
            cfg.masked_patches(),
            arm.semantic().then_some(&prior),
            &mut r,
        );
        OmegaTensors::upload(&o).unwrap()
    });
    Fixture {
        batch: Batch {
            images: Tensor::from_slice(&img, &[b, v, 3, h, w]).unwrap(),
            ego: Tensor::from_slice(&ego, &[b, 11]).unwrap(),
            expert: Tensor::from_slice(&traj, &[b, cfg.poses, 3]).unwrap(),
        },
        omega,
        targets,
    }
}

fn total(model: &Model, fx: &Fixture, held: Option<&Tensor>) -> (Graph, ntr::model::Losses) {
    let g = Graph::new();
    let t = fx.targets.clone();
    let l = model
        .losses(&g, &fx.batch, held, fx.omega.as_ref(), None, &mut |_| {
            Ok(t.clone())
        })
        .unwrap();
    (g, l)
}

/// Give zero-initialised tensors (LoRA B, mask token, biases) random values so every
/// gradient path carries signal.
fn randomise(params: &[&Param], seed: u64) {
    let mut rng = Rng::new(seed);
    for p in params {
        let name = &p.name;
        if name.ends_with("lora_b")
            || name == "mask_token"
            || name == "scene_embeds"
            || name.ends_with("in_proj_bias")
        {
            let v: Vec<f32> = (0..p.value.numel())
                .map(|_| (rng.uniform() * 0.3) as f32)
                .collect();
            p.value.write(&v).unwrap();
        }
    }
}

/// Check `per_tensor` entries of every trainable tensor whose name passes `which`.
fn gradient_check(arm: Arm, per_tensor: usize, which: &dyn Fn(&str) -> bool) {
    gradient_check_of(&tiny(), arm, per_tensor, which)
}

fn gradient_check_of(cfg: &ModelConfig, arm: Arm, per_tensor: usize, which: &dyn Fn(&str) -> bool) {
    let cfg = cfg.clone();
    let model = Model::new(&cfg, arm, 11).unwrap();
    randomise(&model.params(), 5);
    model.reset_teacher().unwrap();
    let fx = fixture(&cfg, arm, 2, 3);
    let (g, l) = total(&model, &fx, None);
    let grads = g.backward(&l.total).unwrap();
    let b = fx.batch.ego.shape()[0];
    let held = Tensor::from_slice(&l.scorer_input, &[b, cfg.proposals, cfg.poses, 3]).unwrap();
    // the teacher gets no gradient, frozen tensors none either
    for (t, _) in model.teacher_pairs() {
        assert!(
            grads.param(t).is_none(),
            "{}: teacher tensor {} got a gradient",
            arm.name(),
            t.name
        );
    }
    for p in model.params().iter().filter(|p| !p.trainable) {
        assert!(
            grads.param(p).is_none(),
            "{}: frozen {} got a gradient",
            arm.name(),
            p.name
        );
    }
    let mut rng = Rng::new(17);
    let h = 3e-3f32;
    let mut checked = 0;
    let mut worst = (0.0f64, String::new());
    for p in model.trainable() {
        if !which(&p.name) {
            continue;
        }
        let Some(gr) = grads.param(p) else {
            // only the intermediate trajectory heads are out of the loss's reach
            assert!(
                p.name.starts_with("traj_head.")
                    && !p.name.starts_with(&format!("traj_head.{}", cfg.dec_layers)),
                "{}: trainable {} got no gradient",
                arm.name(),
                p.name
            );
            continue;
        };
        let an = gr.to_vec();
        let base = p.value.to_vec();
        for _ in 0..per_tensor {
            let i = rng.below(base.len());
            let at = |d: f32| {
                let mut v = base.clone();
                v[i] += d;
                p.value.write(&v).unwrap();
                let (_, l) = total(&model, &fx, Some(&held));
                l.total.value.item() as f64
            };
            let fd = (at(h) - at(-h)) / (2.0 * h as f64);
            p.value.write(&base).unwrap();
            let a = an[i] as f64;
            let excess = (fd - a).abs() - (2e-3 + 0.05 * a.abs());
            if excess > worst.0 {
                worst = (
                    excess,
                    format!("{}[{i}]: fd {fd:.6} vs grad {a:.6}", p.name),
                );
            }
            checked += 1;
        }
    }
    assert!(
        worst.0 <= 0.0,
        "{}: {} (of {checked} entries)",
        arm.name(),
        worst.1
    );
    assert!(checked >= 8, "{checked} entries checked");
}

/// The tensors whose gradient paths differ between arms: the encoder side and the
/// reconstruction branch (the planner's are the same in every arm).
fn encoder_side(name: &str) -> bool {
    name.contains("lora")
        || name == "scene_embeds"
        || name == "mask_token"
        || name.starts_with("rec.")
        || name.starts_with("neck")
}

#[test]
fn gradients_match_finite_differences_ntr() {
    gradient_check(Arm::EmaSemantic, 1, &|_| true);
}

#[test]
fn gradients_match_finite_differences_other_arms() {
    for arm in [
        Arm::None,
        Arm::FrozenRandom,
        Arm::FrozenSemantic,
        Arm::EmaRandom,
    ] {
        gradient_check(arm, 1, &encoder_side);
    }
}

/// The imitation head (docs/model.md#deviations): its BCE reaches the head and the scorer's
/// trunk, and the selection adds w_im log s_im.
#[test]
fn gradients_match_finite_differences_imitation_head() {
    let cfg = ModelConfig {
        imitation_weight: 1.0,
        ..tiny()
    };
    // the head and the scorer's input MLP (the trunk in between is checked in every arm)
    gradient_check_of(&cfg, Arm::None, 2, &|n| {
        n.starts_with("score_head.im") || n.starts_with("score_embed")
    });
    let model = Model::new(&cfg, Arm::None, 11).unwrap();
    assert!(model
        .params()
        .iter()
        .any(|p| p.name == "score_head.im.lin1.weight"));
    let fx = fixture(&cfg, Arm::None, 2, 3);
    let (_, l) = total(&model, &fx, None);
    assert!(l.terms.iter().any(|(n, _)| *n == "score_im"));
    // a proposal the imitation head rates far higher wins over equal sub-scores
    let logits = vec![0.0; 3 * 6];
    let im = [-4.0, 4.0, 0.0];
    assert_eq!(ntr::model::planner::select(&logits, Some(&im), &cfg), 1);
    assert_eq!(ntr::model::planner::select(&logits, None, &cfg), 0);
}

/// The score loss is the mean over the samples with targets: a sample without scene geometry
/// (score weight 0) leaves every score term at the other samples' values (its zeros used to
/// halve them in a batch of two), and score is the sum of the six sub-score terms.
#[test]
fn samples_without_targets_do_not_lower_the_score_loss() {
    let cfg = tiny();
    let model = Model::new(&cfg, Arm::None, 11).unwrap();
    randomise(&model.params(), 5);
    let mut pair = fixture(&cfg, Arm::None, 2, 3);
    let n6 = cfg.proposals * 6;
    let first = |t: &Tensor| {
        let (v, mut shape) = (t.to_vec(), t.shape().to_vec());
        shape[0] = 1;
        Tensor::from_slice(&v[..v.len() / 2], &shape).unwrap()
    };
    let one = Fixture {
        batch: Batch {
            images: first(&pair.batch.images),
            ego: first(&pair.batch.ego),
            expert: first(&pair.batch.expert),
        },
        omega: None,
        targets: ScoreTargets {
            targets: pair.targets.targets[..n6].to_vec(),
            weights: vec![1.0; n6],
            imitation: Vec::new(),
        },
    };
    pair.targets.weights[n6..].fill(0.0);
    let terms = |fx: &Fixture| -> Vec<(&'static str, f32)> {
        let (_, l) = total(&model, fx, None);
        l.terms
            .iter()
            .filter(|(n, _)| n.starts_with("score"))
            .map(|(n, t)| (*n, t.item()))
            .collect()
    };
    let (got, want) = (terms(&pair), terms(&one));
    assert_eq!(got.len(), 7);
    for ((name, g), (_, w)) in got.iter().zip(&want) {
        assert!(
            (g - w).abs() <= 1e-5 * w.abs().max(1e-3),
            "{name}: {g} with a target-less sample beside, {w} alone"
        );
    }
    let parts: f32 = got[1..].iter().map(|(_, v)| v).sum();
    assert!((got[0].1 - parts).abs() <= 1e-5 * parts, "{got:?}");
}

#[test]
fn planner_only_matches_training_model_bit_for_bit() {
    let cfg = tiny();
    let train = Model::new(&cfg, Arm::EmaSemantic, 4).unwrap();
    let infer = Model::planner_only(&cfg, 4).unwrap();
    assert!(infer.rec.is_none() && infer.teacher.is_none() && infer.mask_token.is_none());
    let fx = fixture(&cfg, Arm::None, 3, 9);
    let a = train.select(
        &train
            .plan(&Graph::new(), &fx.batch.images, &fx.batch.ego)
            .unwrap(),
    );
    let b = infer.select(
        &infer
            .plan(&Graph::new(), &fx.batch.images, &fx.batch.ego)
            .unwrap(),
    );
    assert_eq!(a.len(), 3);
    for ((ia, ta), (ib, tb)) in a.iter().zip(&b) {
        assert_eq!(ia, ib);
        let (ta, tb): (Vec<u32>, Vec<u32>) = (
            ta.iter().map(|x| x.to_bits()).collect(),
            tb.iter().map(|x| x.to_bits()).collect(),
        );
        assert_eq!(ta, tb, "selected trajectories differ");
    }
}

/// The encoder's scene-only forward (`Encoder::forward_scene`: the last block computes only
/// the scene tokens' rows; training's online encoder and `plan`) gives the full forward's
/// scene tokens bit for bit, with and without the Omega mask token.
#[test]
fn scene_only_encoder_matches_the_full_forward_bit_for_bit() {
    let cfg = tiny();
    let m = Model::new(&cfg, Arm::EmaSemantic, 5).unwrap();
    let fx = fixture(&cfg, Arm::EmaSemantic, 2, 11);
    let cols = m.encoder.patch_cols(&fx.batch.images).unwrap();
    let n = fx.batch.images.shape()[0] * cfg.views();
    let mask: Vec<u32> = (0..n * cfg.patches())
        .map(|i| (i % 3 == 0) as u32)
        .collect();
    let mask = ntr::Tensor::from_u32(&mask, &[n, cfg.patches()]).unwrap();
    let token = m.mask_token.as_ref().unwrap();
    for masked in [None, Some((&mask, token))] {
        let g = Graph::new();
        let full = m
            .encoder
            .forward_cols(&g, &cols, masked)
            .unwrap()
            .scene
            .value
            .to_vec();
        let scene = m
            .encoder
            .forward_scene(&g, &cols, masked)
            .unwrap()
            .value
            .to_vec();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
        assert_eq!(bits(&full), bits(&scene), "masked: {}", masked.is_some());
    }
}

/// The teacher's reconstruction targets alone (`Encoder::forward_patch_rows`: the last block
/// computes only the patch rows at Omega) are the full forward's patch outputs gathered at
/// Omega, bit for bit, indices repeated and unsorted included.
#[test]
fn teacher_targets_match_the_gathered_full_forward_bit_for_bit() {
    let cfg = tiny();
    let m = Model::new(&cfg, Arm::EmaSemantic, 6).unwrap();
    let teacher = m.teacher.as_ref().unwrap();
    let fx = fixture(&cfg, Arm::EmaSemantic, 2, 12);
    let cols = m.encoder.patch_cols(&fx.batch.images).unwrap();
    let n = fx.batch.images.shape()[0] * cfg.views();
    let np = cfg.patches() as u32;
    let idx: Vec<u32> = (0..n * 3).map(|i| (7 * i as u32 + 3) % np).collect();
    let idx = ntr::Tensor::from_u32(&idx, &[n, 3]).unwrap();
    let g = Graph::new();
    let z = teacher.forward_cols(&g, &cols, None).unwrap().patches.value;
    let full = ntr::kernels::tokens::gather_tokens(&z, &idx)
        .unwrap()
        .to_vec();
    let rows = teacher.forward_patch_rows(&g, &cols, &idx).unwrap();
    assert_eq!(rows.shape(), [n, 3, cfg.dim]);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
    assert_eq!(bits(&full), bits(&rows.value.to_vec()));
}

#[test]
fn parameter_names_and_shapes_follow_the_spec() {
    let cfg = tiny();
    let m = Model::new(&cfg, Arm::EmaSemantic, 0).unwrap();
    let (d, np, dp) = (cfg.dim, cfg.patches(), cfg.planner_dim);
    let shape = |n: &str| {
        m.params()
            .iter()
            .find(|p| p.name == n)
            .unwrap_or_else(|| panic!("no parameter {n}"))
            .value
            .shape()
            .to_vec()
    };
    assert_eq!(shape("patch_embed.proj.weight"), [d, 3, 8, 8]);
    assert_eq!(shape("pos_embed"), [1, np, d]);
    assert_eq!(shape("reg_token"), [1, 4, d]);
    assert_eq!(shape("blocks.1.attn.qkv.q.lora_a"), [2, d]);
    assert_eq!(shape("blocks.1.attn.qkv.v.lora_b"), [d, 2]);
    assert_eq!(shape("scene_embeds"), [2, 4, d]);
    assert_eq!(shape("mask_token"), [1, 1, d]);
    assert_eq!(shape("traj_query.weight"), [cfg.proposals, dp]);
    assert_eq!(
        shape("traj_dec.layers.1.cross_attn.in_proj_weight"),
        [3 * dp, dp]
    );
    assert_eq!(
        shape("traj_head.2.lin1.weight"),
        [cfg.poses * 3, cfg.head_hidden]
    );
    assert_eq!(
        shape("score_embed.lin0.weight"),
        [cfg.head_hidden, cfg.poses * 3]
    );
    assert_eq!(shape("score_head.ttc.lin1.weight"), [1, cfg.head_hidden]);
    assert_eq!(shape("rec.layers.0.mlp.fc1.weight"), [cfg.rec_mlp, d]);
    assert_eq!(shape("rec.query"), [d]);
    // trainable as the spec's table says (train_base = false)
    for p in m.params() {
        let frozen =
            !(p.name.contains("lora") || p.name == "scene_embeds" || p.name == "mask_token")
                && (p.name.starts_with("blocks.")
                    || p.name.starts_with("patch_embed")
                    || [
                        "pos_embed",
                        "cls_token",
                        "reg_token",
                        "norm.weight",
                        "norm.bias",
                    ]
                    .contains(&p.name.as_str()));
        assert_eq!(p.trainable, !frozen, "{}", p.name);
    }
    // the teacher aliases nothing of the online model
    for (t, o) in m.teacher_pairs() {
        assert_eq!(t.name, o.name);
        assert!(
            !t.value.same_storage(&o.value),
            "teacher {} shares storage",
            t.name
        );
        assert!(!t.trainable);
    }
}

#[test]
fn bad_configs_name_the_key() {
    let cases = [
        ("[model]\nwidth = 3\n", "width"),
        ("[model]\ndim = 30\nheads = 4\n", "model.heads"),
        (
            "[model]\nimage_width = 10\nimage_height = 10\n",
            "model.image_width",
        ),
        ("[model]\nrec_heads = 5\n", "model.rec_heads"),
        ("[model]\nprior_alpha = [1.0]\n", "model.prior_alpha"),
        ("[model]\ncameras = []\n", "model.cameras"),
        ("[model]\ndropout = 1.5\n", "model.dropout"),
        ("[train]\narm = \"ema\"\n", "arm"),
        ("[train]\nbatch_size = 0\n", "train.batch_size"),
    ];
    for (text, key) in cases {
        let e = Config::from_toml(text, "test.toml")
            .expect_err(text)
            .to_string();
        assert!(e.contains(key), "{text:?}: error {e:?} does not name {key}");
    }
    for preset in ["small", "vit-s14"] {
        let c = Config::load(preset).unwrap();
        assert_eq!(
            Config::from_toml(&c.to_toml(), preset).unwrap(),
            c,
            "{preset} round-trips"
        );
    }
    assert!(Arm::parse("ema-semantic").is_ok());
}
