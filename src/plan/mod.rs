//! `ntr plan`: a checkpoint's planner over every sample of a log, written back into a copy
//! of the log (every input record copied through) as Foxglove topics at the sample times:
//! the selected trajectory, every proposal coloured by its score, and the scores as JSON.
mod copy;
mod infer;
pub mod topics;

pub use copy::CopyCounts;
pub use infer::SamplePlan;

use crate::data::loader::make_batch;
use crate::data::mcap::{open_samples, PoseFrame};
use crate::eval::load_planner;
use crate::model::data;
use crate::{Error, Result};
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Clone, Debug, PartialEq)]
pub struct PlanSummary {
    pub out: PathBuf,
    pub samples: usize,
    pub copied: CopyCounts,
}

/// `in.mcap` -> `in.plan.mcap`.
pub fn default_out(input: &Path) -> PathBuf {
    input.with_extension("plan.mcap")
}

/// Plan every sample of `input` (log-time order, batches of `batch`) with the checkpoint's
/// planner, in memory; also the frame the log's ego pose comes in (`ego` when it names none).
pub fn plan_samples(
    ck_path: &Path,
    input: &Path,
    batch: usize,
    bar: &indicatif::ProgressBar,
) -> Result<(Vec<SamplePlan>, PoseFrame)> {
    let (cfg, model) = load_planner(ck_path)?;
    let lc = data::loader_config(&cfg, batch.max(1), false);
    let origin = input.display().to_string();
    let mut plans = Vec::new();
    let mut pending = Vec::with_capacity(lc.batch_size);
    let mut stream = open_samples(input, &data::read_options(&cfg))?;
    let mut samples = stream.by_ref().peekable();
    while let Some(s) = samples.next() {
        let s = s?;
        cfg.model.check_fits(&s, &origin)?;
        pending.push(Arc::new(s));
        if pending.len() == lc.batch_size || samples.peek().is_none() {
            let hb = make_batch(std::mem::take(&mut pending), &lc)?;
            plans.extend(infer::plan_batch(&model, &hb)?);
            bar.set_position(plans.len() as u64);
        }
    }
    if plans.is_empty() {
        return Err(Error::Data(format!("{origin}: no samples to plan")));
    }
    let frame = stream.report().pose_frames.values().next().cloned();
    Ok((plans, frame.unwrap_or_else(|| PoseFrame::Ego("ego".into()))))
}

/// Plan `input` and write `out` (default `default_out`): the log with the `topics` added.
pub fn plan_log(
    ck_path: &Path,
    input: &Path,
    out: Option<&Path>,
    batch: usize,
) -> Result<PlanSummary> {
    let out = out.map_or_else(|| default_out(input), Path::to_path_buf);
    if !input.is_file() {
        return Err(Error::Data(format!(
            "{}: not an MCAP file",
            input.display()
        )));
    }
    if out.canonicalize().ok() == input.canonicalize().ok() {
        return Err(Error::Data(format!(
            "{}: the output would replace the log",
            out.display()
        )));
    }
    let bar = crate::progress::bar(None, "plan samples");
    let (plans, frame) = plan_samples(ck_path, input, batch, &bar)?;
    bar.set_message(format!("writing {}", out.display()));
    let mut added = Vec::with_capacity(plans.len() * 3);
    for p in &plans {
        added.extend(topics::messages(p, &frame)?);
    }
    let bytes = std::fs::read(input).map_err(Error::io(input))?;
    let copied = copy::copy_with(input, &bytes, &out, &topics::channels(), &added)?;
    bar.finish_and_clear();
    Ok(PlanSummary {
        out,
        samples: plans.len(),
        copied,
    })
}
