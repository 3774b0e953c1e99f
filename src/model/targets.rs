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

/// The PDM scores of `proposals` [B, N, T, 3] (ego frame) for `samples` (B), per sample;
/// `None` for a sample without scene geometry (or missing from `samples`).
pub fn score_all(
    samples: &[Arc<Sample>],
    proposals: &[f32],
    n: usize,
    t: usize,
    dt: f32,
) -> Vec<Option<Vec<PdmScores>>> {
    let b = proposals.len() / (n * t * 3).max(1);
    let mut out: Vec<Option<Vec<PdmScores>>> = vec![None; b];
    let samples = &samples[..samples.len().min(b)];
    let threads = std::thread::available_parallelism()
        .map_or(1, |c| c.get())
        .clamp(1, samples.len().max(1));
    let chunk = samples.len().div_ceil(threads).max(1);
    std::thread::scope(|scope| {
        for ((ss, res), props) in samples
            .chunks(chunk)
            .zip(out.chunks_mut(chunk))
            .zip(proposals.chunks(chunk * n * t * 3))
        {
            scope.spawn(move || {
                for (i, (s, r)) in ss.iter().zip(res.iter_mut()).enumerate() {
                    let Some(geom) = &s.geometry else { continue };
                    let scorer = Scorer::new(geom, &s.ego, &s.expert);
                    let trajs = trajectories(&props[i * n * t * 3..(i + 1) * n * t * 3], t, dt);
                    *r = Some(trajs.iter().map(|tr| scorer.score(tr)).collect());
                }
            });
        }
    });
    out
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
    targets_of(&score_all(samples, proposals, n, t, dt), n)
}
