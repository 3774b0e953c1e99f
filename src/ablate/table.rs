//! The ablation table (the paper's Table 4 with the token diagnostics): one row per arm, the
//! mean over seeds and, with more than one seed, the sample standard deviation.
use super::{Ablation, SeedMetrics};
use crate::model::Arm;
use serde::Serialize;
use std::fmt::Write;

/// Mean over seeds; `std` (n - 1) when there are at least two.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Stat {
    pub mean: f64,
    pub std: Option<f64>,
}

impl Stat {
    pub fn of(values: &[f64]) -> Stat {
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let std = (values.len() > 1)
            .then(|| (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt());
        Stat { mean, std }
    }

    fn cell(&self, digits: usize) -> String {
        match self.std {
            Some(s) => format!("{:.*} ± {:.*}", digits, self.mean, digits, s),
            None => format!("{:.*}", digits, self.mean),
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct ArmRow {
    pub arm: Arm,
    pub seeds: usize,
    pub rfs: Stat,
    pub ade: Stat,
    pub min_ade: Stat,
    pub pdms: Stat,
    pub effective_rank: Stat,
    pub similarity: Stat,
    /// Training wall time per seed (mean over seeds, summed over invocations).
    pub train_wall_s: Stat,
}

/// Rows of `arms` (in that order) from the per-seed metrics.
pub fn rows(arms: &[Arm], per_seed: &[(Arm, SeedMetrics, f64)]) -> Vec<ArmRow> {
    arms.iter()
        .filter_map(|&arm| {
            let mine: Vec<&(Arm, SeedMetrics, f64)> =
                per_seed.iter().filter(|r| r.0 == arm).collect();
            if mine.is_empty() {
                return None;
            }
            let stat = |f: &dyn Fn(&SeedMetrics) -> f64| {
                Stat::of(&mine.iter().map(|r| f(&r.1)).collect::<Vec<_>>())
            };
            Some(ArmRow {
                arm,
                seeds: mine.len(),
                rfs: stat(&|m| m.rfs),
                ade: stat(&|m| m.ade),
                min_ade: stat(&|m| m.min_ade),
                pdms: stat(&|m| m.pdms),
                effective_rank: stat(&|m| m.effective_rank),
                similarity: stat(&|m| m.similarity),
                train_wall_s: Stat::of(&mine.iter().map(|r| r.2).collect::<Vec<_>>()),
            })
        })
        .collect()
}

/// Markdown: the budget, then the table.
pub fn render(a: &Ablation) -> String {
    let b = &a.budget;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "Budget: {} steps of batch {} per arm and seed (config `{}`), seeds {:?}, data `{}`.",
        b.steps, b.batch, b.config, b.seeds, b.data
    );
    let _ = writeln!(
        out,
        "Evaluated on `{}`: {} samples (RFS on {}, PDMS on {}); token diagnostics on {} samples.",
        b.split, b.eval_samples, b.rfs_samples, b.pdm_samples, b.token_samples
    );
    let _ = writeln!(out);
    let spread = if a.rows.iter().any(|r| r.seeds > 1) {
        " (mean ± std over seeds)"
    } else {
        ""
    };
    let h = fmt_s(b.ade_horizon_s);
    let _ = writeln!(
        out,
        "| arm{spread} | seeds | RFS ↑ | ADE@{h}s ↓ | minADE@{h}s ↓ | PDMS ↑ | eff. rank ↑ | similarity ↓ | train wall |"
    );
    let _ = writeln!(out, "|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    for r in &a.rows {
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            r.arm.name(),
            r.seeds,
            r.rfs.cell(3),
            r.ade.cell(3),
            r.min_ade.cell(3),
            r.pdms.cell(1),
            r.effective_rank.cell(2),
            r.similarity.cell(3),
            wall(r.train_wall_s.mean)
        );
    }
    let _ = writeln!(
        out,
        "\nminADE: the proposal closest to the expert (what a perfect selection would reach); PDMS 0-100 on simulated courses."
    );
    if b.rfs_horizons.len() < crate::metrics::rfs::HORIZONS.len() {
        let _ = writeln!(
            out,
            "\nRFS averages the horizons {:?} s only: the data is shorter than 5 s.",
            b.rfs_horizons
        );
    }
    out
}

fn fmt_s(s: f32) -> String {
    if s.fract() == 0.0 {
        format!("{s:.0}")
    } else {
        format!("{s}")
    }
}

fn wall(s: f64) -> String {
    if s >= 60.0 {
        format!("{:.1} min", s / 60.0)
    } else {
        format!("{s:.1} s")
    }
}
