//! `ntr ablate`: the paper's core ablation (Table 4) on this engine. The arms train one after
//! another with the same config, data and budget, for seeds `train.seed + 0..K`, each in
//! `OUT/<arm>/seed-<s>/` through `train::run::train`; a rerun skips finished arms and resumes
//! partial ones. Every finished arm is then evaluated on a split (RFS, ADE at the last whole
//! second, PDMS: `eval::evaluate`) with the scene-token diagnostics
//! (`diagnose::token_diagnostics`), and the table, its JSON and the plots go to OUT.
mod runs;
mod table;

pub use runs::{run_arm, ArmRun, RunStatus};
pub use table::{render, ArmRow, Stat};

use crate::checkpoint::write_atomic;
use crate::model::data::data_root;
use crate::model::{Arm, Config};
use crate::train::run::RunOptions;
use crate::{Error, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// How an ablation is driven (the CLI and tests).
#[derive(Clone, Debug)]
pub struct AblateOptions {
    /// How the config was named (for the table's budget line).
    pub config_name: String,
    pub data: Option<PathBuf>,
    pub out: PathBuf,
    /// The arms in table order, each with its number of seeds.
    pub arms: Vec<(Arm, usize)>,
    pub split: String,
    pub eval_batch: usize,
    pub token_samples: Option<usize>,
    pub progress: bool,
    /// Ctrl-C: the current arm saves and stops; nothing after it runs.
    pub stop: Option<Arc<AtomicBool>>,
}

/// One finished run's scores on the split.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SeedMetrics {
    pub rfs: f64,
    /// ADE at `Budget::ade_horizon_s` of the selected proposal, and of the proposal closest
    /// to the expert (what a perfect selection would reach).
    pub ade: f64,
    pub min_ade: f64,
    /// 0-100, as NAVSIM reports it.
    pub pdms: f64,
    pub effective_rank: f64,
    pub similarity: f64,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct Budget {
    pub config: String,
    pub steps: usize,
    pub batch: usize,
    pub data: String,
    /// The seeds of the arm with the most (each arm takes the first of them).
    pub seeds: Vec<u64>,
    pub split: String,
    pub eval_samples: usize,
    pub rfs_samples: usize,
    pub pdm_samples: usize,
    pub rfs_horizons: Vec<f32>,
    pub ade_horizon_s: f32,
    pub token_samples: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct SeedResult {
    #[serde(flatten)]
    pub run: ArmRun,
    pub metrics: Option<SeedMetrics>,
}

#[derive(Clone, Debug, Serialize)]
pub struct Ablation {
    pub budget: Budget,
    pub runs: Vec<SeedResult>,
    pub rows: Vec<ArmRow>,
    /// Ctrl-C stopped an arm: nothing was evaluated or written.
    pub interrupted: bool,
    /// The table (`ablation.md`, `ablation.json`) and the plots written.
    pub files: Vec<PathBuf>,
}

/// Training-log curves plotted, one PNG each: the loss terms, then the selected and the
/// best proposal's ADE on the training batches.
pub const LOSS_KEYS: [&str; 6] = ["total", "traj", "score", "rec", "selected_ade", "min_ade"];

fn say(opts: &AblateOptions, msg: String) {
    if opts.progress {
        eprintln!("ablate: {msg}");
    }
}

/// Train, evaluate and tabulate the arms of `opts` with `cfg`'s model, data and budget.
pub fn ablate(cfg: &Config, opts: &AblateOptions) -> Result<Ablation> {
    if opts.arms.is_empty() || opts.arms.iter().any(|a| a.1 == 0) {
        return Err(Error::Config(
            "ablate: needs at least one arm and one seed per arm".into(),
        ));
    }
    let mut cfg = cfg.clone();
    let root = data_root(&cfg, opts.data.as_deref())?;
    // the data is part of what a run directory must match
    cfg.train.data = Some(root.display().to_string());
    let most = opts.arms.iter().map(|a| a.1).max().unwrap_or(1);
    let seeds: Vec<u64> = (0..most as u64).map(|k| cfg.train.seed + k).collect();
    let mut budget = Budget {
        config: opts.config_name.clone(),
        steps: cfg.train.steps,
        batch: cfg.train.batch_size,
        data: root.display().to_string(),
        seeds: seeds.clone(),
        split: opts.split.clone(),
        ..Budget::default()
    };
    let train_opts = RunOptions {
        progress: opts.progress,
        stop: opts.stop.clone(),
        ..RunOptions::default()
    };
    let total: usize = opts.arms.iter().map(|a| a.1).sum();
    let mut trained = vec![];
    // seed-major: every arm's first seed before any second one
    for (k, &seed) in seeds.iter().enumerate() {
        for &(arm, n) in &opts.arms {
            if k >= n {
                continue;
            }
            let mut c = cfg.clone();
            c.train.arm = arm;
            c.train.seed = seed;
            let dir = opts.out.join(arm.name()).join(format!("seed-{seed}"));
            say(
                opts,
                format!(
                    "[{}/{total}] {} seed {seed} in {}",
                    trained.len() + 1,
                    arm.name(),
                    dir.display()
                ),
            );
            let run = run_arm(&c, &dir, &train_opts)?;
            if run.status == RunStatus::Skipped {
                say(
                    opts,
                    format!(
                        "{} already has its step-{} checkpoint: skipped",
                        dir.display(),
                        run.steps_done
                    ),
                );
            }
            let stopped = run.status == RunStatus::Interrupted;
            trained.push(run);
            if stopped || opts.stop.as_ref().is_some_and(|s| s.load(Ordering::SeqCst)) {
                let runs = trained
                    .into_iter()
                    .map(|run| SeedResult { run, metrics: None })
                    .collect();
                return Ok(Ablation {
                    budget,
                    runs,
                    rows: vec![],
                    interrupted: true,
                    files: vec![],
                });
            }
        }
    }
    let mut runs = vec![];
    let mut per_seed = vec![];
    for run in trained {
        let ck = run.checkpoint.clone().ok_or_else(|| {
            Error::Checkpoint(format!(
                "ablate: {} has no checkpoint",
                run.run_dir.display()
            ))
        })?;
        say(
            opts,
            format!("evaluating {} on {}", ck.display(), opts.split),
        );
        let m = measure(&ck, &root, opts, &mut budget)?;
        per_seed.push((run.arm, m, run.train_wall_s));
        runs.push(SeedResult {
            run,
            metrics: Some(m),
        });
    }
    let arms: Vec<Arm> = opts.arms.iter().map(|a| a.0).collect();
    let rows = table::rows(&arms, &per_seed);
    let mut a = Ablation {
        budget,
        runs,
        rows,
        interrupted: false,
        files: vec![],
    };
    a.files = write_outputs(&a, &opts.out)?;
    Ok(a)
}

/// Scores of one checkpoint on the split; fills the budget's sample counts and horizons.
fn measure(
    ck: &Path,
    root: &Path,
    opts: &AblateOptions,
    budget: &mut Budget,
) -> Result<SeedMetrics> {
    let r = crate::eval::evaluate(ck, Some(root), &opts.split, false, opts.eval_batch, None)?;
    let m = r
        .row("model")
        .ok_or_else(|| Error::Data(format!("{}: eval has no model row", ck.display())))?;
    // ADE at the last whole second; all poses when the horizon is under a second
    let at_horizon = |row: &crate::eval::Row| {
        row.ade
            .last()
            .map(|&(s, a)| (s, a))
            .unwrap_or((r.poses as f32 * r.pose_dt, row.ade_all))
    };
    let (horizon, ade) = at_horizon(m);
    let min_ade = r
        .row("min-ADE proposal")
        .map_or(f64::NAN, |b| at_horizon(b).1);
    let t = crate::diagnose::token_diagnostics(
        ck,
        Some(root),
        &opts.split,
        opts.eval_batch,
        opts.token_samples,
    )?;
    budget.eval_samples = r.samples;
    budget.rfs_samples = m.rfs_samples;
    budget.pdm_samples = m.pdm_samples;
    budget.rfs_horizons = r.rfs_horizons.clone();
    budget.ade_horizon_s = horizon;
    budget.token_samples = t.samples;
    Ok(SeedMetrics {
        rfs: m.rfs,
        ade,
        min_ade,
        pdms: 100.0 * m.pdm.pdms,
        effective_rank: t.mean.effective_rank,
        similarity: t.mean.similarity,
    })
}

/// `ablation.md`, `ablation.json`, `loss-<term>.png` and `metrics.png` in `out`.
fn write_outputs(a: &Ablation, out: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out)?;
    let md = out.join("ablation.md");
    write_atomic(&md, render(a).as_bytes())?;
    let json = out.join("ablation.json");
    let text = serde_json::to_string_pretty(a)
        .map_err(|e| Error::Misuse(format!("ablation json: {e}")))?;
    write_atomic(&json, text.as_bytes())?;
    let mut files = vec![md, json];
    let several = a.rows.iter().any(|r| r.seeds > 1);
    let labels: Vec<(String, PathBuf)> = a
        .runs
        .iter()
        .map(|r| {
            let label = if several {
                format!("{} s{}", r.run.arm.name(), r.run.seed)
            } else {
                r.run.arm.name().to_string()
            };
            (label, r.run.run_dir.join("log.jsonl"))
        })
        .collect();
    let logs: Vec<(&str, &Path)> = labels
        .iter()
        .map(|(l, p)| (l.as_str(), p.as_path()))
        .collect();
    for key in LOSS_KEYS {
        let png = out.join(format!("loss-{key}.png"));
        crate::report::loss_curves(&logs, &[key], &png)?;
        files.push(png);
    }
    let names: Vec<&str> = a.rows.iter().map(|r| r.arm.name()).collect();
    let ade = format!("ADE@{}s", a.budget.ade_horizon_s);
    let min_ade = format!("minADE@{}s", a.budget.ade_horizon_s);
    let metrics = [
        "RFS",
        ade.as_str(),
        min_ade.as_str(),
        "PDMS",
        "eff. rank",
        "similarity",
    ];
    let values: Vec<Vec<f64>> = a
        .rows
        .iter()
        .map(|r| {
            vec![
                r.rfs.mean,
                r.ade.mean,
                r.min_ade.mean,
                r.pdms.mean,
                r.effective_rank.mean,
                r.similarity.mean,
            ]
        })
        .collect();
    let png = out.join("metrics.png");
    crate::report::metric_bars(&names, &metrics, &values, &png)?;
    files.push(png);
    Ok(files)
}

/// `--arms` entries `arm[:seeds]` (default: all five arms), `seeds` where no count is given.
pub fn parse_arms(names: &[String], seeds: usize) -> Result<Vec<(Arm, usize)>> {
    let mut arms: Vec<(Arm, usize)> = vec![];
    for entry in names {
        let (name, count) = match entry.trim().split_once(':') {
            Some((n, c)) => (
                n,
                c.parse::<usize>().map_err(|_| {
                    Error::Config(format!(
                        "ablate --arms: {entry}: the seed count after ':' must be a number"
                    ))
                })?,
            ),
            None => (entry.trim(), seeds),
        };
        let arm = Arm::parse(name)?;
        if arms.iter().any(|a| a.0 == arm) {
            return Err(Error::Config(format!(
                "ablate --arms: {name} is listed twice"
            )));
        }
        arms.push((arm, count));
    }
    if arms.is_empty() {
        arms = Arm::ALL.iter().map(|&a| (a, seeds)).collect();
    }
    Ok(arms)
}
