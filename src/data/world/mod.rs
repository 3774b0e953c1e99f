//! The built-in synthetic driving world: procedural scenes (`scene`), a CPU camera renderer
//! with pixel-exact semantic masks (`render`), a QP expert (`expert`) and rater trajectories.
//! `generate_scene(seed, cfg)` turns one seed into a drive of several samples (a few seconds
//! by default, a 20 s log in the benchmark preset).
pub mod agents;
pub mod behaviour;
pub mod expert;
pub mod lights;
pub mod path;
pub mod raters;
pub mod render;
pub mod roads;
pub mod scene;
pub mod shares;

use crate::data::{
    AgentTrack, CameraCalib, CameraImage, EgoState, Pose2, Sample, SceneGeometry, TrafficLight,
    Trajectory, CAMERA_NAMES,
};
use crate::metrics::pdm;
use crate::{Error, Result};
use glam::{Affine3A, Mat3, Vec2, Vec3};
pub use scene::{World, EGO_S0, EGO_SIZE};

pub use crate::rng::Rng;

/// The world's random stream for `seed` (the crate's SplitMix64 with the world's own salt,
/// so scenes do not change with other users of the generator).
pub fn world_rng(seed: u64) -> Rng {
    Rng::new(seed ^ 0x5DEE_CE66_D1CE_4E5B ^ 0x9E37_79B9_7F4A_7C15)
}

#[derive(Clone, Debug, PartialEq)]
pub struct WorldConfig {
    /// Number of cameras: up to 4 use the front/left/right/back rig, more are spread evenly.
    pub cameras: usize,
    pub width: u32,
    pub height: u32,
    /// Expert/rater poses per trajectory and their spacing (s).
    pub horizon: usize,
    pub dt: f32,
    /// Samples per scene and their spacing (s, rounded to the planning grid).
    pub samples_per_scene: usize,
    pub sample_interval: f32,
    /// Horizontal field of view of each camera (degrees).
    pub hfov_deg: f32,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            cameras: 4,
            width: 224,
            height: 128,
            horizon: 10,
            dt: 0.5,
            samples_per_scene: 4,
            sample_interval: 1.0,
            hfov_deg: 90.0,
        }
    }
}

impl WorldConfig {
    /// Waymo-style rater-feedback setting: 20 poses at 4 Hz.
    pub fn rfs() -> Self {
        WorldConfig {
            horizon: 20,
            dt: 0.25,
            ..Default::default()
        }
    }

    fn validate(&self) -> Result<()> {
        let bad = |what: String| Err(Error::Data(format!("world config: {what}")));
        if self.cameras == 0 || self.cameras > 16 {
            return bad(format!("cameras must be 1..=16, got {}", self.cameras));
        }
        if self.width < 8 || self.height < 8 || self.width > 4096 || self.height > 4096 {
            return bad(format!(
                "image size {}x{} outside 8..=4096",
                self.width, self.height
            ));
        }
        if self.horizon == 0 || !(self.dt > 0.0 && self.dt <= 2.0) {
            return bad(format!(
                "horizon {} / dt {} (need horizon >= 1, 0 < dt <= 2)",
                self.horizon, self.dt
            ));
        }
        if self.horizon as f32 * self.dt > 12.0 {
            return bad(format!(
                "horizon {} x dt {} exceeds 12 s",
                self.horizon, self.dt
            ));
        }
        if self.samples_per_scene == 0
            || self.sample_interval.is_nan()
            || self.sample_interval <= 0.0
        {
            return bad(format!(
                "samples_per_scene {} / sample_interval {}",
                self.samples_per_scene, self.sample_interval
            ));
        }
        if !(self.hfov_deg > 10.0 && self.hfov_deg < 170.0) {
            return bad(format!("hfov_deg {} outside (10, 170)", self.hfov_deg));
        }
        Ok(())
    }

    /// Fine planning steps per trajectory step (planning grid <= 0.1 s).
    fn substeps(&self) -> usize {
        ((self.dt / 0.1) - 1e-4).ceil().max(1.0) as usize
    }
}

