//! `ntr train`: the config with the flags' overrides, then `ntr::train::run::train`.
use ntr::model::{Arm, Config};
use ntr::train::run::{train, RunOptions};
use ntr::Result;
use std::path::PathBuf;

#[derive(clap::Args, Debug, Clone)]
pub struct TrainArgs {
    /// A preset (`small`, `vit-s14`) or a TOML file.
    #[arg(long, default_value = "small")]
    pub config: String,
    /// Data directory with train/val splits (default: the config's, else the embedded dataset).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Run directory (default runs/<arm>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue from the newest checkpoint in the run directory.
    #[arg(long)]
    pub resume: bool,
    /// Total optimizer steps (overrides the config).
    #[arg(long)]
    pub steps: Option<usize>,
    /// none, frozen-random, frozen-semantic, ema-random or ema-semantic (overrides the config).
    #[arg(long)]
    pub arm: Option<String>,
    /// Samples per batch (overrides the config).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Seed (overrides the config).
    #[arg(long)]
    pub seed: Option<u64>,
}

/// `ntr train`.
pub fn run(args: &TrainArgs) -> Result<i32> {
    let mut cfg = Config::load(&args.config)?;
    if let Some(a) = &args.arm {
        cfg.train.arm = Arm::parse(a)?;
    }
    if let Some(s) = args.steps {
        cfg.train.steps = s;
    }
    if let Some(b) = args.batch {
        cfg.train.batch_size = b;
    }
    if let Some(s) = args.seed {
        cfg.train.seed = s;
    }
    cfg.validate()?;
    let run_dir = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs").join(cfg.train.arm.name()));
    // Ctrl-C: finish the step, save, exit 0 (a second Ctrl-C kills as usual)
    let stop = super::stop_on_ctrl_c("saving a checkpoint after this step");
    let opts = RunOptions {
        data: args.data.clone(),
        resume: args.resume,
        progress: true,
        stop: Some(stop),
        ..RunOptions::default()
    };
    let s = train(&cfg, &run_dir, &opts)?;
    println!(
        "train: {} steps of {} ({}) in {}; checkpoint {}",
        s.steps_done,
        cfg.train.steps,
        cfg.train.arm.name(),
        run_dir.display(),
        s.checkpoint
            .map_or("none".into(), |p| p.display().to_string())
    );
    Ok(0)
}
