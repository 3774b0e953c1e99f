//! `ntr eval`: a checkpoint on a split, the table printed and the JSON report written.
use ntr::eval::{evaluate, render};
use ntr::{Error, Result};
use std::path::PathBuf;

/// A training checkpoint and the split it runs on: the arguments `eval` and `diagnose` share.
#[derive(clap::Args, Clone, Debug)]
pub struct CheckpointSplit {
    /// Training checkpoint (`step-*.safetensors` of `ntr train`).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Dataset root (default: the checkpoint config's data, else the embedded dataset).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Split folder under the data root.
    #[arg(long, default_value = "test")]
    pub split: String,
}

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    #[command(flatten)]
    pub on: CheckpointSplit,
    /// Refine the selected trajectory with the comfort QP and report before and after.
    #[arg(long)]
    pub refine: bool,
    /// Inference batch size.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Evaluate at most this many samples (the split's first; default: the whole split).
    #[arg(long)]
    pub max_samples: Option<usize>,
    /// Where to write the JSON report.
    #[arg(long, default_value = "report.json")]
    pub out: PathBuf,
}

/// `ntr eval`: evaluate, print the table, write the JSON report.
pub fn run(args: &EvalArgs) -> Result<i32> {
    let report = evaluate(
        &args.on.checkpoint,
        args.on.data.as_deref(),
        &args.on.split,
        args.refine,
        args.batch,
        args.max_samples,
    )?;
    print!("{}", render(&report));
    let json = serde_json::to_string_pretty(&report)
        .map_err(|e| Error::Misuse(format!("eval report: {e}")))?;
    ntr::checkpoint::write_atomic(&args.out, json.as_bytes())?;
    println!("report: {}", args.out.display());
    Ok(0)
}
