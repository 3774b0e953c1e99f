//! The expert: a longitudinal speed profile along the route solved as a QP with clarabel,
//! then the poses along the route centreline.
//!
//! Decision variables per fine step k = 0..=N: position s_k, speed v_k, acceleration a_k
//! (piecewise-constant over a step, so the kinematics are exact):
//!   s_{k+1} = s_k + h v_k + h^2/2 a_k,  v_{k+1} = v_k + h a_k,  s_0 = 0, v_0 = v0.
//! Hard: v_k >= 0, a_min <= a_k <= a_max, |a_{k+1} - a_k| <= jerk h.
//! Soft (slack, L1 + tiny L2 penalty, so the problem is always feasible and the slack says
//! how far the world forced a violation): |a_0 - a0| <= jerk h, v_k <= v_max_k (curvature),
//! s_k <= stop_k (red light, crosswalk, obstacle), s_k + headway v_k <= follow_k (lead agent).
//! Cost: sum w_v (v_k - v_ref)^2 + w_a a_k^2 + w_j ((a_{k+1} - a_k)/h)^2 - pull s_k.
use super::types::{World, EGO_S0, EGO_SIZE};
use crate::{Error, Result};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};

/// Comfort bounds the QP enforces: inside the PDM comfort bounds
/// (lon. accel [-4.05, 2.40], |lon. jerk| <= 4.13) with a margin for solver tolerance.
#[derive(Clone, Copy, Debug)]
pub struct Comfort {
    pub a_min: f32,
    pub a_max: f32,
    pub jerk: f32,
}

pub const QP_COMFORT: Comfort = Comfort {
    a_min: -3.9,
    a_max: 2.3,
    jerk: 4.0,
};
/// Lateral acceleration, yaw rate and yaw acceleration the speed limit along curves allows
/// (PDM bounds 4.89 m/s^2, 0.95 rad/s, 1.93 rad/s^2, with margin).
pub const LAT_ACCEL: f32 = 3.2;
pub const YAW_RATE: f32 = 0.85;
pub const YAW_ACCEL_FROM_CURVATURE: f32 = 1.2;

#[derive(Clone, Debug)]
pub struct SpeedProblem {
    pub h: f32,
    pub steps: usize,
    pub v0: f32,
    pub a0: f32,
    pub v_ref: f32,
    /// Soft speed bound per step (len steps + 1).
    pub v_max: Vec<f32>,
    /// Soft position bounds (k, s_max): s_k <= s_max.
    pub stops: Vec<(usize, f32)>,
    /// Soft car-following bounds (k, limit): s_k + headway v_k <= limit.
    pub follow: Vec<(usize, f32)>,
    pub headway: f32,
    /// Linear reward per step on s_k: pulls the ego up to a stop line instead of creeping
    /// towards it (used while a stop is active).
    pub pull: f32,
    /// Weight of the speed tracking term (1 when cruising).
    pub w_speed: f32,
    pub comfort: Comfort,
}

#[derive(Clone, Debug)]
pub struct SpeedProfile {
    pub s: Vec<f32>,
    pub v: Vec<f32>,
    pub a: Vec<f32>,
    /// Largest slack of any soft constraint (m or m/s): 0 when the world was respected.
    pub max_slack: f32,
}

const W_ACCEL: f64 = 1.0;
const W_JERK: f64 = 0.3;
const SLACK_L1: f64 = 1e4;
const SLACK_L2: f64 = 1.0;
const SLACK_A0: f64 = 1e6;

