//! Score targets: the library's PDM scorer on every proposal of every sample (DrivoR's
//! simulated sub-scores), one thread per sample chunk. For NC and DDC a 0.5 becomes 0 (the
//! binary targets of the reference); EP, TTC and C are taken as they are.
use super::ScoreTargets;
use crate::data::{Pose2, Sample, Trajectory};
use crate::metrics::pdm::score_proposals;
use std::sync::Arc;

/// `proposals` [B, N, T, 3] (ego frame) for `samples` (B); a sample without scene geometry
/// (or missing from `samples`) gets weight 0 on all its targets.
pub fn pdm_targets(
    samples: &[Arc<Sample>],
    proposals: &[f32],
    n: usize,
    t: usize,
    dt: f32,
) -> ScoreTargets {
    let per_sample = n * 6;
    let b = proposals.len() / (n * t * 3).max(1);
    let samples = &samples[..samples.len().min(b)];
    let mut targets = vec![0.0; b * per_sample];
    let mut weights = vec![0.0; b * per_sample];
    let threads = std::thread::available_parallelism()
        .map_or(1, |c| c.get())
        .clamp(1, samples.len().max(1));
    let chunk = samples.len().div_ceil(threads).max(1);
    std::thread::scope(|scope| {
        for (((ss, tg), wt), props) in samples
            .chunks(chunk)
            .zip(targets.chunks_mut(chunk * per_sample))
            .zip(weights.chunks_mut(chunk * per_sample))
            .zip(proposals.chunks(chunk * n * t * 3))
        {
            scope.spawn(move || {
                for (i, s) in ss.iter().enumerate() {
                    let Some(geom) = &s.geometry else { continue };
                    let trajs: Vec<Trajectory> = props[i * n * t * 3..(i + 1) * n * t * 3]
                        .chunks_exact(t * 3)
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
                        .collect();
                    let scores = score_proposals(geom, &s.ego, &trajs);
                    for (j, sc) in scores.iter().enumerate() {
                        let binary = |x: f32| if x == 0.5 { 0.0 } else { x };
                        let row = [binary(sc.nc), sc.dac, binary(sc.ddc), sc.ttc, sc.ep, sc.c];
                        let o = (i * n + j) * 6;
                        tg[o..o + 6].copy_from_slice(&row);
                        wt[o..o + 6].fill(1.0);
                    }
                }
            });
        }
    });
    ScoreTargets { targets, weights }
}
