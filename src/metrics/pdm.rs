//! PDM scoring of trajectory proposals against a sample's `SceneGeometry` (NAVSIM v1 PDMS):
//! PDMS = NC * DAC * (5 TTC + 5 EP + 2 C) / 12.
//!
//! Two ways in, one set of checks:
//! - `Scorer` is NAVSIM's: each proposal is first driven by the simulator (`sim`: an LQR
//!   tracker on a kinematic bicycle at 10 Hz) and its simulated states are checked; EP is
//!   normalised against a reference trajectory (the expert's, simulated alike), and C comes
//!   from the simulated states (`comfort_of_states`). The score targets, `eval` and the
//!   baselines use it.
//! - `score_proposals` checks the poses as drawn (linear interpolation on a grid of
//!   <= 0.1 s), EP against the best valid proposal of the call and C from finite
//!   differences of the poses (`comfort`): the synthetic world's checks of its own expert
//!   and raters, and `refine`'s bounds.
//!
//! The checks, on the course's grid (the sample time itself, where the ego is at the
//! origin, is not scored):
//! - NC: ego box vs every agent box at the same time (agent poses interpolated, extrapolated
//!   at constant velocity past their last pose). At-fault only: not when the ego is
//!   stationary (< 0.2 m/s) or the agent's centre is behind the ego's rear bumper
//!   (rear-ended), judged at the first contact with that agent, and not for agents the ego
//!   already overlaps at the sample time. 0 for a vehicle, pedestrian or
//!   cyclist, 0.5 for a static object, else 1.
//! - DAC: all four ego corners inside the union of `drivable_area` polygons at every step
//!   (1 when there is no map). Running a red light (the ego's front-bumper midpoint crosses a
//!   stop line, in either direction, while its light is red) also sets DAC to 0
//!   (`red_light` says which).
//! - DDC: distance driven with the ego centre more than `ONCOMING_OFFSET` left of the route
//!   (i.e. in the oncoming lane): < 2 m -> 1, < 6 m -> 0.5, else 0. Reported, not in PDMS.
//! - TTC: at every step the ego box pushed forward along its heading at its current speed by
//!   0, 0.3, 0.6 and 0.9 s, against the agents at that time; any at-fault overlap -> 0.
//! - EP: progress along the route (arc length of the final pose's projection minus the
//!   origin's), normalised as each way in says.
//! - C: lon. accel in [-4.05, 2.40], |lat. accel| <= 4.89, |jerk| <= 8.37,
//!   |lon. jerk| <= 4.13, |yaw rate| <= 0.95, |yaw accel| <= 1.93.
use super::savgol::savgol;
use super::sim::{simulate, SimState, SIM_DT};
use crate::data::{AgentKind, AgentTrack, EgoState, LightState, Pose2, SceneGeometry, Trajectory};
use crate::geom::{inside_polygon, pose_at, segments_cross, wrap};
pub use crate::geom::{project_on_route, Obb};
use glam::Vec2;

pub const ONCOMING_OFFSET: f32 = 1.75;
pub const EP_MIN_PROGRESS: f32 = 5.0;
pub const TTC_HORIZONS: [f32; 4] = [0.0, 0.3, 0.6, 0.9];

#[derive(Clone, Copy, Debug)]
pub struct ComfortBounds {
    pub lon_accel: [f32; 2],
    pub lat_accel: f32,
    pub jerk: f32,
    pub lon_jerk: f32,
    pub yaw_rate: f32,
    pub yaw_accel: f32,
}

pub const COMFORT: ComfortBounds = ComfortBounds {
    lon_accel: [-4.05, 2.40],
    lat_accel: 4.89,
    jerk: 8.37,
    lon_jerk: 4.13,
    yaw_rate: 0.95,
    yaw_accel: 1.93,
};

#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct PdmScores {
    pub nc: f32,
    pub dac: f32,
    pub ddc: f32,
    pub ttc: f32,
    pub ep: f32,
    pub c: f32,
    pub pdms: f32,
    /// Raw progress along the route (m).
    pub progress: f32,
    pub red_light: bool,
    /// How far the simulated course strays from the drawn poses: the mean distance at the
    /// poses' times (m; `Scorer` only, 0 for trajectories scored as drawn). A trajectory a
    /// car can drive as drawn has a small one (the benchmark's expert: 0.13 m).
    pub track_error: f32,
}

