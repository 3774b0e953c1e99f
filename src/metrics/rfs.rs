//! Waymo Rater Feedback Score (WOD-E2E RFS, 0-10) of one predicted trajectory against a
//! sample's rater trajectories, as the official `rater_feedback_utils.py` computes it.
//!
//! Both trajectories are resampled to the official 4 Hz grid from the origin (linear
//! interpolation between poses, so any `dt` works). At each horizon (3 s and 5 s), in each
//! rater trajectory's local frame at that waypoint (longitudinal axis along the rater's
//! displacement from the previous 4 Hz waypoint, as the official code builds it; a zero
//! displacement keeps the previous direction, +x at the first), the prediction's offset
//! gives lat and lon distances. Thresholds: lateral 1.0 / 1.8 m, longitudinal 4x that,
//! both scaled by clip(0.5 + 0.5 (v0 - 1.4) / (11 - 1.4), 0.5, 1) with v0 the initial speed.
//! d = max(lat / thr_lat, lon / thr_lon); score = label * 0.1^max(d - 1, 0); the best rater
//! per horizon, then the mean over horizons. A prediction not inside one single rater's
//! trust region (d <= 1) at every horizon scores at least 4; one inside keeps its score
//! (2 inside a label-2 rater's region). Like the official code, the first 3 raters count.
//!
//! Data shorter than 5 s: the score uses the horizons that the prediction and every rater
//! reach (`RfsScore::horizons` says which); shorter than 3 s is an error.
use crate::data::{RaterTrajectory, Sample, Trajectory};
use crate::{Error, Result};

/// The official horizons (s) and base thresholds (lateral, m) at each.
pub const HORIZONS: [f32; 2] = [3.0, 5.0];
pub const BASE_LAT: [f32; 2] = [1.0, 1.8];
/// Longitudinal threshold = this times the lateral one.
pub const LON_MULTIPLIER: f32 = 4.0;
pub const DECAY: f32 = 0.1;
pub const FLOOR_OUTSIDE: f32 = 4.0;
/// The official code keeps the first 3 rater trajectories.
pub const MAX_RATERS: usize = 3;
/// The official waypoint spacing (4 Hz).
pub const GRID_DT: f32 = 0.25;

#[derive(Clone, Debug, PartialEq)]
pub struct RfsScore {
    /// The final score, 0..=10.
    pub score: f32,
    /// Horizons (s) the score averages; `[3, 5]` unless the data is shorter.
    pub horizons: Vec<f32>,
    /// Best rater score per horizon (before the floor).
    pub per_horizon: Vec<f32>,
    /// Inside one single rater's trust region at every horizon (the floor does not apply).
    pub inside_trust_region: bool,
}

impl RfsScore {
    /// True when the score could not use both official horizons.
    pub fn truncated(&self) -> bool {
        self.horizons.len() < HORIZONS.len()
    }
}

/// The speed factor clip(0.5 + 0.5 (v0 - 1.4) / (11 - 1.4), 0.5, 1) on both thresholds.
pub fn speed_scale(v0: f32) -> f32 {
    (0.5 + 0.5 * (v0 - 1.4) / (11.0 - 1.4)).clamp(0.5, 1.0)
}

/// (lateral, longitudinal) thresholds (m) at horizon index `h` for initial speed `v0`.
pub fn thresholds(h: usize, v0: f32) -> (f32, f32) {
    let s = speed_scale(v0);
    (BASE_LAT[h] * s, BASE_LAT[h] * LON_MULTIPLIER * s)
}

/// Position at time `t` of a trajectory starting at the origin at t = 0 (linear between
/// poses); `None` past its last pose.
fn position_at(traj: &Trajectory, t: f32) -> Option<[f32; 2]> {
    let f = t / traj.dt;
    let n = traj.poses.len();
    if n == 0 || f > n as f32 + 1e-4 {
        return None;
    }
    let i = (f.floor() as usize).min(n - 1);
    let u = (f - i as f32).clamp(0.0, 1.0);
    let a = if i == 0 {
        [0.0, 0.0]
    } else {
        let p = traj.poses[i - 1];
        [p.x, p.y]
    };
    let b = traj.poses[i];
    Some([a[0] + (b.x - a[0]) * u, a[1] + (b.y - a[1]) * u])
}

/// The trajectory on the 4 Hz grid up to `t_end` (`t_end / GRID_DT` points, origin excluded).
fn resample(traj: &Trajectory, t_end: f32) -> Vec<[f32; 2]> {
    let n = (t_end / GRID_DT).round() as usize;
    (1..=n)
        .map(|k| position_at(traj, k as f32 * GRID_DT).expect("t_end within the trajectory"))
        .collect()
}

