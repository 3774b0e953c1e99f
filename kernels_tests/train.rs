//! Training on the software adapter with a tiny config on a few synthetic scenes: a short
//! run lowers the losses; an interrupted run resumed from its checkpoint gives the same
//! losses step for step as the uninterrupted one; an injected NaN stops with a message naming
//! the step and the term while the last checkpoint stays loadable; frozen tensors do not
//! move and the teacher moves only by EMA; the gradient dump's AdamW and EMA step equal a
//! plain-Rust f64 computation from the dumped tensors.
use ntr::checkpoint::Checkpoint;
use ntr::model::{Arm, Config, Model, ModelConfig, TrainConfig};
use ntr::train::run::{train, RunOptions};
use ntr::train::state;
use ntr::world::gen::{generate_dataset, write_scene};
use ntr::world::WorldConfig;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Six synthetic scenes, generated once per test process.
fn dataset() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("ntr-train-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        generate_dataset(&dir, 6, 77, &WorldConfig::default(), 0, false, &write_scene).unwrap();
        dir
    })
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ntr-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn tiny(arm: Arm, steps: usize) -> Config {
    Config {
        model: ModelConfig {
            image_width: 32,
            image_height: 16,
            patch: 8,
            dim: 16,
            depth: 2,
            heads: 2,
            mlp_hidden: 32,
            scene_tokens: 4,
            lora_rank: 2,
            planner_dim: 16,
            planner_mlp: 24,
            head_hidden: 16,
            proposals: 4,
            dec_layers: 1,
            scorer_layers: 1,
            rec_layers: 1,
            rec_heads: 2,
            rec_mlp: 24,
            ..ModelConfig::default()
        },
        train: TrainConfig {
            arm,
            steps,
            batch_size: 2,
            lr: 3e-3,
            checkpoint_every: 0,
            val_every: 0,
            seed: 5,
            ema_momentum: 0.9,
            data: Some(dataset().display().to_string()),
            ..TrainConfig::default()
        },
    }
}

fn train_log(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "train")
        .collect()
}

#[test]
fn short_run_lowers_losses() {
    let run = scratch("short");
    // one batch holds the whole train split, so every step sees the same samples and the
    // losses' trend is not hidden by batch-to-batch variation
    let mut cfg = tiny(Arm::EmaSemantic, 30);
    cfg.train.batch_size = 64;
    cfg.train.lr = 1e-2;
    let s = train(&cfg, &run, &RunOptions::default()).unwrap();
    assert_eq!(s.steps_done, 30);
    let log = train_log(&run);
    assert_eq!(log.len(), 30);
    let mean = |key: &str, r: std::ops::Range<usize>| {
        r.clone()
            .map(|i| log[i][key].as_f64().unwrap())
            .sum::<f64>()
            / r.len() as f64
    };
    // the score targets are the simulated scores of the model's own proposals, so they move
    // as the proposals learn, and soft targets (EP) leave the BCE a floor above zero: the score
    // term falls less than the others (3.82 to 3.31 measured)
    for (key, ratio) in [("total", 0.85), ("traj", 0.85), ("score", 0.92)] {
        let (first, last) = (mean(key, 0..4), mean(key, 26..30));
        assert!(
            last < ratio * first,
            "{key}: first steps {first:.4}, last {last:.4}"
        );
    }
    assert!(mean("rec", 26..30) < mean("rec", 0..4), "rec does not fall");
    assert!(run.join("config.toml").exists());
    assert!(state::list(&run.join("checkpoints")).last().unwrap().0 == 30);
}

#[test]
fn resume_matches_the_uninterrupted_run() {
    let cfg = tiny(Arm::EmaRandom, 6);
    let straight = scratch("straight");
    train(&cfg, &straight, &RunOptions::default()).unwrap();
    let split = scratch("split");
    let first = RunOptions {
        stop_after: Some(4),
        ..RunOptions::default()
    };
    let s = train(&cfg, &split, &first).unwrap();
    assert!(s.interrupted && s.steps_done == 4);
    let second = RunOptions {
        resume: true,
        ..RunOptions::default()
    };
    assert_eq!(train(&cfg, &split, &second).unwrap().steps_done, 6);
    let (a, b) = (train_log(&straight), train_log(&split));
    assert_eq!(b.len(), 6);
    for (x, y) in a.iter().zip(&b) {
        for key in ["step", "total", "traj", "score", "rec", "grad_norm", "lr"] {
            assert_eq!(
                x[key], y[key],
                "step {}: {key} differs after resume",
                x["step"]
            );
        }
    }
}