/// Is a collision with `agent` at ego box `ego` (moving at `speed`) the ego's fault?
fn at_fault(ego: &Obb, speed: f32, agent: &Obb) -> bool {
    if speed.abs() < 0.2 {
        return false;
    }
    let [u, _] = ego.axes();
    (agent.center - ego.center).dot(u) >= -ego.half.x
}

struct Area<'a> {
    polys: Vec<(&'a [Vec2], Vec2, Vec2)>,
}

impl<'a> Area<'a> {
    fn new(polys: &'a [Vec<Vec2>]) -> Self {
        let polys = polys
            .iter()
            .filter(|p| p.len() >= 3)
            .map(|p| {
                let lo = p.iter().fold(Vec2::splat(f32::MAX), |a, &b| a.min(b));
                let hi = p.iter().fold(Vec2::splat(f32::MIN), |a, &b| a.max(b));
                (p.as_slice(), lo, hi)
            })
            .collect();
        Area { polys }
    }
    fn contains(&self, p: Vec2) -> bool {
        self.polys.is_empty()
            || self.polys.iter().any(|(poly, lo, hi)| {
                p.cmpge(*lo).all() && p.cmple(*hi).all() && inside_polygon(poly, p)
            })
    }
}

/// Comfort of `traj` starting from `ego`'s current velocity: 1 inside all bounds, else 0.
pub fn comfort(traj: &Trajectory, ego: &EgoState) -> f32 {
    comfort_within(traj, ego, &COMFORT)
}

/// `comfort` under other bounds (`refine` takes them from its caller).
pub fn comfort_within(traj: &Trajectory, ego: &EgoState, bounds: &ComfortBounds) -> f32 {
    let dt = traj.dt;
    let mut poses = vec![Pose2::default()];
    poses.extend_from_slice(&traj.poses);
    // Velocity vectors (ego frame) at t = 0 and at step midpoints, lon. speed and yaw rates.
    let mut times = vec![0.0f32];
    let mut vel = vec![Vec2::new(ego.velocity[0], ego.velocity[1])];
    let mut yaw_rate = vec![];
    for i in 0..poses.len() - 1 {
        let (a, b) = (poses[i], poses[i + 1]);
        times.push((i as f32 + 0.5) * dt);
        vel.push(Vec2::new(b.x - a.x, b.y - a.y) / dt);
        yaw_rate.push(wrap(b.heading - a.heading) / dt);
    }
    let heading_at = |i: usize| {
        if i == 0 {
            0.0
        } else {
            let (a, b) = (poses[i - 1], poses[i]);
            a.heading + wrap(b.heading - a.heading) / 2.0
        }
    };
    let lon: Vec<f32> = vel
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let h = heading_at(i);
            v.dot(Vec2::new(h.cos(), h.sin()))
        })
        .collect();
    let b = bounds;
    let mut ok = true;
    let (mut acc_t, mut acc_lon, mut acc_vec) = (vec![], vec![], vec![]);
    for i in 0..vel.len() - 1 {
        let d = times[i + 1] - times[i];
        acc_t.push((times[i] + times[i + 1]) / 2.0);
        acc_lon.push((lon[i + 1] - lon[i]) / d);
        acc_vec.push((vel[i + 1] - vel[i]) / d);
    }
    for &a in &acc_lon {
        ok &= a >= b.lon_accel[0] && a <= b.lon_accel[1];
    }
    for i in 0..acc_lon.len().saturating_sub(1) {
        let d = acc_t[i + 1] - acc_t[i];
        ok &= ((acc_lon[i + 1] - acc_lon[i]) / d).abs() <= b.lon_jerk;
        ok &= ((acc_vec[i + 1] - acc_vec[i]) / d).length() <= b.jerk;
    }
    for (i, &r) in yaw_rate.iter().enumerate() {
        ok &= r.abs() <= b.yaw_rate;
        ok &= (lon[i + 1] * r).abs() <= b.lat_accel;
    }
    for w in yaw_rate.windows(2) {
        ok &= ((w[1] - w[0]) / dt).abs() <= b.yaw_accel;
    }
    if ok {
        1.0
    } else {
        0.0
    }
}

