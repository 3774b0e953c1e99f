//! One arm and seed of the ablation in its own run directory: trained, resumed from its
//! newest checkpoint, or skipped when its final checkpoint exists. A directory trained with
//! another config or budget is an error naming it and the keys that differ.
use crate::checkpoint::{write_atomic, Checkpoint};
use crate::model::saved;
use crate::model::{Arm, Config};
use crate::train::run::{latest_checkpoint, train, RunOptions};
use crate::{Error, Result};
use serde::Serialize;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What this invocation did to a run directory.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum RunStatus {
    Trained,
    Resumed {
        from_step: usize,
    },
    /// The final checkpoint was already there: nothing trained.
    Skipped,
    /// Ctrl-C: saved at `steps_done`; a rerun continues.
    Interrupted,
}

#[derive(Clone, Debug, Serialize)]
pub struct ArmRun {
    pub arm: Arm,
    pub seed: u64,
    pub run_dir: PathBuf,
    pub status: RunStatus,
    pub steps_done: usize,
    /// Training wall time summed over every invocation that trained this directory.
    pub train_wall_s: f64,
    pub checkpoint: Option<PathBuf>,
}

/// Training wall time kept beside the run (seconds, summed over invocations).
const WALL_FILE: &str = "ablate-wall.json";

/// The dotted keys whose values differ between two configs.
fn differing_keys(a: &Config, b: &Config) -> Vec<String> {
    fn walk(prefix: &str, a: &Value, b: &Value, out: &mut Vec<String>) {
        match (a, b) {
            (Value::Object(x), Value::Object(y)) => {
                let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
                keys.sort();
                keys.dedup();
                for k in keys {
                    let (va, vb) = (x.get(k), y.get(k));
                    let path = format!("{prefix}{}{k}", if prefix.is_empty() { "" } else { "." });
                    walk(
                        &path,
                        va.unwrap_or(&Value::Null),
                        vb.unwrap_or(&Value::Null),
                        out,
                    );
                }
            }
            _ if a != b => out.push(format!("{prefix} = {a} there, {b} asked")),
            _ => {}
        }
    }
    let json = |c: &Config| serde_json::to_value(c).expect("config serialises");
    let mut out = vec![];
    walk("", &json(a), &json(b), &mut out);
    out
}

/// The config a run directory was trained with: its newest checkpoint's, else its
/// `config.toml` (a run stopped before its first checkpoint).
fn stored_config(run_dir: &Path, ck: Option<&Path>) -> Result<Option<Config>> {
    if let Some(p) = ck {
        return saved::config_of(&Checkpoint::load(p)?).map(Some);
    }
    let toml = run_dir.join("config.toml");
    match std::fs::read_to_string(&toml) {
        Ok(text) => Config::from_toml(&text, &toml.display().to_string()).map(Some),
        Err(_) => Ok(None),
    }
}

fn step_of(ck: &Path) -> Option<usize> {
    let name = ck.file_name()?.to_str()?;
    name.strip_prefix("step-")?
        .strip_suffix(".safetensors")?
        .parse()
        .ok()
}

/// Drop log lines past `step` (steps trained after the checkpoint a resume starts from), so
/// the log has each step once.
fn trim_log(run_dir: &Path, step: usize) -> Result<()> {
    let path = run_dir.join("log.jsonl");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| s as usize <= step)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    write_atomic(&path, kept.as_bytes())
}

fn read_wall(run_dir: &Path) -> f64 {
    std::fs::read_to_string(run_dir.join(WALL_FILE))
        .ok()
        .and_then(|t| serde_json::from_str::<Value>(&t).ok())
        .and_then(|v| v["train_s"].as_f64())
        .unwrap_or(0.0)
}

/// Train (or resume, or skip) `cfg` — whose arm and seed are set — in `run_dir`.
pub fn run_arm(cfg: &Config, run_dir: &Path, opts: &RunOptions) -> Result<ArmRun> {
    let total = cfg.train.steps;
    let ck = latest_checkpoint(run_dir);
    if let Some(stored) = stored_config(run_dir, ck.as_deref())? {
        let diff = differing_keys(&stored, cfg);
        if !diff.is_empty() {
            return Err(Error::Config(format!(
                "ablate: {} was trained with another config or budget ({}); use another --out or remove it",
                run_dir.display(),
                diff.join(", ")
            )));
        }
    }
    let done = ck.as_deref().and_then(step_of);
    let mut run = ArmRun {
        arm: cfg.train.arm,
        seed: cfg.train.seed,
        run_dir: run_dir.to_path_buf(),
        status: RunStatus::Skipped,
        steps_done: done.unwrap_or(0),
        train_wall_s: read_wall(run_dir),
        checkpoint: ck.clone(),
    };
    if done == Some(total) {
        return Ok(run);
    }
    run.status = match done {
        Some(from_step) => {
            trim_log(run_dir, from_step)?;
            RunStatus::Resumed { from_step }
        }
        None => {
            // nothing to resume: a log or time left by a run without checkpoint is stale
            let _ = std::fs::remove_file(run_dir.join("log.jsonl"));
            run.train_wall_s = 0.0;
            RunStatus::Trained
        }
    };
    let t0 = Instant::now();
    let opts = RunOptions {
        resume: done.is_some(),
        ..opts.clone()
    };
    let result = train(cfg, run_dir, &opts);
    run.train_wall_s += t0.elapsed().as_secs_f64();
    std::fs::create_dir_all(run_dir)?;
    let wall = serde_json::json!({ "train_s": run.train_wall_s }).to_string();
    write_atomic(&run_dir.join(WALL_FILE), wall.as_bytes())?;
    let s = result?;
    if s.interrupted {
        run.status = RunStatus::Interrupted;
    }
    run.steps_done = s.steps_done;
    run.checkpoint = s.checkpoint;
    Ok(run)
}