/// `--resume` over a damaged newest checkpoint (cut short: the file truncated, in its data
/// or in its header) resumes from the newest one that loads, with a warning naming each bad
/// one, and continues with the losses of the uninterrupted run.
#[test]
fn resume_falls_back_over_a_truncated_checkpoint() {
    let mut cfg = tiny(Arm::None, 6);
    cfg.train.checkpoint_every = 2;
    let straight = scratch("trunc-straight");
    train(&cfg, &straight, &RunOptions::default()).unwrap();
    let run = scratch("trunc");
    let first = RunOptions {
        stop_after: Some(4),
        ..RunOptions::default()
    };
    train(&cfg, &run, &first).unwrap();
    let dir = run.join("checkpoints");
    let ck = state::list(&dir);
    assert_eq!(ck.iter().map(|c| c.0).collect::<Vec<_>>(), [2, 4]);
    let (good, bad) = (ck[0].1.clone(), ck[1].1.clone());
    let bytes = std::fs::read(&bad).unwrap();
    std::fs::write(&bad, &bytes[..bytes.len() / 2]).unwrap();
    // a newer one cut inside its header
    let stub = state::path_of(&dir, 5);
    std::fs::write(&stub, &bytes[..5]).unwrap();
    let (found, warnings) = state::newest_loadable_report(&dir);
    assert_eq!(found.as_ref(), Some(&good), "{warnings:?}");
    assert_eq!(warnings.len(), 2, "{warnings:?}");
    for (w, f) in warnings.iter().zip([&stub, &bad]) {
        assert!(
            w.contains(&f.display().to_string()) && w.contains("does not load"),
            "{w}"
        );
    }
    std::fs::remove_file(&stub).unwrap();
    let second = RunOptions {
        resume: true,
        ..RunOptions::default()
    };
    let s = train(&cfg, &run, &second).unwrap();
    assert_eq!(s.steps_done, 6);
    assert!(
        state::unloadable(&state::path_of(&dir, 4)).is_none(),
        "step 4 saved again"
    );
    // the resumed steps 3..6 are those of the uninterrupted run
    let (a, b) = (train_log(&straight), train_log(&run));
    assert_eq!(b.len(), 4 + 4);
    for (x, y) in a[2..].iter().zip(&b[4..]) {
        for key in ["step", "total", "traj", "score", "grad_norm", "lr"] {
            assert_eq!(x[key], y[key], "step {}: {key} differs", x["step"]);
        }
    }
}

#[test]
fn nan_stops_naming_the_step_and_keeps_the_checkpoint() {
    let mut cfg = tiny(Arm::None, 8);
    cfg.train.checkpoint_every = 2;
    let run = scratch("nan");
    let opts = RunOptions {
        inject_nan_at: Some(3),
        ..RunOptions::default()
    };
    let e = train(&cfg, &run, &opts).unwrap_err().to_string();
    // a NaN pixel reaches the loss (every forward kernel propagates NaN), not only the gradient
    assert!(e.contains("step 3") && e.contains("`total`"), "{e}");
    let ck = state::list(&run.join("checkpoints"));
    assert_eq!(ck.last().unwrap().0, 2, "{ck:?}");
    // the last good checkpoint loads
    let c = Checkpoint::load(&ck.last().unwrap().1).unwrap();
    let model = Model::new(&cfg.model, Arm::None, 0).unwrap();
    let mut opt = ntr::train::optimizer::Optimizer::new(&cfg.train, &model.trainable()).unwrap();
    assert_eq!(state::load(&c, &model, &mut opt).unwrap(), 2);
    assert!(model
        .params()
        .iter()
        .all(|p| p.value.to_vec().iter().all(|v| v.is_finite())));
}

fn online(ck: &Checkpoint, name: &str) -> Vec<f32> {
    ck.f32_data(&format!("online.{name}")).unwrap()
}

