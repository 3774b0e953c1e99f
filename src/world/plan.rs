//! One scene's plan: the world for a seed with its expert speed profile (re-drawn until the
//! expert drives clean), and each sample's ego state, geometry, expert and cautious
//! trajectories taken from it.
use super::build::build_world;
use super::config::WorldConfig;
use super::expert;
use super::types::{World, EGO_S0, EGO_SIZE, LANE, WARM_UP_S};
use crate::data::{AgentTrack, EgoState, Pose2, SceneGeometry, TrafficLight, Trajectory};
use crate::geom::{to_ego, to_ego_pt};
use crate::metrics::pdm;
use crate::{Error, Result};
use glam::Vec2;

/// The scene geometry around the ego at fine step `k`, in its frame: agents within 100 m
/// with poses every `dt` (sub = fine steps per dt) for `horizon` steps, road polygons within
/// 120 m, the route ahead and the traffic lights.
pub fn geometry_at(
    w: &World,
    ego: Pose2,
    k: usize,
    s_ego: f32,
    sub: usize,
    horizon: usize,
    dt: f32,
) -> SceneGeometry {
    let idx = |j: usize| (k + j * sub).min(w.steps);
    let near = |p: Pose2| Vec2::new(p.x - ego.x, p.y - ego.y).length() < 100.0;
    let agents = w
        .agents
        .iter()
        .filter(|a| near(a.poses[k]))
        .map(|a| AgentTrack {
            kind: a.kind,
            length: a.length,
            width: a.width,
            poses: (0..=horizon)
                .map(|j| to_ego(ego, a.poses[idx(j)]))
                .collect(),
        })
        .collect();
    let mut drivable_area = vec![];
    for road in &w.roads {
        let c = &road.center;
        let e = Vec2::new(ego.x, ego.y);
        let (mut s0, mut s1) = (f32::MAX, f32::MIN);
        for (i, p) in c.pts.iter().enumerate() {
            if (*p - e).length() < 120.0 {
                s0 = s0.min(i as f32 * c.step);
                s1 = s1.max(i as f32 * c.step);
            }
        }
        if s1 > s0 {
            let poly = c.band_polygon(-LANE, LANE, s0, s1, 2.0);
            drivable_area.push(poly.into_iter().map(|p| to_ego_pt(ego, p)).collect());
        }
    }
    for j in &w.junctions {
        let (c, d) = (j.center, j.half);
        let sq = [
            Vec2::new(c.x - d, c.y - d),
            Vec2::new(c.x + d, c.y - d),
            Vec2::new(c.x + d, c.y + d),
            Vec2::new(c.x - d, c.y + d),
        ];
        drivable_area.push(sq.iter().map(|&p| to_ego_pt(ego, p)).collect());
    }
    let mut route = vec![];
    let mut s = (s_ego - 10.0).max(0.0);
    while s <= (s_ego + 120.0).min(w.route.length()) {
        let p = w.route.pose_at(s);
        route.push(to_ego_pt(ego, Vec2::new(p.x, p.y)));
        s += 1.0;
    }
    let traffic_lights = w
        .lights
        .iter()
        .map(|l| TrafficLight {
            stop_line: [
                to_ego_pt(ego, l.stop_line[0]),
                to_ego_pt(ego, l.stop_line[1]),
            ],
            states: (0..=horizon).map(|j| l.states[idx(j)]).collect(),
        })
        .collect();
    SceneGeometry {
        dt,
        agents,
        drivable_area,
        route,
        traffic_lights,
        ego_size: EGO_SIZE,
    }
}

/// Poses of the drive line at relative arc lengths `s` (ego centre), in the frame of `ego`.
fn along_drive(w: &World, ego: Pose2, s: impl Iterator<Item = f32>, dt: f32) -> Trajectory {
    Trajectory {
        dt,
        poses: s
            .map(|s| to_ego(ego, w.drive.pose_at(EGO_S0 + s)))
            .collect(),
    }
}

/// What `generate_scene` decided, for tests and diagnostics.
#[derive(Clone, Debug)]
pub struct SceneInfo {
    pub world: World,
    pub plan: expert::SpeedProfile,
    /// Fine steps per trajectory step and per sample interval.
    pub substeps: usize,
    pub interval_steps: usize,
    /// Which attempt (re-seeded world) was accepted.
    pub attempt: usize,
}

fn warm_steps(h: f32) -> usize {
    (WARM_UP_S / h).round() as usize
}

/// Fine step of sample `i`.
pub fn sample_step(info: &SceneInfo, i: usize) -> usize {
    warm_steps(info.world.h) + i * info.interval_steps
}

