//! `ntr data-info --baselines`: how far planners that do not look at the cameras get on a
//! split. Constant velocity, a ridge regression from the ego state and command to the future
//! positions (fit on the train split), and the expert itself, each scored with ADE at every
//! whole second and NAVSIM's PDM score (`pdm::Scorer`: simulated, EP against the expert).
use crate::data::mcap::{open_samples, ReadOptions};
use crate::data::{Pose2, Sample, Trajectory};
use crate::metrics::{ade::ade, pdm};
use crate::{Error, Result};
use std::path::Path;

/// Ridge penalty per sample (features are O(1..100)).
const RIDGE_LAMBDA: f64 = 1e-3;

/// All samples under `path` with their stored trajectories, without their images (blind
/// baselines do not need them; a 20 s-log benchmark split would not fit in memory with them).
pub fn read_split(path: &Path) -> Result<Vec<Sample>> {
    let opts = ReadOptions {
        horizon: 0,
        quiet: true,
        images: false,
        ..Default::default()
    };
    let out = open_samples(path, &opts)?.collect::<Result<Vec<Sample>>>()?;
    if out.is_empty() {
        return Err(Error::Data(format!("{}: no samples", path.display())));
    }
    Ok(out)
}

/// Headings from the motion through the origin and `pts`.
fn trajectory(pts: &[[f32; 2]], dt: f32) -> Trajectory {
    let mut prev = [0.0f32, 0.0];
    let mut heading = 0.0f32;
    let poses = pts
        .iter()
        .map(|p| {
            let (dx, dy) = (p[0] - prev[0], p[1] - prev[1]);
            if dx.hypot(dy) > 0.05 {
                heading = dy.atan2(dx);
            }
            prev = *p;
            Pose2 {
                x: p[0],
                y: p[1],
                heading,
            }
        })
        .collect();
    Trajectory { dt, poses }
}

/// Constant velocity in the ego frame.
pub fn constant_velocity(s: &Sample) -> Trajectory {
    let (n, dt) = (s.expert.poses.len(), s.expert.dt);
    let v = s.ego.velocity;
    let pts: Vec<[f32; 2]> = (1..=n)
        .map(|j| [v[0] * j as f32 * dt, v[1] * j as f32 * dt])
        .collect();
    trajectory(&pts, dt)
}

/// Blind regression inputs: bias, velocity, acceleration, speed squared, speed x accel and
/// the one-hot command.
fn features(s: &Sample) -> Vec<f64> {
    let e = &s.ego;
    let (v, a) = (e.velocity[0] as f64, e.acceleration[0] as f64);
    let mut f = vec![
        1.0,
        v,
        e.velocity[1] as f64,
        a,
        e.acceleration[1] as f64,
        v * v,
        v * a,
    ];
    let mut cmd = [0.0; 4];
    cmd[e.command as usize] = 1.0;
    f.extend(cmd);
    f
}

/// A linear map from `features` to the expert's positions.
pub struct Ridge {
    w: Vec<Vec<f64>>,
    horizon: usize,
    dt: f32,
}

impl Ridge {
    /// Least squares with a small ridge penalty, solved by Gaussian elimination.
    pub fn fit(train: &[Sample]) -> Result<Ridge> {
        let horizon = train[0].expert.poses.len();
        let dt = train[0].expert.dt;
        let d = features(&train[0]).len();
        let (mut ata, mut aty) = (vec![vec![0.0f64; d]; d], vec![vec![0.0f64; 2 * horizon]; d]);
        for s in train {
            if s.expert.poses.len() != horizon {
                return Err(Error::Data(format!(
                    "ridge: sample {} has {} poses, the first had {horizon}",
                    s.scene,
                    s.expert.poses.len()
                )));
            }
            let f = features(s);
            for i in 0..d {
                for j in 0..d {
                    ata[i][j] += f[i] * f[j];
                }
                for (j, p) in s.expert.poses.iter().enumerate() {
                    aty[i][2 * j] += f[i] * p.x as f64;
                    aty[i][2 * j + 1] += f[i] * p.y as f64;
                }
            }
        }
        for (i, row) in ata.iter_mut().enumerate() {
            row[i] += RIDGE_LAMBDA * train.len() as f64;
        }
        // Solve ata w = aty (symmetric positive definite) by elimination.
        for c in 0..d {
            let (pivot, pivot_y) = (ata[c].clone(), aty[c].clone());
            for r in (0..d).filter(|&r| r != c) {
                let f = ata[r][c] / pivot[c];
                for (x, p) in ata[r].iter_mut().zip(&pivot) {
                    *x -= f * p;
                }
                for (x, p) in aty[r].iter_mut().zip(&pivot_y) {
                    *x -= f * p;
                }
            }
        }
        let w = (0..d)
            .map(|i| aty[i].iter().map(|x| x / ata[i][i]).collect())
            .collect();
        Ok(Ridge { w, horizon, dt })
    }