/// Pinhole cameras on the ego roof: front, left, right, back (or evenly spread beyond 4),
/// 1.6 m up, pitched 4 degrees down.
pub fn camera_rig(cfg: &WorldConfig) -> Vec<CameraCalib> {
    let fx = cfg.width as f32 / 2.0 / (cfg.hfov_deg.to_radians() / 2.0).tan();
    (0..cfg.cameras)
        .map(|i| {
            let (name, yaw, pos) = if cfg.cameras <= 4 {
                let yaw = [0.0f32, 90.0, -90.0, 180.0][i].to_radians();
                let pos = [
                    Vec3::new(1.6, 0.0, 1.6),
                    Vec3::new(0.6, 0.9, 1.6),
                    Vec3::new(0.6, -0.9, 1.6),
                    Vec3::new(-1.8, 0.0, 1.6),
                ][i];
                (CAMERA_NAMES[i].to_string(), yaw, pos)
            } else {
                let yaw = std::f32::consts::TAU * i as f32 / cfg.cameras as f32;
                (
                    format!("cam{i}"),
                    yaw,
                    Vec3::new(0.3 * yaw.cos(), 0.3 * yaw.sin(), 1.6),
                )
            };
            // Optical axes (x right, y down, z forward) in the ego frame for a camera looking
            // along +x, then pitch down and yaw.
            let look = Mat3::from_cols(Vec3::NEG_Y, Vec3::NEG_Z, Vec3::X);
            let rot = Mat3::from_rotation_z(yaw) * Mat3::from_rotation_y(4f32.to_radians()) * look;
            CameraCalib {
                name,
                width: cfg.width,
                height: cfg.height,
                fx,
                fy: fx,
                cx: cfg.width as f32 / 2.0,
                cy: cfg.height as f32 / 2.0,
                cam_to_ego: Affine3A::from_mat3_translation(rot, pos),
            }
        })
        .collect()
}

pub use crate::geom::{to_ego, to_ego_pt, wrap};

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
            let poly = c.band_polygon(-scene::LANE, scene::LANE, s0, s1, 2.0);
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

pub use raters::raters;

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

/// The expert drives this long before the first sample, so that every sample's ego state
/// (speed, acceleration) comes from the drive itself rather than from the world's start.
pub const WARM_UP_S: f32 = 2.0;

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
        let world = scene::build_world(world_seed, steps, h);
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
fn sample_parts(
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
        glam::Vec2::new(p.x, p.y)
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

/// A short synthetic drive: `cfg.samples_per_scene` samples `sample_interval` apart, each with
/// `cfg.cameras` rendered images and masks, ego state, QP expert, three raters and geometry.
pub fn generate_scene(seed: u64, cfg: &WorldConfig) -> Result<Vec<Sample>> {
    generate_scene_counted(seed, cfg).map(|(samples, _, _)| samples)
}

/// `generate_scene`, how many worlds were re-drawn before one was accepted, and what the
/// samples show (`shares`).
pub fn generate_scene_counted(
    seed: u64,
    cfg: &WorldConfig,
) -> Result<(Vec<Sample>, usize, shares::Behaviours)> {
    let info = plan_scene(seed, cfg)?;
    let mut seen = shares::Behaviours::default();
    let w = &info.world;
    let rig = camera_rig(cfg);
    let ego_path: Vec<Pose2> = info
        .plan
        .s
        .iter()
        .map(|&s| w.drive.pose_at(EGO_S0 + s))
        .collect();
    let map = render::GroundMap::build(w, &ego_path, 170.0);
    let mut rng = world_rng(seed ^ 0xA5A5);
    let base_ns = 1_700_000_000_000_000_000u64 + (seed % 1_000_000) * 60_000_000_000;
    let mut out = vec![];
    for i in 0..cfg.samples_per_scene {
        let (ego, geom, expert, cautious, pose) = sample_parts(&info, cfg, i);
        let k = sample_step(&info, i);
        let parts = render::parts_at(w, k);
        let cameras = rig
            .iter()
            .map(|calib| {
                let (rgb, mask_bits) = render::render_camera(w, &map, &parts, pose, calib);
                CameraImage {
                    calib: calib.clone(),
                    rgb,
                    mask_bits,
                }
            })
            .collect();
        // Into the oncoming lane's centre or off the road's right edge.
        let swerve = if rng.below(2) == 0 {
            rng.range(3.0, 4.0)
        } else {
            -rng.range(2.5, 3.5)
        };
        let raters = raters(&expert, cautious, swerve, &geom, &ego);
        seen.add(&shares::of_sample(&info, k, cfg, &expert));
        out.push(Sample {
            timestamp_ns: base_ns
                + (k as f64 * (cfg.dt as f64 / info.substeps as f64) * 1e9).round() as u64,
            scene: format!("synth-{seed:08}"),
            cameras,
            ego,
            expert,
            raters,
            geometry: Some(geom),
        });
    }
    Ok((out, info.attempt, seen))
}
