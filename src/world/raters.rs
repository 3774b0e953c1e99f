//! Rater trajectories scored as a human rater would, by stated rules (docs/world.md#raters):
//! the expert 10; a cautious alternative (another legal speed profile); and an unsafe one
//! that swerves left into the oncoming lane or right off the road. Every rater moves only
//! forward along its path and its heading follows its motion.
//!
//! Score rules, on the PDM scorer's checks against the sample's geometry (first match):
//! at-fault collision -> 0; leaves the drivable area or runs a red light -> 1; drives in the
//! oncoming lane (DDC < 1) -> 2; time-to-collision violation -> 3; otherwise plausible:
//! 9 - 4 (1 - EP) - 2 (1 - C), within [5, 9].
use crate::data::{EgoState, Pose2, RaterTrajectory, SceneGeometry, Trajectory};
use crate::geom::wrap;
use crate::metrics::pdm::{self, PdmScores};

/// Score of a non-expert rater trajectory from its PDM checks (module docs).
pub fn rule_score(sc: &PdmScores) -> f32 {
    if sc.nc < 1.0 {
        0.0
    } else if sc.dac < 1.0 {
        1.0
    } else if sc.ddc < 1.0 {
        2.0
    } else if sc.ttc < 1.0 {
        3.0
    } else {
        (9.0 - 4.0 * (1.0 - sc.ep) - 2.0 * (1.0 - sc.c)).clamp(5.0, 9.0)
    }
}

/// Arc length over which the swerve reaches its full offset (m).
pub const SWERVE_LENGTH: f32 = 15.0;

/// The expert's path pushed `offset_m` sideways (positive left), easing in with the distance
/// driven (a stopped ego does not slide sideways), headings from the motion.
pub fn swerve(expert: &Trajectory, offset_m: f32) -> Trajectory {
    let mut driven = 0.0f32;
    let mut prev = Pose2::default();
    let pts: Vec<(f32, f32)> = expert
        .poses
        .iter()
        .map(|p| {
            driven += (p.x - prev.x).hypot(p.y - prev.y);
            prev = *p;
            let u = (driven / SWERVE_LENGTH).min(1.0);
            let d = offset_m * u * u * (3.0 - 2.0 * u);
            (p.x - d * p.heading.sin(), p.y + d * p.heading.cos())
        })
        .collect();
    Trajectory {
        dt: expert.dt,
        poses: with_motion_headings(&pts, &expert.poses),
    }
}

/// Headings along the polyline from the origin through `pts` (central differences), the
/// expert's heading where the path barely moves.
fn with_motion_headings(pts: &[(f32, f32)], fallback: &[Pose2]) -> Vec<Pose2> {
    let at = |i: isize| {
        if i < 0 {
            (0.0, 0.0)
        } else {
            pts[(i as usize).min(pts.len() - 1)]
        }
    };
    (0..pts.len())
        .map(|i| {
            let (a, b) = (at(i as isize - 1), at(i as isize + 1));
            let (dx, dy) = (b.0 - a.0, b.1 - a.1);
            let heading = if dx.hypot(dy) > 0.2 {
                let h = dy.atan2(dx);
                fallback[i].heading + wrap(h - fallback[i].heading)
            } else {
                fallback[i].heading
            };
            Pose2 {
                x: pts[i].0,
                y: pts[i].1,
                heading,
            }
        })
        .collect()
}

/// The expert, the cautious alternative and the swerve, scored (module docs).
pub fn raters(
    expert: &Trajectory,
    cautious: Trajectory,
    swerve_m: f32,
    geom: &SceneGeometry,
    ego: &EgoState,
) -> Vec<RaterTrajectory> {
    let trajs = [expert.clone(), cautious, swerve(expert, swerve_m)];
    let scores = pdm::score_proposals(geom, ego, &trajs);
    trajs
        .into_iter()
        .zip(scores)
        .enumerate()
        .map(|(i, (trajectory, sc))| RaterTrajectory {
            trajectory,
            score: if i == 0 { 10.0 } else { rule_score(&sc) },
        })
        .collect()
}
