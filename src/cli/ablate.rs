//! `ntr ablate`: the arms and seeds from the flags, then `ntr::ablate::ablate`.
use ntr::ablate::{ablate, parse_arms, render, AblateOptions, RunStatus};
use ntr::model::Config;
use ntr::Result;
use std::path::PathBuf;

#[derive(clap::Args, Debug, Clone)]
pub struct AblateArgs {
    /// A preset (`small`, `vit-s14`) or a TOML file; its arm and seed are set per run.
    #[arg(long, default_value = "small")]
    pub config: String,
    /// Optimizer steps per arm and seed (overrides the config).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Seeds per arm (train.seed, train.seed + 1, ...) where `--arms` gives no count.
    #[arg(long, default_value_t = 1)]
    pub seeds: usize,
    /// Data directory with train/val/test splits (default: the config's, else the embedded dataset).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Output directory: one run directory per arm and seed, the table and the plots.
    #[arg(long, default_value = "runs/ablate")]
    pub out: PathBuf,
    /// Comma-separated arms, each with an optional seed count (`none:3,frozen-random`;
    /// default: all five in the paper's order, `--seeds` each).
    #[arg(long, value_delimiter = ',')]
    pub arms: Vec<String>,
    /// Split folder the finished arms are evaluated on.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Inference batch size of the evaluation and the token diagnostics.
    #[arg(long, default_value_t = 8)]
    pub eval_batch: usize,
    /// Token diagnostics on at most this many samples of the split (default: all).
    #[arg(long)]
    pub token_samples: Option<usize>,
}

/// `ntr ablate`.
pub fn run(args: &AblateArgs) -> Result<i32> {
    let mut cfg = Config::load(&args.config)?;
    if let Some(s) = args.steps {
        cfg.train.steps = s;
    }
    cfg.validate()?;
    let arms = parse_arms(&args.arms, args.seeds)?;
    // Ctrl-C: the current arm finishes its step and saves; a second Ctrl-C kills as usual
    let stop = super::stop_on_ctrl_c(
        "saving a checkpoint after this step; rerun the same command to continue",
    );
    let opts = AblateOptions {
        config_name: args.config.clone(),
        data: args.data.clone(),
        out: args.out.clone(),
        arms,
        split: args.split.clone(),
        eval_batch: args.eval_batch,
        token_samples: args.token_samples,
        progress: !ntr::device::DeviceOptions::from_env().quiet,
        stop: Some(stop),
    };
    let a = ablate(&cfg, &opts)?;
    if a.interrupted {
        let last = a
            .runs
            .last()
            .map(|r| r.run.run_dir.display().to_string())
            .unwrap_or_default();
        println!("ablate: interrupted in {last}; rerun the same command to continue");
        return Ok(130);
    }
    print!("{}", render(&a));
    for r in &a.runs {
        let what = match &r.run.status {
            RunStatus::Trained => "trained".to_string(),
            RunStatus::Resumed { from_step } => format!("resumed from step {from_step}"),
            RunStatus::Skipped => "already trained".to_string(),
            RunStatus::Interrupted => "interrupted".to_string(),
        };
        println!(
            "{} seed {}: {what}, {}",
            r.run.arm.name(),
            r.run.seed,
            r.run.run_dir.display()
        );
    }
    let files: Vec<String> = a.files.iter().map(|f| f.display().to_string()).collect();
    println!("wrote {}", files.join(", "));
    Ok(0)
}
