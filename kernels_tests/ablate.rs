//! `ntr ablate` end to end on a tiny config, a 4-scene synthetic dataset and 2 steps: the
//! five arms train and are scored (a table of five finite rows, its JSON, PNGs that decode);
//! a second call trains nothing and gives the same table; Ctrl-C stops after the current
//! arm and a rerun resumes it; a run directory of another budget is an error naming it.
mod common;
use ntr::ablate::{ablate, AblateOptions, Ablation, RunStatus};
use ntr::model::{Arm, Config, TrainConfig};
use ntr::world::gen::{generate_dataset, write_scene};
use ntr::world::WorldConfig;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, OnceLock};
use std::time::SystemTime;

/// Four scenes (2 train, 1 val, 1 test) of 3 samples, 2 cameras, 6 poses; generated once.
fn dataset() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("ntr-ablate-data-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let wc = WorldConfig {
            cameras: 2,
            width: 64,
            height: 32,
            horizon: 6,
            samples_per_scene: 3,
            ..WorldConfig::default()
        };
        generate_dataset(&dir, 4, 11, &wc, 0, false, &write_scene).unwrap();
        dir
    })
}

fn tiny(steps: usize) -> Config {
    Config {
        model: common::tiny_model(&["front", "left"], 6),
        train: TrainConfig {
            steps,
            batch_size: 2,
            lr: 3e-3,
            checkpoint_every: 0,
            val_every: 0,
            seed: 3,
            ema_momentum: 0.9,
            ..TrainConfig::default()
        },
    }
}

