//! The proposal simulator NAVSIM scores through (navsim's `PDMSimulator`, after nuPlan's
//! two-stage controller): a proposal is not scored as drawn but as a car would drive it.
//!
//! 1. The proposal (poses at its own `dt`, the origin at t = 0 prepended) is interpolated
//!    linearly to `SIM_DT` = 0.1 s (heading along the shorter arc).
//! 2. Velocity and curvature profiles are fit to those poses by regularised least squares
//!    (displacements projected on the poses' headings; jerk penalty 1e-4, curvature-rate
//!    penalty 1e-2): nuPlan's `get_velocity_curvature_profiles_with_derivatives_from_poses`.
//! 3. Every step, an LQR tracker looks `HORIZON` steps (1 s) ahead: a longitudinal one-step LQR
//!    on speed (q 10, r 1) gives the acceleration; a lateral one on (lateral error, heading
//!    error, steering angle) (q 1, 10, 0; r 1), linearised about the speed profile and the
//!    reference curvature, gives the steering rate. Below 0.2 m/s (state and reference) a
//!    P controller (gain 0.5) brings the car to rest instead.
//! 4. A kinematic bicycle (wheel base `WHEEL_BASE`, steering within +-pi/3, first-order lags of
//!    0.2 s on acceleration and 0.05 s on steering) integrates the commands by Euler steps.
//!
//! Deviations from NAVSIM, all forced by what a sample carries: the reference point is the
//! trajectory's own pose point (the box centre here; NAVSIM's is the rear axle); the initial
//! steering angle is the one that explains the ego's lateral acceleration, atan(L a_y / v^2)
//! (NAVSIM reads it from the log); the horizon is the proposal's (5 s here, 4 s in NAVSIM).
use crate::data::{EgoState, Pose2, Trajectory};
use crate::geom::{pose_at, wrap};

/// Simulation step (s): NAVSIM's 10 Hz.
pub const SIM_DT: f32 = 0.1;
/// nuPlan's Chrysler Pacifica, the vehicle NAVSIM simulates (m).
pub const WHEEL_BASE: f64 = 3.089;
pub const MAX_STEER: f64 = std::f64::consts::FRAC_PI_3;
const ACCEL_TAU: f64 = 0.2;
const STEER_TAU: f64 = 0.05;
/// Tracker look-ahead in simulation steps.
pub const HORIZON: usize = 10;
const Q_LON: f64 = 10.0;
const R_LON: f64 = 1.0;
const Q_LAT: [f64; 3] = [1.0, 10.0, 0.0];
const R_LAT: f64 = 1.0;
const JERK_PENALTY: f64 = 1e-4;
const CURVATURE_RATE_PENALTY: f64 = 1e-2;
const INITIAL_CURVATURE_PENALTY: f64 = 1e-10;
const STOP_GAIN: f64 = 0.5;
const STOP_SPEED: f64 = 0.2;

/// The simulated car at one instant, in the ego frame of the sample.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SimState {
    pub pose: Pose2,
    /// Longitudinal speed (m/s) and acceleration (m/s^2).
    pub speed: f32,
    pub accel: f32,
    /// Front-wheel angle (rad) and the yaw rate it gives, v tan(steer) / L (rad/s).
    pub steer: f32,
    pub yaw_rate: f32,
}

#[derive(Clone, Copy, Debug, Default)]
struct State {
    x: f64,
    y: f64,
    heading: f64,
    v: f64,
    a: f64,
    steer: f64,
}

/// The car at the sample time: at the origin, the ego's longitudinal speed and acceleration,
/// and the steering angle of its lateral acceleration.
fn initial_state(ego: &EgoState) -> State {
    let v = ego.velocity[0] as f64;
    let steer = if v.abs() > 0.5 {
        (WHEEL_BASE * ego.acceleration[1] as f64 / (v * v))
            .atan()
            .clamp(-MAX_STEER, MAX_STEER)
    } else {
        0.0
    };
    State {
        v,
        a: ego.acceleration[0] as f64,
        steer,
        ..State::default()
    }
}

/// `traj` tracked from `ego`'s state: `states[k]` at t = k `SIM_DT`, from the sample time
/// (k = 0) to the proposal's last pose.
pub fn simulate(traj: &Trajectory, ego: &EgoState) -> Vec<SimState> {
    let mut s = initial_state(ego);
    let out = |s: &State| SimState {
        pose: Pose2 {
            x: s.x as f32,
            y: s.y as f32,
            heading: s.heading as f32,
        },
        speed: s.v as f32,
        accel: s.a as f32,
        steer: s.steer as f32,
        yaw_rate: (s.v * s.steer.tan() / WHEEL_BASE) as f32,
    };
    let reference = interpolate(traj);
    let mut states = vec![out(&s)];
    if reference.len() < 3 {
        return states;
    }
    let profiles = Profiles::fit(&reference);
    for i in 0..reference.len() - 1 {
        let (accel, steer_rate) = track(&s, i, &reference, &profiles);
        s = propagate(&s, accel, steer_rate);
        states.push(out(&s));
    }
    states
}