/// Solve the speed QP. Errors name the solver status when clarabel does not converge.
pub fn solve_speed_profile(p: &SpeedProblem) -> Result<SpeedProfile> {
    let n = p.steps;
    if n < 2 || p.v_max.len() != n + 1 || p.h.is_nan() || p.h <= 0.0 {
        return Err(Error::Data(format!(
            "speed QP: need steps >= 2, h > 0 and v_max of length steps+1 (steps {n}, h {}, v_max {})",
            p.h,
            p.v_max.len()
        )));
    }
    let h = p.h as f64;
    let (is, iv, ia) = (0usize, n + 1, 2 * (n + 1));
    let n_soft = 1 + (n + 1) + p.stops.len() + p.follow.len();
    let islack = 3 * (n + 1);
    let nx = islack + n_soft;

    // Quadratic cost as a dense upper triangle (small problem).
    let mut pm = vec![0.0f64; nx * nx];
    let mut q = vec![0.0f64; nx];
    let add_sq = |terms: &[(usize, f64)], r: f64, w: f64, pm: &mut Vec<f64>, q: &mut Vec<f64>| {
        // w * (sum c_i x_i - r)^2  ->  1/2 x' (2w cc') x - 2wr c'x
        for &(i, ci) in terms {
            q[i] -= 2.0 * w * r * ci;
            for &(j, cj) in terms {
                if i <= j {
                    pm[i * nx + j] += 2.0 * w * ci * cj;
                }
            }
        }
    };
    for k in 0..=n {
        add_sq(
            &[(iv + k, 1.0)],
            p.v_ref as f64,
            p.w_speed as f64,
            &mut pm,
            &mut q,
        );
        add_sq(&[(ia + k, 1.0)], 0.0, W_ACCEL, &mut pm, &mut q);
        if k < n {
            add_sq(
                &[(ia + k + 1, 1.0 / h), (ia + k, -1.0 / h)],
                0.0,
                W_JERK,
                &mut pm,
                &mut q,
            );
        }
    }
    for k in 0..=n {
        q[is + k] -= p.pull as f64;
    }
    // The first slack (acceleration continuity) costs most: a jump in acceleration is the
    // last resort, after running a stop or a speed limit.
    q[islack] += SLACK_A0;
    for j in 0..n_soft {
        q[islack + j] += SLACK_L1;
        pm[(islack + j) * nx + islack + j] += 2.0 * SLACK_L2;
    }
    let (mut ti, mut tj, mut tv) = (vec![], vec![], vec![]);
    for i in 0..nx {
        for j in i..nx {
            if pm[i * nx + j] != 0.0 {
                ti.push(i);
                tj.push(j);
                tv.push(pm[i * nx + j]);
            }
        }
    }
    let pmat = CscMatrix::new_from_triplets(nx, nx, ti, tj, tv);

    // Constraints A x + s = b: equalities first (zero cone), then inequalities (s >= 0).
    let (mut ai, mut aj, mut av, mut b) = (vec![], vec![], vec![], vec![]);
    let mut row = 0usize;
    let mut push = |terms: &[(usize, f64)], rhs: f64, row: &mut usize, b: &mut Vec<f64>| {
        for &(j, v) in terms {
            ai.push(*row);
            aj.push(j);
            av.push(v);
        }
        b.push(rhs);
        *row += 1;
    };
    push(&[(is, 1.0)], 0.0, &mut row, &mut b);
    push(&[(iv, 1.0)], p.v0 as f64, &mut row, &mut b);
    for k in 0..n {
        push(
            &[
                (is + k + 1, 1.0),
                (is + k, -1.0),
                (iv + k, -h),
                (ia + k, -h * h / 2.0),
            ],
            0.0,
            &mut row,
            &mut b,
        );
        push(
            &[(iv + k + 1, 1.0), (iv + k, -1.0), (ia + k, -h)],
            0.0,
            &mut row,
            &mut b,
        );
    }
    let n_eq = row;
    let c = p.comfort;
    let jh = (c.jerk as f64) * h;
    for k in 0..=n {
        push(&[(iv + k, -1.0)], 0.0, &mut row, &mut b);
        push(&[(ia + k, 1.0)], c.a_max as f64, &mut row, &mut b);
        push(&[(ia + k, -1.0)], -(c.a_min as f64), &mut row, &mut b);
        if k < n {
            push(&[(ia + k + 1, 1.0), (ia + k, -1.0)], jh, &mut row, &mut b);
            push(&[(ia + k + 1, -1.0), (ia + k, 1.0)], jh, &mut row, &mut b);
        }
    }
    // Continuity with the current acceleration is soft too: a previous plan may end braking
    // into a standstill that no jerk-limited continuation can follow exactly.
    let mut slack = islack;
    push(
        &[(ia, 1.0), (slack, -1.0)],
        p.a0 as f64 + jh,
        &mut row,
        &mut b,
    );
    push(
        &[(ia, -1.0), (slack, -1.0)],
        -(p.a0 as f64) + jh,
        &mut row,
        &mut b,
    );
    slack += 1;
    for k in 0..=n {
        push(
            &[(iv + k, 1.0), (slack, -1.0)],
            p.v_max[k] as f64,
            &mut row,
            &mut b,
        );
        slack += 1;
    }
    for &(k, s_max) in &p.stops {
        push(
            &[(is + k, 1.0), (slack, -1.0)],
            s_max as f64,
            &mut row,
            &mut b,
        );
        slack += 1;
    }
    for &(k, lim) in &p.follow {
        let hw = p.headway as f64;
        push(
            &[(is + k, 1.0), (iv + k, hw), (slack, -1.0)],
            lim as f64,
            &mut row,
            &mut b,
        );
        slack += 1;
    }
    for j in 0..n_soft {
        push(&[(islack + j, -1.0)], 0.0, &mut row, &mut b);
    }
    let amat = CscMatrix::new_from_triplets(row, nx, ai, aj, av);
    let cones = [
        SupportedConeT::ZeroConeT(n_eq),
        SupportedConeT::NonnegativeConeT(row - n_eq),
    ];
    let settings = DefaultSettings {
        verbose: false,
        ..DefaultSettings::default()
    };
    let mut solver = DefaultSolver::new(&pmat, &q, &amat, &b, &cones, settings)
        .map_err(|e| Error::Data(format!("speed QP setup: {e:?}")))?;
    solver.solve();
    let status = solver.solution.status;
    if !matches!(status, SolverStatus::Solved | SolverStatus::AlmostSolved) {
        return Err(Error::Data(format!("speed QP: clarabel status {status:?}")));
    }
    let x = &solver.solution.x;
    let get = |o: usize| (0..=n).map(|k| x[o + k] as f32).collect::<Vec<_>>();
    let max_slack = (0..n_soft)
        .map(|j| x[islack + j] as f32)
        .fold(0.0f32, f32::max);
    Ok(SpeedProfile {
        s: get(is),
        v: get(iv).into_iter().map(|v| v.max(0.0)).collect(),
        a: get(ia),
        max_slack,
    })
}