#[test]
fn frozen_tensors_stay_and_the_teacher_moves_only_by_ema() {
    for arm in [Arm::EmaSemantic, Arm::FrozenRandom] {
        let cfg = tiny(arm, 1);
        let run = scratch(arm.name());
        train(&cfg, &run, &RunOptions::default()).unwrap();
        let ck = Checkpoint::load(&state::list(&run.join("checkpoints"))[0].1).unwrap();
        let init = Model::new(&cfg.model, arm, cfg.train.seed).unwrap();
        for p in init.params().iter().filter(|p| !p.trainable) {
            assert_eq!(
                online(&ck, &p.name),
                p.value.to_vec(),
                "{}: frozen {} moved",
                arm.name(),
                p.name
            );
        }
        let mu = cfg.train.ema_momentum as f64;
        for (t, _) in init.teacher_pairs() {
            let t0 = t.value.to_vec();
            let t1 = ck.f32_data(&format!("teacher.{}", t.name)).unwrap();
            let o1 = online(&ck, &t.name);
            for i in 0..t0.len() {
                let want = if arm.ema() {
                    mu * t0[i] as f64 + (1.0 - mu) * o1[i] as f64
                } else {
                    t0[i] as f64
                };
                assert!(
                    (t1[i] as f64 - want).abs() <= 1e-6 + 1e-6 * want.abs(),
                    "{}: teacher {}[{i}] {} vs {want}",
                    arm.name(),
                    t.name,
                    t1[i]
                );
            }
        }
    }
}

#[test]
fn config_that_does_not_fit_the_data_fails_before_the_first_step() {
    let mut cfg = tiny(Arm::None, 2);
    cfg.model.cameras = vec!["front".into(), "rear".into()];
    let e = train(&cfg, &scratch("misfit"), &RunOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("rear") || e.contains("camera"), "{e}");
}

#[test]
fn dump_step_matches_f64_adamw_and_ema() {
    let mut cfg = tiny(Arm::EmaSemantic, 10);
    // with the imitation head (its targets and loss term in the dump)
    cfg.model.imitation_weight = 1.0;
    let root = dataset();
    let loader = ntr::model::data::loader(&cfg, root, "train", 2, false).unwrap();
    let hb = loader.epoch(0).next().unwrap().unwrap();
    let model = Model::new(&cfg.model, Arm::EmaSemantic, 3).unwrap();
    let out = scratch("dump").with_extension("safetensors");
    ntr::train::dump::write_dump(&cfg, &model, &hb, &out).unwrap();
    let d = Checkpoint::load(&out).unwrap();
    let lr = d.metadata["lr"].parse::<f32>().unwrap() as f64;
    assert!((lr - ntr::train::optimizer::lr_at(cfg.train.lr, 0, 10) as f64).abs() < 1e-12);
    let t = &cfg.train;
    let (b1, b2) = (t.beta1 as f64, t.beta2 as f64);
    let mut n = 0;
    let no_grad: Vec<&str> = d.metadata["no_grad"].split(',').collect();
    for p in model.trainable() {
        if no_grad.contains(&p.name.as_str()) {
            // out of the loss's reach: skipped by AdamW as PyTorch skips a None .grad
            let same = d.f32_data(&format!("param.{}", p.name)).unwrap()
                == d.f32_data(&format!("next.{}", p.name)).unwrap();
            assert!(
                same && p.name.starts_with("traj_head."),
                "{} skipped",
                p.name
            );
            continue;
        }
        let (x, g, next) = (
            d.f32_data(&format!("param.{}", p.name)).unwrap(),
            d.f32_data(&format!("grad.{}", p.name)).unwrap(),
            d.f32_data(&format!("next.{}", p.name)).unwrap(),
        );
        // AdamW at t = 1 from zero moments (PyTorch semantics), no clip configured
        for i in 0..x.len() {
            let (xi, gi) = (x[i] as f64, g[i] as f64);
            let m = (1.0 - b1) * gi;
            let v = (1.0 - b2) * gi * gi;
            let want = xi * (1.0 - lr * t.weight_decay as f64)
                - lr / (1.0 - b1) * m / ((v).sqrt() / (1.0 - b2).sqrt() + t.eps as f64);
            assert!(
                (next[i] as f64 - want).abs() <= 1e-6 + 1e-5 * want.abs(),
                "{}[{i}]: {} vs {want}",
                p.name,
                next[i]
            );
            n += 1;
        }
    }
    let mu = t.ema_momentum as f64;
    for (tp, _) in model.teacher_pairs() {
        let t0 = d.f32_data(&format!("teacher.{}", tp.name)).unwrap();
        let o1 = d.f32_data(&format!("next.{}", tp.name)).unwrap();
        let t1 = d.f32_data(&format!("teacher_next.{}", tp.name)).unwrap();
        for i in 0..t0.len() {
            let want = mu * t0[i] as f64 + (1.0 - mu) * o1[i] as f64;
            assert!(
                (t1[i] as f64 - want).abs() <= 1e-6 + 1e-6 * want.abs(),
                "teacher {}[{i}]",
                tp.name
            );
        }
    }
    assert!(n > 1000);
    // the spec's names are all there
    for name in [
        "batch.images",
        "batch.ego",
        "batch.traj_gt",
        "batch.score_targets",
        "batch.omega",
        "batch.teacher_z",
        "batch.scorer_input",
        "loss.total",
        "loss.rec",
        "loss.score_c",
    ] {
        assert!(d.shape(name).is_some(), "dump lacks {name}");
    }
    let n = cfg.model.proposals;
    assert_eq!(d.shape("batch.imitation_targets").unwrap(), &[2, n, 1]);
    assert!(
        d.shape("loss.score_im").is_some(),
        "dump lacks loss.score_im"
    );
    assert_eq!(
        d.shape("batch.omega").unwrap(),
        &[2, 4, cfg.model.masked_patches()]
    );
}