/// Unit longitudinal direction at each grid waypoint of a rater (official construction).
fn rater_directions(points: &[[f32; 2]]) -> Vec<[f32; 2]> {
    let mut out = Vec::with_capacity(points.len());
    let mut prev = [0.0f32, 0.0];
    let mut dir = [1.0f32, 0.0];
    for p in points {
        let d = [p[0] - prev[0], p[1] - prev[1]];
        let len = d[0].hypot(d[1]);
        if len > 0.0 {
            dir = [d[0] / len, d[1] / len];
        }
        out.push(dir);
        prev = *p;
    }
    out
}

fn check(what: &str, traj: &Trajectory) -> Result<()> {
    if traj.dt.is_nan() || traj.dt <= 0.0 || traj.poses.is_empty() {
        return Err(Error::Data(format!(
            "RFS: {what} needs dt > 0 and poses (dt {}, {} poses)",
            traj.dt,
            traj.poses.len()
        )));
    }
    if let Some(i) = traj
        .poses
        .iter()
        .position(|p| !(p.x.is_finite() && p.y.is_finite()))
    {
        return Err(Error::Data(format!("RFS: {what} pose {i} is not finite")));
    }
    Ok(())
}

/// RFS of `pred` (ego frame, poses at dt, 2dt, ...) against `raters`, for initial speed `v0`
/// (m/s). Errors name what is missing: no raters, a bad trajectory, or less than 3 s of data.
pub fn rater_feedback_score(
    pred: &Trajectory,
    raters: &[RaterTrajectory],
    v0: f32,
) -> Result<RfsScore> {
    if raters.is_empty() {
        return Err(Error::Data(
            "RFS: the sample has no rater trajectories".into(),
        ));
    }
    check("prediction", pred)?;
    let raters = &raters[..raters.len().min(MAX_RATERS)];
    for (i, r) in raters.iter().enumerate() {
        check(&format!("rater {i}"), &r.trajectory)?;
        if !(0.0..=10.0).contains(&r.score) {
            return Err(Error::Data(format!(
                "RFS: rater {i} score {} is outside 0..=10",
                r.score
            )));
        }
    }
    let span = |t: &Trajectory| t.dt * t.poses.len() as f32 + 1e-4;
    let reach = raters
        .iter()
        .map(|r| span(&r.trajectory))
        .fold(span(pred), f32::min);
    let hs: Vec<usize> = (0..HORIZONS.len())
        .filter(|&h| HORIZONS[h] <= reach)
        .collect();
    if hs.is_empty() {
        return Err(Error::Data(format!(
            "RFS: the prediction and raters reach {:.2} s, less than the first horizon {} s",
            reach - 1e-4,
            HORIZONS[0]
        )));
    }
    let t_end = HORIZONS[*hs.last().unwrap()];
    let p = resample(pred, t_end);
    // Normalised distance d[rater][horizon].
    let d: Vec<Vec<f32>> = raters
        .iter()
        .map(|r| {
            let q = resample(&r.trajectory, t_end);
            let dirs = rater_directions(&q);
            hs.iter()
                .map(|&h| {
                    let k = (HORIZONS[h] / GRID_DT).round() as usize - 1;
                    let (off, u) = ([p[k][0] - q[k][0], p[k][1] - q[k][1]], dirs[k]);
                    let lon = (off[0] * u[0] + off[1] * u[1]).abs();
                    let lat = (-off[0] * u[1] + off[1] * u[0]).abs();
                    let (thr_lat, thr_lon) = thresholds(h, v0);
                    (lat / thr_lat).max(lon / thr_lon)
                })
                .collect()
        })
        .collect();
    let per_horizon: Vec<f32> = (0..hs.len())
        .map(|j| {
            raters
                .iter()
                .zip(&d)
                .map(|(r, dr)| r.score * DECAY.powf((dr[j] - 1.0).max(0.0)))
                .fold(0.0f32, f32::max)
        })
        .collect();
    let inside = d.iter().any(|dr| dr.iter().all(|&x| x <= 1.0));
    let mean = per_horizon.iter().sum::<f32>() / per_horizon.len() as f32;
    Ok(RfsScore {
        score: if inside {
            mean
        } else {
            mean.max(FLOOR_OUTSIDE)
        },
        horizons: hs.iter().map(|&h| HORIZONS[h]).collect(),
        per_horizon,
        inside_trust_region: inside,
    })
}

/// RFS of `pred` against a sample's raters, with v0 the ego's speed |velocity|.
pub fn sample_rfs(pred: &Trajectory, sample: &Sample) -> Result<RfsScore> {
    let [vx, vy] = sample.ego.velocity;
    rater_feedback_score(pred, &sample.raters, vx.hypot(vy)).map_err(|e| {
        Error::Data(format!(
            "sample {} at {} ns: {e}",
            sample.scene, sample.timestamp_ns
        ))
    })
}