/// The proposal at `SIM_DT` from t = 0 (the origin) to its last pose, headings unwrapped.
pub fn interpolate(traj: &Trajectory) -> Vec<[f64; 3]> {
    if traj.poses.is_empty() || traj.dt <= 0.0 {
        return vec![[0.0; 3]];
    }
    let mut poses = vec![Pose2::default()];
    poses.extend_from_slice(&traj.poses);
    let t_end = traj.dt * traj.poses.len() as f32;
    let steps = (t_end / SIM_DT).round().max(1.0) as usize;
    let mut out: Vec<[f64; 3]> = Vec::with_capacity(steps + 1);
    for k in 0..=steps {
        let p = pose_at(&poses, traj.dt, (k as f32 * SIM_DT).min(t_end));
        let h = match out.last() {
            Some(prev) => prev[2] + wrap(p.heading - prev[2] as f32) as f64,
            None => p.heading as f64,
        };
        out.push([p.x as f64, p.y as f64, h]);
    }
    out
}

/// The reference's velocity and curvature profiles, one value per displacement (M = poses - 1).
struct Profiles {
    velocity: Vec<f64>,
    curvature: Vec<f64>,
}

impl Profiles {
    fn fit(poses: &[[f64; 3]]) -> Profiles {
        let m = poses.len() - 1;
        let dt = SIM_DT as f64;
        // displacement j projected on the heading of pose j: d_j = v_j dt, with
        // v_j = v_0 + dt sum_{k<j} a_k; unknowns [v_0, a_0 .. a_{M-2}], jerk penalised
        let d: Vec<f64> = (0..m)
            .map(|j| {
                let (dx, dy) = (poses[j + 1][0] - poses[j][0], poses[j + 1][1] - poses[j][1]);
                dx * poses[j][2].cos() + dy * poses[j][2].sin()
            })
            .collect();
        // A^T A is heading-free (cos^2 + sin^2 = 1): column c >= 1 enters displacements j >= c
        let suffix = |w: &[f64]| -> Vec<f64> {
            let mut s = vec![0.0; w.len() + 1];
            for j in (0..w.len()).rev() {
                s[j] = s[j + 1] + w[j];
            }
            s
        };
        // the first unknown (v_0, kappa_0) enters with dt, the others with dt^2
        let scale = |c: usize, c2: usize| dt.powi(2 + (c > 0) as i32 + (c2 > 0) as i32);
        let ones = vec![1.0; m];
        let (n_sum, d_sum) = (suffix(&ones), suffix(&d));
        let (mut ata, aty) = normal_equations(m, &n_sum, &d_sum, dt, scale);
        add_difference_penalty(&mut ata, 1, JERK_PENALTY);
        let velocity = integrate(&solve_spd(ata, aty), dt);
        // heading change j = kappa_j v_j dt, kappa_j = kappa_0 + dt sum_{k<j} kappa'_k;
        // unknowns [kappa_0, kappa'_0 .. kappa'_{M-2}], curvature rate penalised
        let dh: Vec<f64> = (0..m).map(|j| poses[j + 1][2] - poses[j][2]).collect();
        let v2: Vec<f64> = velocity.iter().map(|v| v * v).collect();
        let vdh: Vec<f64> = velocity.iter().zip(&dh).map(|(v, h)| v * h).collect();
        let (v2_sum, vdh_sum) = (suffix(&v2), suffix(&vdh));
        let (mut ata, aty) = normal_equations(m, &v2_sum, &vdh_sum, dt, scale);
        for (c, row) in ata.iter_mut().enumerate() {
            row[c] += if c == 0 {
                INITIAL_CURVATURE_PENALTY
            } else {
                CURVATURE_RATE_PENALTY
            };
        }
        let curvature = integrate(&solve_spd(ata, aty), dt);
        Profiles {
            velocity,
            curvature,
        }
    }
}

/// The normal equations of a profile whose unknowns are [start, rate_0 .. rate_{M-2}]: the
/// Gram entries `scale(c, c2) * w_sum[max(c, c2)]` and the right side `dt * r_sum[0]`, then
/// `dt^2 * r_sum[c]` (suffix sums of the weights and of the weighted targets).
fn normal_equations(
    m: usize,
    w_sum: &[f64],
    r_sum: &[f64],
    dt: f64,
    scale: impl Fn(usize, usize) -> f64,
) -> (Vec<Vec<f64>>, Vec<f64>) {
    let ata = (0..m)
        .map(|c| (0..m).map(|c2| scale(c, c2) * w_sum[c.max(c2)]).collect())
        .collect();
    let aty = (0..m)
        .map(|c| {
            if c == 0 {
                dt * r_sum[0]
            } else {
                dt * dt * r_sum[c]
            }
        })
        .collect();
    (ata, aty)
}

/// The profile from its start and rates: p_0 = x_0, p_k = p_{k-1} + dt x_k.
fn integrate(x: &[f64], dt: f64) -> Vec<f64> {
    let mut p = Vec::with_capacity(x.len());
    for (k, &xk) in x.iter().enumerate() {
        p.push(if k == 0 { xk } else { p[k - 1] + dt * xk });
    }
    p
}

