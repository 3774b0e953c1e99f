//! `ntr plan`: a checkpoint's plans written into a copy of an MCAP log.
use ntr::plan::plan_log;
use ntr::plan::topics;
use ntr::Result;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct PlanArgs {
    /// Training checkpoint (`step-*.safetensors` of `ntr train`).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The log: an MCAP file of `ntr gen-data`, or a nuScenes-style one `ntr data-info` reads.
    #[arg(long)]
    pub mcap: PathBuf,
    /// Output MCAP [default: the log with `.plan.mcap`].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Inference batch size.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
}

/// `ntr plan`: plan the log, print a one-line summary.
pub fn run(args: &PlanArgs) -> Result<i32> {
    let s = plan_log(
        &args.checkpoint,
        &args.mcap,
        args.out.as_deref(),
        args.batch,
    )?;
    let c = &s.copied;
    println!(
        "planned {} samples: {} messages copied, {} added on {}, {}, {} -> {}",
        s.samples,
        c.messages,
        c.added,
        topics::SELECTED,
        topics::PROPOSALS,
        topics::SCORES,
        s.out.display()
    );
    Ok(0)
}
