//! The built-in synthetic driving world: procedural scenes (`scene`), a CPU camera renderer
//! with pixel-exact semantic masks (`render`), a QP expert (`expert`) and rater trajectories.
//! `generate_scene(seed, cfg)` turns one seed into a drive of several samples (a few seconds
//! by default, a 20 s log in the benchmark preset).
pub mod agents;
pub mod behaviour;
pub mod build;
pub mod config;
pub mod expert;
pub mod gen;
pub mod lights;
pub mod path;
pub mod plan;
pub mod raters;
pub mod render;
pub mod roads;
pub mod shares;
pub mod types;

pub use crate::geom::{to_ego, to_ego_pt, wrap};
pub use crate::rng::Rng;
pub use build::world_rng;
pub use config::WorldConfig;
pub use plan::{geometry_at, plan_scene, sample_step, SceneInfo, MAX_ATTEMPTS};
pub use raters::raters;
pub use types::{World, EGO_S0, EGO_SIZE, WARM_UP_S};

use crate::data::{CameraCalib, CameraImage, Pose2, Sample, CAMERA_NAMES};
use crate::Result;
use glam::{Affine3A, Mat3, Vec3};
use plan::sample_parts;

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
