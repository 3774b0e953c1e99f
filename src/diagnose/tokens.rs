//! Scene-token diagnostics over a split (docs/training.md#diagnostics): per camera, the mean
//! over samples of `metrics::tokens` similarity and effective rank of that camera's N_s
//! scene tokens, as the planner sees them (the encoder's output, eval mode, no Omega).
use crate::metrics::tokens::{per_view_stats, TokenStats};
use crate::{Error, Result};
use serde::Serialize;

#[derive(Clone, Debug, Serialize)]
pub struct TokenReport {
    /// Camera names, in the order of `per_view`.
    pub cameras: Vec<String>,
    /// Per camera, the mean over samples.
    pub per_view: Vec<TokenStats>,
    /// The mean of `per_view` over cameras.
    pub mean: TokenStats,
    pub samples: usize,
}

/// Sums of the per-view stats over samples.
pub(crate) struct TokenAcc {
    views: usize,
    tokens: usize,
    dim: usize,
    sums: Vec<(f64, f64)>,
    samples: usize,
}

impl TokenAcc {
    pub fn new(views: usize, tokens: usize, dim: usize) -> TokenAcc {
        TokenAcc {
            views,
            tokens,
            dim,
            sums: vec![(0.0, 0.0); views],
            samples: 0,
        }
    }

    pub fn samples(&self) -> usize {
        self.samples
    }

    /// One sample's scene tokens [V, N_s, D]; `what` names it in errors.
    pub fn add(&mut self, scene: &[f32], what: &str) -> Result<()> {
        let (each, _) = per_view_stats(scene, self.views, self.tokens, self.dim)
            .map_err(|e| Error::Data(format!("{what}: {e}")))?;
        for (sum, s) in self.sums.iter_mut().zip(&each) {
            sum.0 += s.similarity;
            sum.1 += s.effective_rank;
        }
        self.samples += 1;
        Ok(())
    }

    pub fn finish(&self, cameras: &[String], origin: &str) -> Result<TokenReport> {
        if self.samples == 0 {
            return Err(Error::Data(format!("{origin}: no samples to diagnose")));
        }
        let n = self.samples as f64;
        let per_view: Vec<TokenStats> = self
            .sums
            .iter()
            .map(|&(s, r)| TokenStats {
                similarity: s / n,
                effective_rank: r / n,
            })
            .collect();
        let k = per_view.len() as f64;
        let mean = TokenStats {
            similarity: per_view.iter().map(|s| s.similarity).sum::<f64>() / k,
            effective_rank: per_view.iter().map(|s| s.effective_rank).sum::<f64>() / k,
        };
        Ok(TokenReport {
            cameras: cameras.to_vec(),
            per_view,
            mean,
            samples: self.samples,
        })
    }
}

/// The table `ntr diagnose` prints.
pub fn render(r: &TokenReport, tokens: usize) -> String {
    let mut s = format!(
        "{:<12} {:>10} {:>15}\n",
        "camera", "similarity", "effective rank"
    );
    let row = |name: &str, t: &TokenStats| {
        format!(
            "{name:<12} {:>10.3} {:>15.3}\n",
            t.similarity, t.effective_rank
        )
    };
    for (c, t) in r.cameras.iter().zip(&r.per_view) {
        s += &row(c, t);
    }
    s += &row("mean", &r.mean);
    s += &format!(
        "scene tokens: {tokens} per camera, {} samples (similarity 1 = collapsed, rank 1..{tokens})\n",
        r.samples
    );
    s
}