fn agent_box(a: &AgentTrack, dt: f32, t: f32) -> Obb {
    Obb::new(pose_at(&a.poses, dt, t), a.length, a.width)
}

/// A trajectory's course through the scene on the scoring grid: poses and speeds at
/// t = h, 2h, ... (the origin at t = 0 is not scored).
struct Course {
    h: f32,
    poses: Vec<Pose2>,
    speeds: Vec<f32>,
}

impl Course {
    /// The poses as drawn: linear interpolation on a grid of <= 0.1 s, the speed of each
    /// fine step its length over its time.
    fn drawn(traj: &Trajectory) -> Course {
        let mut poses = vec![Pose2::default()];
        poses.extend_from_slice(&traj.poses);
        let sub = (traj.dt / 0.1 - 1e-4).ceil().max(1.0) as usize;
        let h = traj.dt / sub as f32;
        let fine: Vec<Pose2> = (1..=traj.poses.len() * sub)
            .map(|m| pose_at(&poses, traj.dt, m as f32 * h))
            .collect();
        let mut prev = Pose2::default();
        let speeds = fine
            .iter()
            .map(|p| {
                let v = Vec2::new(p.x - prev.x, p.y - prev.y).length() / h;
                prev = *p;
                v
            })
            .collect();
        Course {
            h,
            poses: fine,
            speeds,
        }
    }

    /// The simulated states after the first (`sim::simulate`), at their own speeds.
    fn simulated(states: &[SimState]) -> Course {
        Course {
            h: SIM_DT,
            poses: states.iter().skip(1).map(|s| s.pose).collect(),
            speeds: states.iter().skip(1).map(|s| s.speed).collect(),
        }
    }
}

/// What every proposal of one sample is scored against.
struct Scene<'a> {
    geom: &'a SceneGeometry,
    area: Area<'a>,
    /// Agents the ego does not already overlap at the sample time.
    live: Vec<&'a AgentTrack>,
    start_s: f32,
}