/// sum over `params` of mean |p - 0.5|: a gradient for every tensor.
fn step_on(params: &[&ntr::autodiff::Param], opt: &mut ntr::train::optimizer::Optimizer) {
    let g = ntr::autodiff::Graph::new();
    let half: Vec<ntr::Tensor> = params
        .iter()
        .map(|p| {
            let n = p.value.numel();
            ntr::Tensor::from_slice(&vec![0.5; n], p.value.shape()).unwrap()
        })
        .collect();
    let terms: Vec<_> = params
        .iter()
        .zip(&half)
        .map(|(p, h)| g.l1_loss(&g.param(p), h, None).unwrap())
        .collect();
    let weighted: Vec<(f32, &ntr::autodiff::Var)> = terms.iter().map(|t| (1.0, t)).collect();
    let grads = g.backward(&g.weighted_sum(&weighted).unwrap()).unwrap();
    opt.step(params, &grads, 1e-2).unwrap();
}

#[test]
fn adamw_takes_one_dispatch_per_packed_run_with_gradients() {
    // two packed buffers (a model past the binding limit gets two) of three parameters; the
    // middle one of the first gets no gradient, so that buffer takes two AdamW runs
    use ntr::autodiff::Param;
    use ntr::tensor::Packed;
    let shapes: [&[usize]; 3] = [&[5, 3], &[7], &[2, 4]];
    let mut params = Vec::new();
    for buffer in 0..2 {
        let packed = Packed::zeros(&shapes).unwrap();
        for (i, part) in packed.parts.iter().enumerate() {
            let v: Vec<f32> = (0..part.numel())
                .map(|j| ((buffer * 31 + i * 7 + j) as f32 * 0.37).sin())
                .collect();
            part.copy_from(&ntr::Tensor::from_slice(&v, part.shape()).unwrap())
                .unwrap();
            params.push(Param::new(format!("p{buffer}.{i}"), part.clone(), true));
        }
    }
    let packed: Vec<&Param> = params.iter().collect();
    let alone: Vec<Param> = params
        .iter()
        .map(|p| ntr::model::copy_param(p, true).unwrap())
        .collect();
    let alone: Vec<&Param> = alone.iter().collect();
    let initial: Vec<Vec<f32>> = params.iter().map(|p| p.value.to_vec()).collect();
    let cfg = tiny(Arm::None, 1);
    let gpu = ntr::device::gpu();
    let mut dispatches = Vec::new();
    let mut values = Vec::new();
    for list in [&packed, &alone] {
        let mut opt = ntr::train::optimizer::Optimizer::new(&cfg.train, list).unwrap();
        let mut with_grad = list.clone();
        with_grad.remove(1);
        let before = gpu.thread_dispatches();
        for _ in 0..2 {
            let g = ntr::autodiff::Graph::new();
            let terms: Vec<_> = with_grad
                .iter()
                .map(|p| {
                    let half =
                        ntr::Tensor::from_slice(&vec![0.5; p.value.numel()], p.value.shape());
                    g.l1_loss(&g.param(p), &half.unwrap(), None).unwrap()
                })
                .collect();
            let weighted: Vec<(f32, &ntr::autodiff::Var)> =
                terms.iter().map(|t| (1.0, t)).collect();
            let grads = g.backward(&g.weighted_sum(&weighted).unwrap()).unwrap();
            opt.step(list, &grads, 1e-2).unwrap();
        }
        dispatches.push(gpu.thread_dispatches() - before);
        values.push(list.iter().map(|p| p.value.to_vec()).collect::<Vec<_>>());
    }
    assert_eq!(
        values[0], values[1],
        "packed runs and per-tensor updates differ"
    );
    assert_eq!(
        values[0][1], initial[1],
        "a parameter without a gradient was updated"
    );
    for i in [0, 2, 3, 4, 5] {
        assert_ne!(values[0][i], initial[i], "parameter {i} not updated");
    }
    // per step: 3 AdamW runs and 2 + 1 norm dispatches against 5 AdamW and 1 + 1
    assert_eq!(dispatches[1] - dispatches[0], 2, "{dispatches:?}");
}