/// Speed limit at route arc length `s` from the curvature of the drive line nearby (lateral
/// acceleration, yaw rate and the curvature rate's contribution to yaw acceleration).
fn curve_speed_limit(w: &World, s: f32) -> f32 {
    let mut v = w.v_cruise + 2.0;
    let step = w.drive.step;
    let mut x = s - 4.0;
    while x <= s + 6.0 {
        let k = w.drive.kappa_at(x).abs();
        let dk = (w.drive.kappa_at(x + step) - w.drive.kappa_at(x)).abs() / step;
        if k > 1e-4 {
            v = v.min((LAT_ACCEL / k).sqrt()).min(YAW_RATE / k);
        }
        if dk > 1e-6 {
            v = v.min((YAW_ACCEL_FROM_CURVATURE / dk).sqrt());
        }
        x += step;
    }
    v
}

/// Gap the ego keeps to a lead agent of `lead_len`: bumper-to-bumper 2.5 m plus 1 s headway.
pub const FOLLOW_GAP: f32 = 2.5;
pub const HEADWAY: f32 = 1.0;

/// Pull towards an active stop line (see `SpeedProblem::pull`).
pub const STOP_PULL: f32 = 1.0;
/// Replanning period of the expert (s).
pub const REPLAN_S: f32 = 0.5;
/// Shortest horizon a replan looks ahead (s), also past the end of the scene.
pub const MIN_HORIZON_S: f32 = 4.0;
/// Longest horizon a replan looks ahead (s): to the end of a short scene, 10 s in a long log.
pub const MAX_HORIZON_S: f32 = 10.0;