    pub fn predict(&self, s: &Sample) -> Trajectory {
        let f = features(s);
        let pts: Vec<[f32; 2]> = (0..self.horizon)
            .map(|j| {
                let at = |k: usize| (0..f.len()).map(|i| f[i] * self.w[i][k]).sum::<f64>() as f32;
                [at(2 * j), at(2 * j + 1)]
            })
            .collect();
        trajectory(&pts, self.dt)
    }
}

/// Mean ADE at each whole second and mean PDM scores of one planner.
#[derive(Clone, Debug, Default)]
pub struct BaselineRow {
    pub name: String,
    pub ade: Vec<f32>,
    pub pdms: f32,
    pub nc: f32,
    pub dac: f32,
    pub ep: f32,
    pub c: f32,
}

/// A named planner: sample -> proposal.
type Planner<'a> = (&'a str, &'a dyn Fn(&Sample) -> Trajectory);

/// Score the three planners on `eval` (ridge fit on `train`).
pub fn evaluate(train: &[Sample], eval: &[Sample]) -> Result<Vec<BaselineRow>> {
    let ridge = Ridge::fit(train)?;
    let planners: [Planner; 3] = [
        ("constant velocity", &constant_velocity),
        ("ridge (ego state + command)", &|s| ridge.predict(s)),
        ("expert", &|s| s.expert.clone()),
    ];
    let seconds = (eval[0].expert.poses.len() as f32 * eval[0].expert.dt + 1e-3).floor() as usize;
    let mut rows = vec![];
    for (name, plan) in planners {
        let mut row = BaselineRow {
            name: name.to_string(),
            ade: vec![0.0; seconds],
            ..Default::default()
        };
        for s in eval {
            let t = plan(s);
            for (k, a) in row.ade.iter_mut().enumerate() {
                *a += ade(&t.poses, &s.expert.poses, t.dt, (k + 1) as f32);
            }
            let g = s.geometry.as_ref().ok_or_else(|| {
                Error::Data(format!("sample of {} has no scene geometry", s.scene))
            })?;
            let sc = pdm::Scorer::new(g, &s.ego, &s.expert).score(&t);
            row.pdms += sc.pdms;
            row.nc += sc.nc;
            row.dac += sc.dac;
            row.ep += sc.ep;
            row.c += sc.c;
        }
        let n = eval.len() as f32;
        row.ade.iter_mut().for_each(|a| *a /= n);
        for v in [
            &mut row.pdms,
            &mut row.nc,
            &mut row.dac,
            &mut row.ep,
            &mut row.c,
        ] {
            *v /= n;
        }
        rows.push(row);
    }
    Ok(rows)
}

/// How far the simulator's course of the expert strays from the expert's poses: mean over
/// samples of the mean distance at the poses, and of the distance at the last pose (m).
pub fn tracking(samples: &[Sample]) -> (f64, f64) {
    let (mut mean, mut last) = (0.0f64, 0.0f64);
    for s in samples {
        let states = crate::metrics::sim::simulate(&s.expert, &s.ego);
        let per = (s.expert.dt / crate::metrics::sim::SIM_DT).round() as usize;
        let d: Vec<f64> = s
            .expert
            .poses
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let q = states[((i + 1) * per).min(states.len() - 1)].pose;
                ((p.x - q.x) as f64).hypot((p.y - q.y) as f64)
            })
            .collect();
        mean += d.iter().sum::<f64>() / d.len().max(1) as f64;
        last += d.last().copied().unwrap_or(0.0);
    }
    let n = samples.len().max(1) as f64;
    (mean / n, last / n)
}

/// Print the table for split `eval_path` with the ridge fit on `train_path`.
pub fn run(eval_path: &Path, train_path: &Path) -> Result<i32> {
    let train = read_split(train_path)?;
    let eval = read_split(eval_path)?;
    let rows = evaluate(&train, &eval)?;
    println!(
        "baselines on {} ({} samples; ridge fit on {}, {} samples)",
        eval_path.display(),
        eval.len(),
        train_path.display(),
        train.len()
    );
    let head: Vec<String> = (1..=rows[0].ade.len())
        .map(|k| format!("ADE@{k}s"))
        .collect();
    println!(
        "{:<28} {}   PDMS    NC   DAC    EP     C",
        "planner",
        head.iter()
            .map(|h| format!("{h:>7}"))
            .collect::<Vec<_>>()
            .join("")
    );
    for r in &rows {
        let ades: String = r.ade.iter().map(|a| format!("{a:>7.2}")).collect();
        println!(
            "{:<28} {ades}  {:>5.1} {:>5.2} {:>5.2} {:>5.2} {:>5.2}",
            r.name,
            100.0 * r.pdms,
            r.nc,
            r.dac,
            r.ep,
            r.c
        );
    }
    let t = tracking(&eval);
    println!(
        "PDMS 0-100 on simulated courses (LQR + kinematic bicycle, 10 Hz); the expert's course is {:.2} m from its poses on average, {:.2} m at the last pose",
        t.0, t.1
    );
    Ok(0)
}
