//! QP refinement of a selected trajectory (clarabel): the closest trajectory, in the ego
//! frame at the same `dt`, that meets the PDM comfort bounds (`metrics::pdm::comfort`'s
//! finite differences, shrunk by `MARGIN`) and unicycle kinematics.
//!
//! Variables per pose k = 1..N: x_k, y_k, heading th_k (th_0 = 0 and p_0 = 0 at the ego).
//! Step velocity v_k = (p_k - p_{k-1}) / dt with v_0 the ego's velocity, as the scorer takes it.
//! The heading-dependent parts are linearised about a reference (speed s_k and mid-heading
//! phi_k per step), first the raw trajectory's motion, then each solution in turn
//! (sequential convex programming, `MAX_ITERS` solves):
//! - kinematics: lon_k = v_k . u(phi_k) >= 0 and v_k . n(phi_k) = s_k ((th_{k-1} + th_k)/2 - phi_k),
//!   i.e. the step moves along its mid heading (linearised sideways part);
//! - lon. accel and lon. jerk of lon_k (linear), also from the ego's current acceleration
//!   over the first quarter step; the jerk vector of v_k as a second-order cone;
//! - yaw rate (th_k - th_{k-1}) / dt and yaw accel (linear), lat. accel |s_k yaw_k| (linear
//!   in the reference speed).
//!
//! Cost: squared distance to the raw positions plus `W_HEADING` times the squared heading
//! difference. The result must pass `pdm::comfort`; otherwise, or when clarabel reports the
//! problem infeasible or fails, the raw trajectory comes back with the reason.
use crate::data::{EgoState, Pose2, Trajectory};
use crate::geom::wrap;
use crate::metrics::pdm::{self, ComfortBounds};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};

/// Fraction of each comfort bound the QP may use (linearisation and solver tolerance).
pub const MARGIN: f32 = 0.95;
pub const MAX_ITERS: usize = 5;
/// Cost weight of heading (m^2 per rad^2) against position.
pub const W_HEADING: f64 = 0.1;

#[derive(Clone, Debug, PartialEq)]
pub enum RefineStatus {
    /// The refined trajectory meets the comfort bounds; `max_shift` is the largest position
    /// change (m) from the raw one.
    Refined { iterations: usize, max_shift: f32 },
    /// No trajectory meets the bounds from this ego state; the reason says which part.
    Infeasible(String),
    /// Bad input, a solver failure or a solution that still fails the comfort check.
    Failed(String),
}

#[derive(Clone, Debug)]
pub struct Refinement {
    /// The refined trajectory, or the raw one when refinement did not succeed.
    pub trajectory: Trajectory,
    pub status: RefineStatus,
}

impl Refinement {
    pub fn refined(&self) -> bool {
        matches!(self.status, RefineStatus::Refined { .. })
    }
}

/// A linear expression sum c_j x_j + c0 over the QP variables.
#[derive(Clone, Default)]
struct Lin {
    terms: Vec<(usize, f64)>,
    c0: f64,
}

impl Lin {
    fn var(j: usize, c: f64) -> Lin {
        Lin {
            terms: vec![(j, c)],
            c0: 0.0,
        }
    }
    fn constant(c0: f64) -> Lin {
        Lin { terms: vec![], c0 }
    }
    /// self + scale * o
    fn add(&self, o: &Lin, scale: f64) -> Lin {
        let mut out = self.clone();
        out.terms
            .extend(o.terms.iter().map(|&(j, c)| (j, c * scale)));
        out.c0 += o.c0 * scale;
        out
    }
    fn scaled(&self, s: f64) -> Lin {
        Lin::default().add(self, s)
    }
}

/// Constraint rows A x + s = b, cones in order.
#[derive(Default)]
struct Rows {
    a: Vec<(usize, usize, f64)>,
    b: Vec<f64>,
    cones: Vec<SupportedConeT<f64>>,
}

impl Rows {
    fn row(&mut self, e: &Lin, sign: f64, rhs: f64) {
        let r = self.b.len();
        self.a
            .extend(e.terms.iter().map(|&(j, c)| (r, j, sign * c)));
        self.b.push(rhs);
    }
    fn eq(&mut self, e: &Lin) {
        self.row(e, 1.0, -e.c0);
        self.cones.push(SupportedConeT::ZeroConeT(1));
    }
    /// lo <= e <= hi (either may be infinite).
    fn between(&mut self, e: &Lin, lo: f64, hi: f64) {
        if hi.is_finite() {
            self.row(e, 1.0, hi - e.c0);
            self.cones.push(SupportedConeT::NonnegativeConeT(1));
        }
        if lo.is_finite() {
            self.row(e, -1.0, e.c0 - lo);
            self.cones.push(SupportedConeT::NonnegativeConeT(1));
        }
    }
    /// |(e0, e1)| <= bound as a second-order cone.
    fn norm_le(&mut self, e: [&Lin; 2], bound: f64) {
        self.row(&Lin::default(), 1.0, bound);
        for x in e {
            self.row(x, -1.0, x.c0);
        }
        self.cones.push(SupportedConeT::SecondOrderConeT(3));
    }
}

