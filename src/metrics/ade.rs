//! Average displacement error (ADE@T): the mean L2 distance between predicted and
//! ground-truth positions over the poses at dt, 2 dt, ... up to T seconds.

use crate::data::Pose2;

/// ADE of `pred` against `gt` (both poses at `dt`, `2 dt`, ... in one frame) over the poses
/// with time <= `horizon_s` (+1 ms). Both must reach the horizon; `NaN` if either is shorter
/// or no pose falls inside it, so a caller's mean shows the gap instead of hiding it.
pub fn ade(pred: &[Pose2], gt: &[Pose2], dt: f32, horizon_s: f32) -> f32 {
    let n = ((horizon_s + 1e-3) / dt).floor() as usize;
    if n == 0 || pred.len() < n || gt.len() < n {
        return f32::NAN;
    }
    let sum: f32 = pred[..n]
        .iter()
        .zip(&gt[..n])
        .map(|(p, g)| (p.x - g.x).hypot(p.y - g.y))
        .sum();
    sum / n as f32
}

/// L2 distance (m) per pose between two trajectories' poses (as many as the shorter has).
pub fn displacements(pred: &[Pose2], gt: &[Pose2]) -> Vec<f64> {
    pred.iter()
        .zip(gt)
        .map(|(p, g)| ((p.x - g.x) as f64).hypot((p.y - g.y) as f64))
        .collect()
}

/// The mean of `displacements`: ADE over all poses (0 for none).
pub fn mean_displacement(pred: &[Pose2], gt: &[Pose2]) -> f64 {
    let d = displacements(pred, gt);
    d.iter().sum::<f64>() / d.len().max(1) as f64
}
