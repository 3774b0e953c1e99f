//! `ntr diagnose`: scene-token diagnostics and pictures of a checkpoint on a split.
use super::eval::CheckpointSplit;
use ntr::diagnose::{default_out, diagnose, render};
use ntr::{Error, Result};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct DiagnoseArgs {
    #[command(flatten)]
    pub on: CheckpointSplit,
    /// Output folder (default: `diagnose/` in the checkpoint's run directory when the
    /// checkpoint is in `<run>/checkpoints/`, else `./diagnose`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Samples (the split's first) to draw attention and top-down pictures of.
    #[arg(long, default_value_t = 2)]
    pub samples: usize,
    /// Inference batch size.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Token statistics over at most this many samples (default: the whole split).
    #[arg(long)]
    pub max_samples: Option<usize>,
}

/// `ntr diagnose`: print the token table, write `diagnose.json` and the pictures.
pub fn run(args: &DiagnoseArgs) -> Result<i32> {
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| default_out(&args.on.checkpoint));
    std::fs::create_dir_all(&out).map_err(Error::io(&out))?;
    let report = diagnose(
        &args.on.checkpoint,
        args.on.data.as_deref(),
        &args.on.split,
        args.batch,
        args.max_samples,
        Some((args.samples, &out)),
    )?;
    print!("{}", render(&report.tokens, report.scene_tokens));
    let json = serde_json::to_string_pretty(&report)
        .map_err(|e| Error::Misuse(format!("diagnose report: {e}")))?;
    let path = out.join("diagnose.json");
    ntr::checkpoint::write_atomic(&path, json.as_bytes())?;
    println!(
        "{} samples of {} ({}); pictures of {} in {}; report: {}",
        report.tokens.samples,
        report.split,
        report.data,
        report.pictures.len(),
        out.display(),
        path.display()
    );
    Ok(0)
}
