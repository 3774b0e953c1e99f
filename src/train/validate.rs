//! Validation during training: `eval`'s evaluation of the eval-mode planner over the first
//! `val_samples` samples of the val split (all with 0): the selected proposal and the best
//! proposal against the expert, the selected proposal's PDMS and the scorer's AUC per
//! sub-score, one JSON line in the run's log.
use crate::data::loader::Loader;
use crate::eval::Evaluation;
use crate::model::{Model, SUBSCORES};
use crate::Result;
use serde_json::{json, Value};

/// Evaluate `model` on up to `max_samples` samples of `loader` (0: all).
pub fn validate(model: &Model, loader: &Loader, max_samples: usize) -> Result<Evaluation> {
    let mut ev = Evaluation::new(&model.cfg, false);
    for hb in loader.epoch(0) {
        ev.add(model, &hb?)?;
        if max_samples > 0 && ev.samples >= max_samples {
            break;
        }
    }
    Ok(ev)
}

/// The log line of a validation at `step`.
pub fn log_line(ev: &Evaluation, step: usize) -> Value {
    let r = ev.report("", "", "val");
    let model = r.row("model").expect("model row");
    let best = r.row("min-ADE proposal").expect("min-ADE row");
    let top = r.row("max-PDMS proposal").expect("max-PDMS row");
    let mut line = json!({
        "kind": "val", "step": step, "samples": r.samples,
        "ade": model.ade_all, "fde": model.fde, "min_ade": best.ade_all,
        "max_pdms_ade": top.ade_all, "max_pdms": top.pdm.pdms,
        "max_pdms_ties": r.selection.reach.max_pdms_ties,
        "pdms": model.pdm.pdms, "selected_distinct": r.selection.distinct,
    });
    for (n, a) in SUBSCORES.iter().zip(&r.scorer.auc) {
        line[format!("auc_{n}")] = json!(a);
    }
    line
}