/// Runs of one-row zero and nonnegative cones joined into one cone each.
fn merged(cones: Vec<SupportedConeT<f64>>) -> Vec<SupportedConeT<f64>> {
    use SupportedConeT::{NonnegativeConeT as Nn, ZeroConeT as Zero};
    let mut out: Vec<SupportedConeT<f64>> = vec![];
    for c in cones {
        match (out.last_mut(), &c) {
            (Some(Zero(a)), Zero(b)) | (Some(Nn(a)), Nn(b)) => *a += *b,
            _ => out.push(c),
        }
    }
    out
}

/// The reference a solve linearises about: per step k = 1..N its speed and mid heading.
struct Reference {
    speed: Vec<f64>,
    phi: Vec<f64>,
}

/// Heading offsets that follow `raw` continuously from 0 (no jumps of 2 pi).
fn unwrap(raw: impl Iterator<Item = f32>) -> Vec<f64> {
    let mut prev = 0.0f64;
    raw.map(|h| {
        prev += wrap(h - prev as f32) as f64;
        prev
    })
    .collect()
}

fn raw_reference(poses: &[Pose2], dt: f64) -> Reference {
    let mut prev = Pose2::default();
    let (mut speed, mut dirs) = (vec![], vec![]);
    let mut last_dir = 0.0f32;
    for p in poses {
        let (dx, dy) = (p.x - prev.x, p.y - prev.y);
        let len = dx.hypot(dy);
        speed.push(len as f64 / dt);
        // A step that barely moves keeps the previous direction.
        if len > 1e-3 {
            last_dir = dy.atan2(dx);
        }
        dirs.push(last_dir);
        prev = *p;
    }
    Reference {
        speed,
        phi: unwrap(dirs.into_iter()),
    }
}

/// The largest position change between `raw` and `refined`, in metres.
fn max_shift(raw: &Trajectory, refined: &Trajectory) -> f32 {
    raw.poses
        .iter()
        .zip(&refined.poses)
        .map(|(a, b)| (a.x - b.x).hypot(a.y - b.y))
        .fold(0.0f32, f32::max)
}

/// Straight ahead at the ego's current speed: the reference of the fallback start.
fn straight_reference(ego: &EgoState, n: usize) -> Reference {
    let speed = (ego.velocity[0] as f64).hypot(ego.velocity[1] as f64);
    Reference {
        speed: vec![speed; n],
        phi: vec![0.0; n],
    }
}

fn keep(raw: &Trajectory, status: RefineStatus) -> Refinement {
    Refinement {
        trajectory: raw.clone(),
        status,
    }
}