impl<'a> Scene<'a> {
    fn new(geom: &'a SceneGeometry) -> Scene<'a> {
        let [ego_len, ego_wid] = geom.ego_size;
        let start_box = Obb::new(Pose2::default(), ego_len, ego_wid);
        Scene {
            geom,
            area: Area::new(&geom.drivable_area),
            live: geom
                .agents
                .iter()
                .filter(|a| !a.poses.is_empty() && !start_box.overlaps(&agent_box(a, geom.dt, 0.0)))
                .collect(),
            start_s: project_on_route(&geom.route, Vec2::ZERO).0,
        }
    }

    /// NC, DAC (with red lights), DDC, TTC and the raw progress of one course; EP, C and
    /// PDMS are left to the caller.
    fn score(&self, course: &Course) -> PdmScores {
        let geom = self.geom;
        let [ego_len, ego_wid] = geom.ego_size;
        let mut sc = PdmScores {
            nc: 1.0,
            dac: 1.0,
            ddc: 1.0,
            ttc: 1.0,
            ep: 1.0,
            ..Default::default()
        };
        let Some(&last) = course.poses.last() else {
            return sc;
        };
        let live = &self.live;
        let (mut touched, mut innocent) = (vec![false; live.len()], vec![false; live.len()]);
        let mut oncoming = 0.0f32;
        let mut prev = Pose2::default();
        let front = |p: Pose2| {
            Vec2::new(
                p.x + ego_len / 2.0 * p.heading.cos(),
                p.y + ego_len / 2.0 * p.heading.sin(),
            )
        };
        for (m, (&p, &speed)) in course.poses.iter().zip(&course.speeds).enumerate() {
            let t = (m + 1) as f32 * course.h;
            let step_len = Vec2::new(p.x - prev.x, p.y - prev.y).length();
            let ebox = Obb::new(p, ego_len, ego_wid);
            for (ai, a) in live.iter().enumerate() {
                let abox = agent_box(a, geom.dt, t);
                // The first contact with an agent decides fault for the whole encounter.
                if !touched[ai] && ebox.overlaps(&abox) {
                    touched[ai] = true;
                    innocent[ai] = !at_fault(&ebox, speed, &abox);
                    if !innocent[ai] {
                        sc.nc = sc.nc.min(if a.kind == AgentKind::StaticObstacle {
                            0.5
                        } else {
                            0.0
                        });
                    }
                }
                if sc.ttc > 0.0 && !innocent[ai] {
                    for dtt in TTC_HORIZONS {
                        let q = Pose2 {
                            x: p.x + speed * dtt * p.heading.cos(),
                            y: p.y + speed * dtt * p.heading.sin(),
                            heading: p.heading,
                        };
                        let qbox = Obb::new(q, ego_len, ego_wid);
                        let abox = agent_box(a, geom.dt, t + dtt);
                        if qbox.overlaps(&abox) && at_fault(&qbox, speed, &abox) {
                            sc.ttc = 0.0;
                        }
                    }
                }
            }
            if sc.dac > 0.0 && !ebox.corners().iter().all(|&c| self.area.contains(c)) {
                sc.dac = 0.0;
            }
            for light in &geom.traffic_lights {
                let k = ((t / geom.dt).round() as usize).min(light.states.len().saturating_sub(1));
                let red = light.states.get(k) == Some(&LightState::Red);
                if red
                    && segments_cross(
                        front(prev),
                        front(p),
                        light.stop_line[0],
                        light.stop_line[1],
                    )
                {
                    sc.dac = 0.0;
                    sc.red_light = true;
                }
            }
            if !geom.route.is_empty()
                && project_on_route(&geom.route, Vec2::new(p.x, p.y)).1 > ONCOMING_OFFSET
            {
                oncoming += step_len;
            }
            prev = p;
        }
        sc.ddc = if oncoming < 2.0 {
            1.0
        } else if oncoming < 6.0 {
            0.5
        } else {
            0.0
        };
        sc.progress =
            (project_on_route(&geom.route, Vec2::new(last.x, last.y)).0 - self.start_s).max(0.0);
        sc
    }
}

fn pdms(s: &PdmScores) -> f32 {
    s.nc * s.dac * (5.0 * s.ttc + 5.0 * s.ep + 2.0 * s.c) / 12.0
}

/// Score every proposal as drawn, without simulation (see the module docs): the synthetic
/// world's checks of its own expert and raters. EP is relative to the best valid proposal
/// of the call. Proposals are in the ego frame.
pub fn score_proposals(
    geom: &SceneGeometry,
    ego: &EgoState,
    proposals: &[Trajectory],
) -> Vec<PdmScores> {
    let scene = Scene::new(geom);
    let mut out: Vec<PdmScores> = proposals
        .iter()
        .map(|traj| PdmScores {
            c: comfort(traj, ego),
            ..scene.score(&Course::drawn(traj))
        })
        .collect();
    let best = out
        .iter()
        .filter(|s| s.nc == 1.0 && s.dac == 1.0)
        .map(|s| s.progress)
        .fold(0.0f32, f32::max);
    for s in &mut out {
        s.ep = if best < EP_MIN_PROGRESS {
            1.0
        } else {
            (s.progress / best).clamp(0.0, 1.0)
        };
        s.pdms = pdms(s);
    }
    out
}

/// NAVSIM's PDM score of proposals for one sample: each proposal is first driven by the
/// simulator (`sim::simulate`) and its simulated states are scored; comfort comes from
/// those states (`comfort_of_states`); ego progress is normalised against a reference
/// trajectory (the expert's, simulated alike), so that it does not depend on which other
/// proposals are scored with it.
pub struct Scorer<'a> {
    scene: Scene<'a>,
    ego: &'a EgoState,
    /// The reference's progress (m) when it is valid (NC = DAC = 1), else 0.
    reference_progress: f32,
}