/// Plan the ego's drive through `w` as a receding-horizon expert: every `REPLAN_S` it solves
/// the speed QP from its current state (s, v, a) and executes the first part. It knows the
/// leads' motion (a cut-in's too, from the moment it enters the ego lane), but not the
/// future of lights and crosswalks: a gate blocked now is assumed blocked for the whole
/// horizon, a gate open now is ignored until it blocks. A
/// conditional gate (light, crosswalk) the ego cannot stop for comfortably (the stop would
/// need slack) is committed to and passed, as a driver does on a late yellow.
/// Returns route arc length relative to `EGO_S0`, speed and acceleration per fine step.
pub fn plan_expert(w: &World) -> Result<SpeedProfile> {
    let n = w.steps;
    let h = w.h;
    let replan = ((REPLAN_S / h).round() as usize).max(1);
    let min_h = ((MIN_HORIZON_S / h).round() as usize).max(2);
    let max_h = ((MAX_HORIZON_S / h).round() as usize).max(min_h);
    let (mut s, mut v, mut a) = (vec![0.0f32], vec![w.ego_v0], vec![]);
    let mut predicted: Vec<f32> = (0..=n).map(|k| w.ego_v0 * k as f32 * h).collect();
    let mut go = vec![false; w.gates.len()];
    let mut max_slack = 0.0f32;
    let lead_at = |s_lead: &[f32], k: usize| {
        let last = s_lead.len() - 1;
        let vel = (s_lead[last] - s_lead[last.saturating_sub(1)]) / h;
        s_lead[k.min(last)] + vel * k.saturating_sub(last) as f32 * h
    };
    let mut k0 = 0;
    while k0 < n {
        let horizon = (n - k0).clamp(min_h, max_h);
        let here = s[k0];
        let pred = |j: usize| {
            let k = k0 + j;
            if k <= n {
                predicted[k]
            } else {
                predicted[n] + v[k0].max(1.0) * (k - n) as f32 * h
            }
        };
        let mut follow = vec![];
        for lead in &w.leads {
            let gap = w.agents[lead.agent].length / 2.0 + EGO_SIZE[0] / 2.0 + FOLLOW_GAP;
            for j in (1..=horizon).filter(|&j| k0 + j >= lead.from) {
                follow.push((j, lead_at(&lead.s, k0 + j) - EGO_S0 - here - gap));
            }
        }
        let mut v_max: Vec<f32> = (0..=horizon)
            .map(|j| curve_speed_limit(w, EGO_S0 + pred(j)))
            .collect();
        let mut sol;
        let mut refined = false;
        loop {
            let mut stops = vec![];
            let mut used = vec![];
            for (gi, g) in w.gates.iter().enumerate() {
                // A gate counts as passed only once the ego is clearly beyond it (not when standing at it).
                if !go[gi] && g.s > EGO_S0 + here - 0.5 && g.blocked[k0] {
                    used.push(gi);
                    stops.extend((0..=horizon).map(|j| (j, g.s - EGO_S0 - here)));
                }
            }
            // Approaching a stop, quadratic speed tracking would brake early and creep; instead
            // reward progress (capped at the cruise speed) so the ego drives up and stops.
            let stopping = !stops.is_empty();
            let problem = SpeedProblem {
                pull: if stopping { STOP_PULL } else { 0.0 },
                w_speed: if stopping { 0.05 } else { 1.0 },
                v_max: if stopping {
                    v_max.iter().map(|&x| x.min(w.v_cruise)).collect()
                } else {
                    v_max.clone()
                },
                h,
                steps: horizon,
                v0: v[k0].max(0.0),
                a0: if k0 == 0 { 0.0 } else { a[k0 - 1] },
                v_ref: w.v_cruise,
                stops,
                follow: follow.clone(),
                headway: HEADWAY,
                comfort: QP_COMFORT,
            };
            sol = solve_speed_profile(&problem)?;
            if sol.max_slack > 0.05 {
                // Commit to passing conditional gates the ego cannot stop for.
                let mut dropped = false;
                for &gi in &used {
                    let g = &w.gates[gi];
                    if g.conditional && sol.s.iter().any(|&x| EGO_S0 + here + x > g.s + 0.02) {
                        go[gi] = true;
                        dropped = true;
                    }
                }
                if dropped {
                    continue;
                }
            }
            // Curve limits at the planned (not the guessed) positions, once.
            let better: Vec<f32> = (0..=horizon)
                .map(|j| curve_speed_limit(w, EGO_S0 + here + sol.s[j]))
                .collect();
            let change = better
                .iter()
                .zip(&v_max)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            if refined || change < 0.2 {
                break;
            }
            v_max = better;
            refined = true;
        }
        let run = replan.min(n - k0);
        for j in 1..=run {
            s.push(here + sol.s[j]);
            v.push(sol.v[j]);
            a.push(sol.a[j - 1]);
        }
        for j in 1..=horizon.min(n - k0) {
            predicted[k0 + j] = here + sol.s[j];
        }
        max_slack = max_slack.max(sol.max_slack);
        k0 += run;
    }
    a.push(*a.last().unwrap_or(&0.0));
    Ok(SpeedProfile { s, v, a, max_slack })
}