fn options(name: &str, arms: &[Arm], seeds: usize) -> AblateOptions {
    let out = std::env::temp_dir().join(format!("ntr-ablate-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    AblateOptions {
        config_name: "tiny".into(),
        data: Some(dataset().to_path_buf()),
        out,
        arms: arms.iter().map(|&a| (a, seeds)).collect(),
        split: "test".into(),
        eval_batch: 2,
        token_samples: None,
        progress: false,
        stop: None,
    }
}

fn mtimes(a: &Ablation) -> Vec<SystemTime> {
    a.runs
        .iter()
        .map(|r| {
            let ck = r.run.checkpoint.as_ref().unwrap();
            std::fs::metadata(ck).unwrap().modified().unwrap()
        })
        .collect()
}

#[test]
fn five_arms_then_a_rerun_trains_nothing() {
    ntr::device::gpu();
    let cfg = tiny(2);
    let opts = options("five", &Arm::ALL, 1);
    let a = ablate(&cfg, &opts).unwrap();
    assert!(!a.interrupted);
    assert_eq!(a.runs.len(), 5);
    assert!(a
        .runs
        .iter()
        .all(|r| r.run.status == RunStatus::Trained && r.run.steps_done == 2));
    let names: Vec<&str> = a.rows.iter().map(|r| r.arm.name()).collect();
    assert_eq!(names, Arm::ALL.map(|a| a.name()));
    for r in &a.rows {
        let stats = [r.rfs, r.ade, r.pdms, r.effective_rank, r.similarity];
        assert!(
            stats.iter().all(|s| s.mean.is_finite() && s.std.is_none()),
            "{r:?}"
        );
        assert!(
            r.ade.mean > 0.0 && (0.0..=10.0).contains(&r.rfs.mean),
            "{r:?}"
        );
        assert!(
            r.effective_rank.mean >= 1.0 && r.train_wall_s.mean > 0.0,
            "{r:?}"
        );
    }
    assert_eq!(a.budget.ade_horizon_s, 3.0);
    assert_eq!(a.budget.eval_samples, 3);

    let md = std::fs::read_to_string(opts.out.join("ablation.md")).unwrap();
    let table: Vec<&str> = md.lines().filter(|l| l.starts_with("| ")).collect();
    assert_eq!(table.len(), 6, "header and five rows:\n{md}");
    assert!(
        table[0].contains("RFS") && table[0].contains("ADE@3s"),
        "{md}"
    );
    for (row, arm) in table[1..].iter().zip(Arm::ALL) {
        assert!(row.starts_with(&format!("| {} |", arm.name())), "{md}");
    }
    assert!(md.contains("2 steps of batch 2"), "{md}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(opts.out.join("ablation.json")).unwrap())
            .unwrap();
    assert_eq!(json["rows"].as_array().unwrap().len(), 5);
    assert_eq!(json["rows"][4]["arm"], "ema-semantic");
    assert_eq!(json["budget"]["steps"], 2);
    for name in [
        "loss-total",
        "loss-traj",
        "loss-score",
        "loss-rec",
        "metrics",
    ] {
        let png = opts.out.join(format!("{name}.png"));
        let img = image::open(&png).unwrap_or_else(|e| panic!("{}: {e}", png.display()));
        assert_eq!((img.width(), img.height()), ntr::report::PLOT_SIZE);
    }

    // the rerun trains nothing (checkpoints untouched) and scores the same
    let before = mtimes(&a);
    let b = ablate(&cfg, &opts).unwrap();
    assert!(
        b.runs.iter().all(|r| r.run.status == RunStatus::Skipped),
        "{:?}",
        b.runs
    );
    assert_eq!(mtimes(&b), before);
    for (x, y) in a.rows.iter().zip(&b.rows) {
        assert_eq!(
            (x.rfs, x.ade, x.pdms),
            (y.rfs, y.ade, y.pdms),
            "{}",
            x.arm.name()
        );
    }
    let log = std::fs::read_to_string(a.runs[0].run.run_dir.join("log.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 2);
}

#[test]
fn ctrl_c_stops_after_the_arm_and_a_rerun_resumes_it() {
    ntr::device::gpu();
    let cfg = tiny(2);
    let mut opts = options("stop", &[Arm::None, Arm::EmaRandom], 1);
    // a Ctrl-C that came before the first step: the arm saves at step 0 and stops
    opts.stop = Some(Arc::new(AtomicBool::new(true)));
    let a = ablate(&cfg, &opts).unwrap();
    assert!(a.interrupted && a.rows.is_empty() && a.files.is_empty());
    assert_eq!(a.runs.len(), 1, "nothing runs after the interrupted arm");
    assert_eq!(a.runs[0].run.status, RunStatus::Interrupted);
    assert!(!opts.out.join("ema-random").exists());
    assert!(!opts.out.join("ablation.md").exists());

    opts.stop = None;
    let b = ablate(&cfg, &opts).unwrap();
    assert_eq!(b.runs[0].run.status, RunStatus::Resumed { from_step: 0 });
    assert_eq!(b.runs[1].run.status, RunStatus::Trained);
    assert!(b.runs.iter().all(|r| r.run.steps_done == 2));
    assert_eq!(b.rows.len(), 2);
}

#[test]
fn seeds_spread_and_another_budget_is_an_error() {
    ntr::device::gpu();
    let opts = options("budget", &[Arm::None], 2);
    let a = ablate(&tiny(2), &opts).unwrap();
    assert_eq!(a.budget.seeds, [3, 4]);
    assert_eq!(a.rows.len(), 1);
    assert_eq!(a.rows[0].seeds, 2);
    assert!(
        a.rows[0].ade.std.is_some_and(|s| s.is_finite()),
        "{:?}",
        a.rows[0]
    );
    assert!(opts.out.join("none/seed-4/checkpoints").is_dir());
    let md = std::fs::read_to_string(opts.out.join("ablation.md")).unwrap();
    assert!(md.contains(" ± ") && md.contains("over seeds"), "{md}");

    let e = ablate(&tiny(3), &opts).unwrap_err().to_string();
    let dir = opts.out.join("none/seed-3");
    assert!(e.contains(&dir.display().to_string()), "{e}");
    assert!(e.contains("train.steps = 2 there, 3 asked"), "{e}");
}

#[test]
fn arms_take_their_own_seed_counts() {
    use ntr::ablate::parse_arms;
    let names = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    assert_eq!(
        parse_arms(&names(&["none:3", "frozen-random"]), 1).unwrap(),
        [(Arm::None, 3), (Arm::FrozenRandom, 1)]
    );
    assert_eq!(parse_arms(&[], 2).unwrap().len(), 5);
    let e = parse_arms(&names(&["none:x"]), 1).unwrap_err().to_string();
    assert!(e.contains("none:x"), "{e}");
    ntr::device::gpu();
    let mut opts = options("per-arm", &[], 1);
    opts.arms = vec![(Arm::None, 2), (Arm::EmaSemantic, 1)];
    let a = ablate(&tiny(2), &opts).unwrap();
    let seeds: Vec<(Arm, u64)> = a.runs.iter().map(|r| (r.run.arm, r.run.seed)).collect();
    assert_eq!(
        seeds,
        [(Arm::None, 3), (Arm::EmaSemantic, 3), (Arm::None, 4)],
        "seed-major"
    );
    assert_eq!((a.rows[0].seeds, a.rows[1].seeds), (2, 1));
    assert!(a.rows.iter().all(|r| r.min_ade.mean <= r.ade.mean + 1e-9));
    let md = std::fs::read_to_string(opts.out.join("ablation.md")).unwrap();
    assert!(md.contains("minADE@") && md.contains("| seeds |"), "{md}");
    assert!(opts.out.join("loss-min_ade.png").is_file());
}
