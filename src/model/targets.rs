//! Score targets: NAVSIM's PDM score (`pdm::Scorer`: each proposal simulated, EP against the
//! expert) of every proposal of every sample, one thread per sample chunk. For NC and DDC a
//! 0.5 becomes 0 (the binary targets of the reference); EP, TTC and C are taken as they are.
use super::ScoreTargets;
use crate::data::{Pose2, Sample, Trajectory};
use crate::metrics::pdm::{PdmScores, Scorer};
use std::sync::Arc;

/// Proposals [N, T, 3] of one sample (ego frame) as trajectories.
pub fn trajectories(flat: &[f32], t: usize, dt: f32) -> Vec<Trajectory> {
    flat.chunks_exact(t * 3)
        .map(|p| Trajectory {
            dt,
            poses: p
                .chunks_exact(3)
                .map(|q| Pose2 {
                    x: q[0],
                    y: q[1],
                    heading: q[2],
                })
                .collect(),
        })
        .collect()
}

/// The PDM scores of each sample's trajectories (`sets[b]` for `samples[b]`), one thread
/// per chunk of samples; `None` for a sample without scene geometry (or without a set).
pub fn score_sets(
    samples: &[Arc<Sample>],
    sets: &[Vec<Trajectory>],
) -> Vec<Option<Vec<PdmScores>>> {
    let b = samples.len().min(sets.len());
    let mut out: Vec<Option<Vec<PdmScores>>> = vec![None; sets.len()];
    let threads = std::thread::available_parallelism()
        .map_or(1, |c| c.get())
        .clamp(1, b.max(1));
    let chunk = b.div_ceil(threads).max(1);
    std::thread::scope(|scope| {
        for ((ss, res), trajs) in samples[..b]
            .chunks(chunk)
            .zip(out.chunks_mut(chunk))
            .zip(sets.chunks(chunk))
        {
            scope.spawn(move || {
                for ((s, r), set) in ss.iter().zip(res.iter_mut()).zip(trajs) {
                    let Some(geom) = &s.geometry else { continue };
                    let scorer = Scorer::new(geom, &s.ego, &s.expert);
                    *r = Some(set.iter().map(|tr| scorer.score(tr)).collect());
                }
            });
        }
    });
    out
}

/// Proposals [B, N, T, 3] (ego frame) as one set of N trajectories per sample.
pub fn proposal_sets(proposals: &[f32], n: usize, t: usize, dt: f32) -> Vec<Vec<Trajectory>> {
    proposals
        .chunks_exact((n * t * 3).max(1))
        .map(|p| trajectories(p, t, dt))
        .collect()
}

/// A proposal's six targets in sub-score order (nc, dac, ddc, ttc, ep, c).
pub fn target_row(sc: &PdmScores) -> [f32; 6] {
    let binary = |x: f32| if x == 0.5 { 0.0 } else { x };
    [binary(sc.nc), sc.dac, binary(sc.ddc), sc.ttc, sc.ep, sc.c]
}

/// Targets and weights [B, N, 6] from `score_all`'s scores (weight 0 for a sample without).
pub fn targets_of(scores: &[Option<Vec<PdmScores>>], n: usize) -> ScoreTargets {
    let mut targets = vec![0.0; scores.len() * n * 6];
    let mut weights = vec![0.0; scores.len() * n * 6];
    for (i, s) in scores.iter().enumerate() {
        let Some(s) = s else { continue };
        for (j, sc) in s.iter().enumerate() {
            let o = (i * n + j) * 6;
            targets[o..o + 6].copy_from_slice(&target_row(sc));
            weights[o..o + 6].fill(1.0);
        }
    }
    ScoreTargets { targets, weights }
}

/// `proposals` [B, N, T, 3] (ego frame) for `samples` (B); a sample without scene geometry
/// (or missing from `samples`) gets weight 0 on all its targets.
pub fn pdm_targets(
    samples: &[Arc<Sample>],
    proposals: &[f32],
    n: usize,
    t: usize,
    dt: f32,
) -> ScoreTargets {
    targets_of(&score_sets(samples, &proposal_sets(proposals, n, t, dt)), n)
}