#[test]
fn packed_model_updates_take_one_dispatch_and_equal_per_tensor_updates() {
    use ntr::tensor::Packed;
    let mut cfg = tiny(Arm::EmaSemantic, 1);
    cfg.train.grad_clip = None; // the clip factor is then exactly 1 on both paths
    let model = Model::new(&cfg.model, Arm::EmaSemantic, 0).unwrap();
    let trainable = model.trainable();
    let values: Vec<&ntr::Tensor> = trainable.iter().map(|p| &p.value).collect();
    assert!(
        Packed::of(&values).is_some(),
        "trainable tensors not packed"
    );
    let pairs = model.teacher_pairs();
    let t: Vec<&ntr::Tensor> = pairs.iter().map(|p| &p.0.value).collect();
    let o: Vec<&ntr::Tensor> = pairs.iter().map(|p| &p.1.value).collect();
    let (tp, op) = (Packed::of(&t).unwrap(), Packed::of(&o).unwrap());
    assert!(
        tp.same_layout(&op),
        "teacher and encoder laid out differently"
    );

    // the same values in separate buffers: the per-tensor path
    let alone: Vec<ntr::autodiff::Param> = trainable
        .iter()
        .map(|p| ntr::model::copy_param(p, true).unwrap())
        .collect();
    let alone_refs: Vec<&ntr::autodiff::Param> = alone.iter().collect();
    let mut opt_packed = ntr::train::optimizer::Optimizer::new(&cfg.train, &trainable).unwrap();
    let mut opt_alone = ntr::train::optimizer::Optimizer::new(&cfg.train, &alone_refs).unwrap();
    let gpu = ntr::device::gpu();
    for _ in 0..2 {
        let before = gpu.thread_dispatches();
        step_on(&trainable, &mut opt_packed);
        let packed = gpu.thread_dispatches() - before;
        let before = gpu.thread_dispatches();
        step_on(&alone_refs, &mut opt_alone);
        let separate = gpu.thread_dispatches() - before;
        // the forward and backward cost the same on both; the optimizer is 3 dispatches
        // (partials, norm, AdamW) against 2 + one per tensor
        assert_eq!(
            separate - packed,
            trainable.len() as u64 - 1,
            "{packed} vs {separate}"
        );
    }
    for (p, a) in trainable.iter().zip(&alone) {
        assert_eq!(p.value.to_vec(), a.value.to_vec(), "{}", p.name);
    }
    let before = gpu.thread_dispatches();
    ntr::train::optimizer::ema(&pairs, 0.9).unwrap();
    assert_eq!(gpu.thread_dispatches() - before, 1, "EMA dispatches");
}