/// Refine `raw` (ego frame, poses at dt, 2dt, ...) from the ego's state under `bounds`
/// (normally `pdm::COMFORT`). Never fails: see `RefineStatus` for what came back.
pub fn refine(raw: &Trajectory, ego: &EgoState, bounds: &ComfortBounds) -> Refinement {
    let n = raw.poses.len();
    if n < 2 || raw.dt.is_nan() || raw.dt <= 0.0 {
        return keep(
            raw,
            RefineStatus::Failed(format!(
                "refine: need dt > 0 and at least 2 poses (dt {}, {n} poses)",
                raw.dt
            )),
        );
    }
    let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
    if let Some(i) = raw
        .poses
        .iter()
        .position(|p| !finite(&[p.x, p.y, p.heading]))
    {
        return keep(
            raw,
            RefineStatus::Failed(format!("refine: pose {i} is not finite")),
        );
    }
    if !finite(&ego.velocity) || !finite(&ego.acceleration) {
        return keep(
            raw,
            RefineStatus::Failed("refine: the ego velocity or acceleration is not finite".into()),
        );
    }
    let dt = raw.dt as f64;
    let mut reference = raw_reference(&raw.poses, dt);
    let target_heading = unwrap(raw.poses.iter().map(|p| p.heading));
    let mut current: Option<Vec<f64>> = None;
    let mut last_comfortable: Option<(Trajectory, usize)> = None;
    for iter in 1..=MAX_ITERS {
        let x = match solve(raw, &target_heading, ego, bounds, &reference) {
            Ok(x) => x,
            // The raw motion can be far from anything reachable (an untrained planner's
            // proposal), and the kinematics linearised about it then admit nothing: start
            // once more from the ego's own straight motion, which is reachable.
            Err(RefineStatus::Infeasible(_)) if iter == 1 => {
                reference = straight_reference(ego, n);
                match solve(raw, &target_heading, ego, bounds, &reference) {
                    Ok(x) => x,
                    Err(status) => return keep(raw, status),
                }
            }
            Err(status) => return keep(raw, status),
        };
        let traj = to_trajectory(&x, n, raw.dt);
        let change = current.as_ref().map_or(f64::INFINITY, |c| {
            c.iter()
                .zip(&x)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max)
        });
        let comfortable = pdm::comfort_within(&traj, ego, bounds) == 1.0;
        if comfortable && (change < 1e-3 || iter == MAX_ITERS) {
            let max_shift = max_shift(raw, &traj);
            return Refinement {
                trajectory: traj,
                status: RefineStatus::Refined {
                    iterations: iter,
                    max_shift,
                },
            };
        }
        if comfortable {
            last_comfortable = Some((traj, iter));
        }
        reference = solution_reference(&x, n, dt);
        current = Some(x);
    }
    // The solves did not settle; an earlier iterate that passed the check still serves.
    if let Some((traj, iterations)) = last_comfortable {
        let max_shift = max_shift(raw, &traj);
        return Refinement {
            trajectory: traj,
            status: RefineStatus::Refined {
                iterations,
                max_shift,
            },
        };
    }
    keep(
        raw,
        RefineStatus::Failed(format!(
            "refine: the solution still fails the comfort check after {MAX_ITERS} solves"
        )),
    )
}

const fn ix(k: usize) -> usize {
    3 * (k - 1)
}

fn to_trajectory(x: &[f64], n: usize, dt: f32) -> Trajectory {
    Trajectory {
        dt,
        poses: (1..=n)
            .map(|k| Pose2 {
                x: x[ix(k)] as f32,
                y: x[ix(k) + 1] as f32,
                heading: wrap(x[ix(k) + 2] as f32),
            })
            .collect(),
    }
}

fn solution_reference(x: &[f64], n: usize, dt: f64) -> Reference {
    let at = |k: usize, o: usize| if k == 0 { 0.0 } else { x[ix(k) + o] };
    let phi: Vec<f64> = (1..=n).map(|k| (at(k - 1, 2) + at(k, 2)) / 2.0).collect();
    let speed = (1..=n)
        .map(|k| {
            let (dx, dy) = (at(k, 0) - at(k - 1, 0), at(k, 1) - at(k - 1, 1));
            ((dx * phi[k - 1].cos() + dy * phi[k - 1].sin()) / dt).max(0.0)
        })
        .collect();
    Reference { speed, phi }
}

