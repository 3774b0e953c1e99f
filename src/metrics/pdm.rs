//! PDM-style scoring of trajectory proposals against a sample's `SceneGeometry`
//! (NAVSIM v1 PDMS): PDMS = NC * DAC * (5 TTC + 5 EP + 2 C) / 12.
//!
//! The proposal is checked on a fine grid (<= 0.1 s, linear interpolation between poses;
//! the sample time itself, where the ego is at the origin, is not scored):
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
//!   origin's), divided by the best progress of a valid (NC = 1 and DAC = 1) proposal in the
//!   same call, clipped to [0, 1]; 1 for all when that best is under `EP_MIN_PROGRESS` m.
//! - C: finite differences of the poses, with the ego's current velocity as the first speed
//!   sample: lon. accel in [-4.05, 2.40], |lat. accel| <= 4.89, |jerk| <= 8.37,
//!   |lon. jerk| <= 4.13, |yaw rate| <= 0.95, |yaw accel| <= 1.93.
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
}

/// Is a collision with `agent` at ego box `ego` (moving at `speed`) the ego's fault?
fn at_fault(ego: &Obb, speed: f32, agent: &Obb) -> bool {
    if speed < 0.2 {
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

/// Score every proposal (see the module docs). Proposals are in the ego frame.
pub fn score_proposals(
    geom: &SceneGeometry,
    ego: &EgoState,
    proposals: &[Trajectory],
) -> Vec<PdmScores> {
    let [ego_len, ego_wid] = geom.ego_size;
    let area = Area::new(&geom.drivable_area);
    let start_box = Obb::new(Pose2::default(), ego_len, ego_wid);
    let live: Vec<&AgentTrack> = geom
        .agents
        .iter()
        .filter(|a| !a.poses.is_empty() && !start_box.overlaps(&agent_box(a, geom.dt, 0.0)))
        .collect();
    let start_s = project_on_route(&geom.route, Vec2::ZERO).0;
    let mut out: Vec<PdmScores> = proposals
        .iter()
        .map(|traj| {
            let mut sc = PdmScores {
                nc: 1.0,
                dac: 1.0,
                ddc: 1.0,
                ttc: 1.0,
                ep: 1.0,
                c: comfort(traj, ego),
                ..Default::default()
            };
            if traj.poses.is_empty() {
                return sc;
            }
            let mut poses = vec![Pose2::default()];
            poses.extend_from_slice(&traj.poses);
            let sub = (traj.dt / 0.1 - 1e-4).ceil().max(1.0) as usize;
            let h = traj.dt / sub as f32;
            let steps = traj.poses.len() * sub;
            let (mut touched, mut innocent) = (vec![false; live.len()], vec![false; live.len()]);
            let mut oncoming = 0.0f32;
            let mut prev = Pose2::default();
            let front = |p: Pose2| {
                Vec2::new(
                    p.x + ego_len / 2.0 * p.heading.cos(),
                    p.y + ego_len / 2.0 * p.heading.sin(),
                )
            };
            for m in 1..=steps {
                let t = m as f32 * h;
                let p = pose_at(&poses, traj.dt, t);
                let step_len = Vec2::new(p.x - prev.x, p.y - prev.y).length();
                let speed = step_len / h;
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
                if sc.dac > 0.0 && !ebox.corners().iter().all(|&c| area.contains(c)) {
                    sc.dac = 0.0;
                }
                for light in &geom.traffic_lights {
                    let k =
                        ((t / geom.dt).round() as usize).min(light.states.len().saturating_sub(1));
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
            let last = *traj.poses.last().unwrap();
            sc.progress =
                (project_on_route(&geom.route, Vec2::new(last.x, last.y)).0 - start_s).max(0.0);
            sc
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
        s.pdms = s.nc * s.dac * (5.0 * s.ttc + 5.0 * s.ep + 2.0 * s.c) / 12.0;
    }
    out
}