/// `ata += w R^T R` for R the first differences of the unknowns `first..` (the jerk of the
/// accelerations).
fn add_difference_penalty(ata: &mut [Vec<f64>], first: usize, w: f64) {
    let m = ata.len();
    for k in first..m.saturating_sub(1) {
        ata[k][k] += w;
        ata[k + 1][k + 1] += w;
        ata[k][k + 1] -= w;
        ata[k + 1][k] -= w;
    }
}

/// Solve `a x = b` for a symmetric positive definite `a` (Cholesky; indices as in the maths).
#[allow(clippy::needless_range_loop)]
fn solve_spd(mut a: Vec<Vec<f64>>, mut b: Vec<f64>) -> Vec<f64> {
    let n = b.len();
    for j in 0..n {
        let mut d = a[j][j];
        for k in 0..j {
            d -= a[j][k] * a[j][k];
        }
        let d = d.max(1e-300).sqrt();
        a[j][j] = d;
        for i in j + 1..n {
            let mut s = a[i][j];
            for k in 0..j {
                s -= a[i][k] * a[j][k];
            }
            a[i][j] = s / d;
        }
    }
    for i in 0..n {
        for k in 0..i {
            b[i] -= a[i][k] * b[k];
        }
        b[i] /= a[i][i];
    }
    for i in (0..n).rev() {
        for k in i + 1..n {
            b[i] -= a[k][i] * b[k];
        }
        b[i] /= a[i][i];
    }
    b
}

/// The tracker's commands (acceleration, steering rate) at step `i` from state `s`.
fn track(s: &State, i: usize, reference: &[[f64; 3]], p: &Profiles) -> (f64, f64) {
    let dt = SIM_DT as f64;
    let r = reference[i];
    let (sin_r, cos_r) = r[2].sin_cos();
    let lateral = -(s.x - r[0]) * sin_r + (s.y - r[1]) * cos_r;
    let heading_err = wrap_f64(s.heading - r[2]);
    let last = p.velocity.len() - 1;
    let ref_idx = (i + HORIZON).min(last);
    let v_ref = p.velocity[ref_idx];
    if v_ref <= STOP_SPEED && s.v <= STOP_SPEED {
        return (-STOP_GAIN * (s.v - v_ref), 0.0);
    }
    // longitudinal: v_N = v_0 + (N dt) a, one-step LQR towards v_ref
    let b = HORIZON as f64 * dt;
    let accel = -(b * Q_LON * (s.v - v_ref)) / (b * Q_LON * b + R_LON);
    // lateral: compose the linear time-varying dynamics over the horizon
    let mut a_m = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let mut b_m = [0.0f64; 3];
    let mut g = [0.0f64; 3];
    for k in 0..HORIZON {
        let v = s.v + accel * dt * k as f64;
        let kappa = p.curvature[(i + k).min(ref_idx)];
        let step = [
            [1.0, v * dt, 0.0],
            [0.0, 1.0, v * dt / WHEEL_BASE],
            [0.0, 0.0, 1.0],
        ];
        a_m = mat_mul(&step, &a_m);
        b_m = mat_vec(&step, &b_m);
        b_m[2] += dt;
        g = mat_vec(&step, &g);
        g[1] -= v * kappa * dt;
    }
    let x0 = [lateral, heading_err, s.steer];
    let mut err = mat_vec(&a_m, &x0);
    for (e, gi) in err.iter_mut().zip(&g) {
        *e += gi;
    }
    err[1] = wrap_f64(err[1]);
    err[2] = wrap_f64(err[2]);
    let btqb: f64 = (0..3).map(|j| b_m[j] * Q_LAT[j] * b_m[j]).sum();
    let btqe: f64 = (0..3).map(|j| b_m[j] * Q_LAT[j] * err[j]).sum();
    (accel, -btqe / (btqb + R_LAT))
}

/// One Euler step of the kinematic bicycle with lagged actuators.
fn propagate(s: &State, accel_cmd: f64, steer_rate_cmd: f64) -> State {
    let dt = SIM_DT as f64;
    let a = s.a + dt / (dt + ACCEL_TAU) * (accel_cmd - s.a);
    let ideal_steer = s.steer + dt * steer_rate_cmd;
    let lagged = s.steer + dt / (dt + STEER_TAU) * (ideal_steer - s.steer);
    let steer_rate = (lagged - s.steer) / dt;
    State {
        x: s.x + s.v * s.heading.cos() * dt,
        y: s.y + s.v * s.heading.sin() * dt,
        heading: wrap_f64(s.heading + s.v * s.steer.tan() / WHEEL_BASE * dt),
        v: s.v + a * dt,
        a,
        steer: (s.steer + steer_rate * dt).clamp(-MAX_STEER, MAX_STEER),
    }
}

fn wrap_f64(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let r = (a + PI).rem_euclid(TAU) - PI;
    if r <= -PI {
        r + TAU
    } else {
        r
    }
}

fn mat_mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

fn mat_vec(a: &[[f64; 3]; 3], v: &[f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| (0..3).map(|k| a[i][k] * v[k]).sum())
}