/// Worlds drawn per scene before generation gives up (each from a seed derived from the
/// scene's seed).
pub const MAX_ATTEMPTS: usize = 16;

/// Build the world for `seed` and plan the expert. A world whose expert had to break a soft
/// constraint (slack > 5 cm), collides or leaves the road, or whose QP did not solve, is
/// re-drawn from a derived seed (deterministically); after `MAX_ATTEMPTS` the last world that
/// planned is kept, and if none did, the error names the seed.
pub fn plan_scene(seed: u64, cfg: &WorldConfig) -> Result<SceneInfo> {
    cfg.validate()?;
    let sub = cfg.substeps();
    let h = cfg.dt / sub as f32;
    let interval_steps = ((cfg.sample_interval / h).round() as usize).max(1);
    let warm = warm_steps(h);
    let steps = warm + (cfg.samples_per_scene - 1) * interval_steps + cfg.horizon * sub;
    let (mut last, mut last_err) = (None, None);
    for attempt in 0..MAX_ATTEMPTS {
        let world_seed = seed
            .wrapping_mul(0x2545_F491_4F6C_DD1D)
            .wrapping_add(attempt as u64);
        let world = build_world(world_seed, steps, h);
        let plan = match expert::plan_expert(&world) {
            Ok(p) => p,
            Err(e) => {
                last_err = Some(e);
                continue;
            }
        };
        let info = SceneInfo {
            world,
            plan,
            substeps: sub,
            interval_steps,
            attempt,
        };
        if info.plan.max_slack <= 0.05 && expert_is_clean(&info, cfg) {
            return Ok(info);
        }
        last = Some(info);
    }
    last.ok_or_else(|| {
        Error::Data(format!(
            "scene seed {seed}: no world of {MAX_ATTEMPTS} planned an expert (last: {})",
            last_err.map_or(String::new(), |e| e.to_string())
        ))
    })
}

fn expert_is_clean(info: &SceneInfo, cfg: &WorldConfig) -> bool {
    (0..cfg.samples_per_scene).all(|i| {
        let (ego, geom, expert, _, _) = sample_parts(info, cfg, i);
        let sc = pdm::score_proposals(&geom, &ego, &[expert])[0];
        sc.nc == 1.0 && sc.dac == 1.0 && sc.ddc == 1.0
    })
}

/// Ego state, geometry, expert trajectory, cautious alternative and ego world pose of sample `i`.
pub(super) fn sample_parts(
    info: &SceneInfo,
    cfg: &WorldConfig,
    i: usize,
) -> (EgoState, SceneGeometry, Trajectory, Trajectory, Pose2) {
    let (w, plan, sub) = (&info.world, &info.plan, info.substeps);
    let k = sample_step(info, i);
    let s = plan.s[k];
    let pose = w.drive.pose_at(EGO_S0 + s);
    let v = plan.v[k];
    let kappa = w.drive.kappa_at(EGO_S0 + s);
    // Velocity from the motion (central difference of world positions, in the ego frame).
    let at = |k: usize| {
        let p = w.drive.pose_at(EGO_S0 + plan.s[k.min(w.steps)]);
        Vec2::new(p.x, p.y)
    };
    let vel = crate::geom::rotate_to_ego(pose.heading, (at(k + 1) - at(k - 1)) / (2.0 * w.h));
    let ego = EgoState {
        pose,
        velocity: [vel.x, vel.y],
        acceleration: [plan.a[k - 1], v * v * kappa],
        command: w.command_at(EGO_S0 + s),
    };
    let future = |j: usize| plan.s[(k + j * sub).min(w.steps)];
    let expert = along_drive(w, pose, (1..=cfg.horizon).map(future), cfg.dt);
    // Cautious: the expert's own progress on a clock that runs slower and slower,
    // t -> t - c t^2 / (2 T) (the same speed now, 30% slower at the end, never backwards).
    let (t_end, c) = (cfg.horizon as f32 * cfg.dt, 0.3);
    let s_at = |t: f32| {
        let f = t / w.h;
        let i = (f.floor() as usize).min(w.steps - k - 1);
        let u = f - i as f32;
        plan.s[k + i] + (plan.s[(k + i + 1).min(w.steps)] - plan.s[k + i]) * u
    };
    let cautious = along_drive(
        w,
        pose,
        (1..=cfg.horizon).map(|j| {
            let t = j as f32 * cfg.dt;
            s_at(t - c * t * t / (2.0 * t_end))
        }),
        cfg.dt,
    );
    let geom = geometry_at(w, pose, k, EGO_S0 + s, sub, cfg.horizon, cfg.dt);
    (ego, geom, expert, cautious, pose)
}