impl<'a> Scorer<'a> {
    pub fn new(geom: &'a SceneGeometry, ego: &'a EgoState, reference: &Trajectory) -> Scorer<'a> {
        let scene = Scene::new(geom);
        let r = scene.score(&Course::simulated(&simulate(reference, ego)));
        Scorer {
            scene,
            ego,
            reference_progress: r.progress * r.nc * r.dac,
        }
    }

    /// The reference's valid progress (m).
    pub fn reference_progress(&self) -> f32 {
        self.reference_progress
    }

    pub fn score(&self, traj: &Trajectory) -> PdmScores {
        let states = simulate(traj, self.ego);
        let per = traj.dt / SIM_DT;
        let gap: f32 = traj
            .poses
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let k = (((i + 1) as f32 * per).round() as usize).min(states.len() - 1);
                let q = states[k].pose;
                (p.x - q.x).hypot(p.y - q.y)
            })
            .sum();
        PdmScores {
            track_error: gap / traj.poses.len().max(1) as f32,
            ..self.score_states(&states)
        }
    }

    /// Score simulated states (`sim::simulate` of a proposal from this sample's ego).
    pub fn score_states(&self, states: &[SimState]) -> PdmScores {
        let mut s = self.scene.score(&Course::simulated(states));
        s.c = comfort_of_states(states);
        // DrivoR's rule (NAVSIM's with the reference for the best proposal): the valid
        // progress over the larger of it and the reference's; a scene where neither makes
        // `EP_MIN_PROGRESS` gives 1 to valid proposals and 0 to the rest
        let valid = s.nc * s.dac;
        let raw = s.progress * valid;
        let top = raw.max(self.reference_progress);
        s.ep = if top > EP_MIN_PROGRESS {
            raw / top
        } else if valid > 0.0 {
            1.0
        } else {
            0.0
        };
        s.pdms = pdms(&s);
        s
    }
}

/// Comfort of simulated states at `SIM_DT` as NAVSIM's `ego_is_comfortable` judges it:
/// every bound of `COMFORT` holds strictly at every state, with the quantities smoothed by
/// Savitzky-Golay filters: longitudinal acceleration, lateral acceleration and jerks from
/// one quadratic over the whole horizon, yaw rate (quadratic) and yaw acceleration (cubic)
/// over 5-state windows of the headings. NAVSIM's simulated states carry no lateral
/// acceleration (its check always passes); here it is the kinematic v * yaw rate.
pub fn comfort_of_states(states: &[SimState]) -> f32 {
    let n = states.len();
    let dt = SIM_DT as f64;
    let b = &COMFORT;
    let lon: Vec<f64> = states.iter().map(|s| s.accel as f64).collect();
    let lat: Vec<f64> = states
        .iter()
        .map(|s| s.speed as f64 * s.yaw_rate as f64)
        .collect();
    let mag: Vec<f64> = lon.iter().zip(&lat).map(|(a, l)| a.hypot(*l)).collect();
    let mut heading: Vec<f64> = Vec::with_capacity(n);
    for s in states {
        let h = s.pose.heading as f64;
        heading.push(match heading.last() {
            Some(p) => p + wrap((h - p) as f32) as f64,
            None => h,
        });
    }
    let within = |v: Vec<f64>, lo: f32, hi: f32| v.iter().all(|&x| x > lo as f64 && x < hi as f64);
    let ok = within(savgol(&lon, n, 2, 0, dt), b.lon_accel[0], b.lon_accel[1])
        && within(savgol(&lat, n, 2, 0, dt), -b.lat_accel, b.lat_accel)
        && within(savgol(&mag, n, 2, 1, dt), -b.jerk, b.jerk)
        && within(savgol(&lon, n, 2, 1, dt), -b.lon_jerk, b.lon_jerk)
        && within(savgol(&heading, 5, 3, 2, dt), -b.yaw_accel, b.yaw_accel)
        && within(savgol(&heading, 5, 2, 1, dt), -b.yaw_rate, b.yaw_rate);
    if ok {
        1.0
    } else {
        0.0
    }
}