/// One convex solve about `r`; the variables, or the status to report.
fn solve(
    raw: &Trajectory,
    target_heading: &[f64],
    ego: &EgoState,
    b: &ComfortBounds,
    r: &Reference,
) -> std::result::Result<Vec<f64>, RefineStatus> {
    let n = raw.poses.len();
    let nx = 3 * n;
    let dt = raw.dt as f64;
    let m = MARGIN as f64;
    let pos = |k: usize, o: usize| {
        if k == 0 {
            Lin::constant(0.0)
        } else {
            Lin::var(ix(k) + o, 1.0)
        }
    };
    // Step velocities v_0 (the ego's) .. v_N, their times and lon. components.
    let vel: Vec<[Lin; 2]> = (0..=n)
        .map(|k| {
            if k == 0 {
                [0, 1].map(|o| Lin::constant(ego.velocity[o] as f64))
            } else {
                [0, 1].map(|o| pos(k, o).add(&pos(k - 1, o), -1.0).scaled(1.0 / dt))
            }
        })
        .collect();
    let t_vel: Vec<f64> = (0..=n)
        .map(|k| if k == 0 { 0.0 } else { (k as f64 - 0.5) * dt })
        .collect();
    let mut rows = Rows::default();
    let mut lon = vec![Lin::constant(ego.velocity[0] as f64)];
    for (k, [vx, vy]) in vel.iter().enumerate().skip(1) {
        let (s, c) = r.phi[k - 1].sin_cos();
        let l = vx.scaled(c).add(vy, s);
        let side = vx.scaled(-s).add(vy, c);
        let mid = pos(k - 1, 2).add(&pos(k, 2), 1.0).scaled(0.5);
        let slip = mid.add(&Lin::constant(-r.phi[k - 1]), 1.0);
        rows.eq(&side.add(&slip, -r.speed[k - 1]));
        rows.between(&l, 0.0, f64::INFINITY);
        lon.push(l);
    }
    // Accelerations between velocity samples, at their midpoints.
    let mut acc_lon = vec![];
    let mut acc_vec = vec![];
    let mut t_acc = vec![];
    for k in 0..n {
        let d = t_vel[k + 1] - t_vel[k];
        let a = lon[k + 1].add(&lon[k], -1.0).scaled(1.0 / d);
        rows.between(&a, (b.lon_accel[0] as f64) * m, (b.lon_accel[1] as f64) * m);
        acc_lon.push(a);
        acc_vec.push([0, 1].map(|o| vel[k + 1][o].add(&vel[k][o], -1.0).scaled(1.0 / d)));
        t_acc.push((t_vel[k] + t_vel[k + 1]) / 2.0);
    }
    let lon_jerk = b.lon_jerk as f64 * m;
    // From the ego's current acceleration to the first sample.
    let a0 = acc_lon[0]
        .add(&Lin::constant(-(ego.acceleration[0] as f64)), 1.0)
        .scaled(1.0 / t_acc[0]);
    rows.between(&a0, -lon_jerk, lon_jerk);
    for k in 0..n - 1 {
        let d = t_acc[k + 1] - t_acc[k];
        let j = acc_lon[k + 1].add(&acc_lon[k], -1.0).scaled(1.0 / d);
        rows.between(&j, -lon_jerk, lon_jerk);
        let jv = [0, 1].map(|o| acc_vec[k + 1][o].add(&acc_vec[k][o], -1.0).scaled(1.0 / d));
        rows.norm_le([&jv[0], &jv[1]], b.jerk as f64 * m);
    }
    // Yaw rate per step, lateral and yaw acceleration.
    let yaw: Vec<Lin> = (1..=n)
        .map(|k| pos(k, 2).add(&pos(k - 1, 2), -1.0).scaled(1.0 / dt))
        .collect();
    for (k, y) in yaw.iter().enumerate() {
        let mut lim = b.yaw_rate as f64 * m;
        if r.speed[k] > 1e-6 {
            lim = lim.min(b.lat_accel as f64 * m / r.speed[k]);
        }
        rows.between(y, -lim, lim);
    }
    let yaw_acc = b.yaw_accel as f64 * m;
    for w in yaw.windows(2) {
        let ya = w[1].add(&w[0], -1.0).scaled(1.0 / dt);
        rows.between(&ya, -yaw_acc, yaw_acc);
    }
    // Cost 1/2 x'Px + q'x: sum |p_k - raw_k|^2 + W_HEADING (th_k - raw th_k)^2.
    let (mut pi, mut pv, mut q) = (vec![], vec![], vec![0.0; nx]);
    for (k, p) in raw.poses.iter().enumerate() {
        let targets = [
            (p.x as f64, 1.0),
            (p.y as f64, 1.0),
            (target_heading[k], W_HEADING),
        ];
        for (o, (target, w)) in targets.into_iter().enumerate() {
            pi.push(3 * k + o);
            pv.push(2.0 * w);
            q[3 * k + o] = -2.0 * w * target;
        }
    }
    let pmat = CscMatrix::new_from_triplets(nx, nx, pi.clone(), pi, pv);
    let (ai, (aj, av)): (Vec<usize>, (Vec<usize>, Vec<f64>)) =
        rows.a.iter().map(|&(i, j, v)| (i, (j, v))).unzip();
    let amat = CscMatrix::new_from_triplets(rows.b.len(), nx, ai, aj, av);
    let settings = DefaultSettings {
        verbose: false,
        ..DefaultSettings::default()
    };
    let cones = merged(rows.cones);
    let mut solver = DefaultSolver::new(&pmat, &q, &amat, &rows.b, &cones, settings)
        .map_err(|e| RefineStatus::Failed(format!("refine: clarabel setup: {e:?}")))?;
    solver.solve();
    match solver.solution.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => Ok(solver.solution.x.clone()),
        s @ (SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible) => {
            Err(RefineStatus::Infeasible(format!(
                "refine: no trajectory meets the comfort bounds from this ego state \
                 (velocity {:?} m/s, acceleration {:?} m/s^2; clarabel {s:?})",
                ego.velocity, ego.acceleration
            )))
        }
        s => Err(RefineStatus::Failed(format!(
            "refine: clarabel status {s:?}"
        ))),
    }
}
