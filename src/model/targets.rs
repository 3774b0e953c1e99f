//! Score targets: NAVSIM's PDM score (`pdm::Scorer`: each proposal simulated, EP against the
//! expert) of every proposal of every sample, one thread per sample chunk. For NC and DDC a
//! 0.5 becomes 0 (the binary targets of the reference); EP, TTC and C are taken as they are.
use super::config::{Headings, ModelConfig};
use super::ScoreTargets;
use crate::data::{Pose2, Sample, Trajectory};
use crate::metrics::ade::mean_displacement;
use crate::metrics::pdm::{PdmScores, Scorer};
use std::sync::Arc;

/// Headings of one trajectory [T, 3] (ego frame) set to its direction of motion: the chord
/// through each pose's neighbours (the ego's origin before the first, the pose itself after
/// the last). Where the neighbours are within 0.2 m (standing still) the previous heading
/// stays, the ego's 0 at the start.
pub fn tangent_headings(poses: &mut [f32]) {
    let t = poses.len() / 3;
    let xy = |p: &[f32], i: usize| (p[i * 3], p[i * 3 + 1]);
    let mut heading = 0.0f32;
    let drawn = poses.to_vec();
    for i in 0..t {
        let a = if i == 0 {
            (0.0, 0.0)
        } else {
            xy(&drawn, i - 1)
        };
        let b = xy(&drawn, (i + 1).min(t - 1));
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        if dx.hypot(dy) > 0.2 {
            heading = dy.atan2(dx);
        }
        poses[i * 3 + 2] = heading;
    }
}

/// The trajectory head's output [.., T, 3] with the headings `mode` asks for.
pub fn with_headings(flat: &[f32], t: usize, mode: Headings) -> Vec<f32> {
    let mut out = flat.to_vec();
    if mode == Headings::Tangent {
        out.chunks_exact_mut(t * 3).for_each(tangent_headings);
    }
    out
}

/// Proposals [N, T, 3] of one sample (ego frame) as trajectories, headings as `mode` says.
pub fn trajectories(flat: &[f32], t: usize, dt: f32, mode: Headings) -> Vec<Trajectory> {
    with_headings(flat, t, mode)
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
pub fn proposal_sets(proposals: &[f32], cfg: &ModelConfig) -> Vec<Vec<Trajectory>> {
    let (n, t) = (cfg.proposals, cfg.poses);
    proposals
        .chunks_exact((n * t * 3).max(1))
        .map(|p| trajectories(p, t, cfg.pose_dt, cfg.headings))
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
    ScoreTargets {
        targets,
        weights,
        imitation: Vec::new(),
    }
}

/// The imitation targets [B, N] of `sets` against each sample's expert: per sample the
/// softmax over its proposals of -ADE / scale, ADE a proposal's mean distance from the expert
/// over the poses (Hydra-MDP's imitation target, docs/model.md#deviations); 0 for a set
/// without a sample.
pub fn imitation_targets(
    samples: &[Arc<Sample>],
    sets: &[Vec<Trajectory>],
    scale: f32,
) -> Vec<f32> {
    let mut out = Vec::new();
    for (b, set) in sets.iter().enumerate() {
        let Some(s) = samples.get(b) else {
            out.extend(std::iter::repeat_n(0.0, set.len()));
            continue;
        };
        let d: Vec<f64> = set
            .iter()
            .map(|t| mean_displacement(&t.poses, &s.expert.poses) / scale as f64)
            .collect();
        let near = d.iter().copied().fold(f64::INFINITY, f64::min);
        let e: Vec<f64> = d.iter().map(|x| (near - x).exp()).collect();
        let sum: f64 = e.iter().sum();
        out.extend(e.iter().map(|x| (x / sum) as f32));
    }
    out
}

/// With an imitation head, also its targets.
pub fn pdm_targets(samples: &[Arc<Sample>], proposals: &[f32], cfg: &ModelConfig) -> ScoreTargets {
    let sets = proposal_sets(proposals, cfg);
    let mut t = targets_of(&score_sets(samples, &sets), cfg.proposals);
    if cfg.imitates() {
        t.imitation = imitation_targets(samples, &sets, cfg.imitation_scale);
    }
    t
}
