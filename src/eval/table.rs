//! The plain-text table `ntr eval` prints.
use super::{EvalReport, ScorerReport, SelectionReport};
use crate::model::SUBSCORES;
use std::fmt::Write;

/// One line per row (model, model+qp, the best proposals, constant-velocity, expert), the
/// scorer's AUC per sub-score and the selected indices, then the notes.
pub fn render(r: &EvalReport) -> String {
    let mut head: Vec<String> = vec![format!("{:<18}", "planner")];
    if let Some(row) = r.rows.first() {
        head.extend(
            row.ade
                .iter()
                .map(|(s, _)| format!("{:>8}", format!("ADE@{s}s"))),
        );
    }
    for h in [
        "ADE", "FDE", "RFS", "PDMS", "NC", "DAC", "DDC", "TTC", "EP", "C", "track",
    ] {
        head.push(format!("{h:>7}"));
    }
    let mut out = head.join(" ") + "\n";
    for row in &r.rows {
        let p = &row.pdm;
        let mut cells = vec![format!("{:<18}", row.name)];
        cells.extend(row.ade.iter().map(|(_, a)| format!("{a:>8.3}")));
        for v in [
            row.ade_all,
            row.fde,
            row.rfs,
            100.0 * p.pdms,
            p.nc,
            p.dac,
            p.ddc,
            p.ttc,
            p.ep,
            p.comfort,
            p.track_error,
        ] {
            cells.push(format!("{v:>7.3}"));
        }
        out += &(cells.join(" ") + "\n");
    }
    let _ = writeln!(
        out,
        "PDMS 0-100 (as NAVSIM reports it, on simulated courses; the JSON keeps 0-1), its sub-scores 0-1; ADE/FDE in m; RFS 0-10; track: simulated course vs drawn poses (m)"
    );
    out += &scorer_lines(&r.scorer, &r.selection);
    let _ = writeln!(
        out,
        "{} samples of {} ({}), {} poses at {} s; model inference {:.2} samples/s",
        r.samples, r.split, r.data, r.poses, r.pose_dt, r.samples_per_s
    );
    if r.rows.first().is_some_and(|row| row.rfs_samples == 0) {
        let _ = writeln!(out, "RFS: no rater trajectories in the data (shown as 0)");
    } else if r.rfs_truncated() {
        let _ = writeln!(
            out,
            "RFS truncated: the data reaches {} s, so it averages the horizons {:?} s only (official: 3 s and 5 s)",
            r.poses as f32 * r.pose_dt,
            r.rfs_horizons
        );
    }
    if let Some(c) = &r.refine {
        let _ = writeln!(
            out,
            "QP refinement: {} refined, {} infeasible, {} failed (raw trajectory kept)",
            c.refined, c.infeasible, c.failed
        );
        if let Some(w) = &c.first_reason {
            let _ = writeln!(out, "  first not refined: {w}");
        }
    }
    out
}

/// The scorer's AUC (and target share) per sub-score, and which proposals it selects.
pub fn scorer_lines(sc: &ScorerReport, sel: &SelectionReport) -> String {
    let mut out = String::new();
    let cells: Vec<String> = SUBSCORES
        .iter()
        .zip(&sc.auc)
        .zip(&sc.positive)
        .map(|((name, a), p)| match a {
            Some(a) => format!("{name} {a:.2} ({:.0}%)", 100.0 * p),
            None => format!("{name} - ({:.0}%)", 100.0 * p),
        })
        .collect();
    let _ = writeln!(
        out,
        "scorer AUC per sub-score over {} proposals (share of targets >= 0.5): {}",
        sc.proposals,
        cells.join(", ")
    );
    let top: Vec<String> = sel
        .top(3)
        .iter()
        .map(|(i, f)| format!("#{i} {:.0}%", 100.0 * f))
        .collect();
    let _ = writeln!(
        out,
        "selected: {} of {} proposal indices; most selected {}",
        sel.distinct,
        sel.counts.len(),
        top.join(", ")
    );
    let r = &sel.reach;
    let _ = writeln!(
        out,
        "reach of PDMS selection (true scores): {:.1} proposals share the max PDMS on average, \
         {:.2} m from the expert on average (ADE, a perfect scorer choosing among them at \
         random); {:.0}% of samples have no proposal above 0; {:.0}% have a proposal nearer the \
         expert than constant velocity, best PDMS among those {:.3} (among all {:.3})",
        r.max_pdms_ties,
        r.tie_ade,
        100.0 * r.zero_share,
        100.0 * r.near_share,
        r.near_max_pdms,
        r.max_pdms
    );
    if !sel.imitation_sweep.is_empty() {
        let points: Vec<String> = sel
            .imitation_sweep
            .iter()
            .map(|p| format!("{} {:.2} m / {:.1}", p.weight, p.ade, 100.0 * p.pdms))
            .collect();
        let _ = writeln!(
            out,
            "selection by imitation weight w_im (ADE / PDMS): {}",
            points.join(", ")
        );
    }
    out
}
