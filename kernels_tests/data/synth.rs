//! Random driving samples for the data tests and the loader bench (no world generator
//! needed): smooth images (so JPEG is meaningful), random mask bits, plans and geometry.
#![allow(dead_code)]
use ntr::data::*;

/// The crate's SplitMix64 with the helpers these generators use.
pub struct SplitMix(ntr::rng::Rng);
impl SplitMix {
    pub fn new(seed: u64) -> Self {
        SplitMix(ntr::rng::Rng::new(seed))
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }
    /// Uniform in [-1, 1).
    pub fn f(&mut self) -> f32 {
        self.0.uniform() * 2.0 - 1.0
    }
    pub fn below(&mut self, n: u64) -> u64 {
        self.next_u64() % n
    }
}

fn pose(r: &mut SplitMix, s: f32) -> Pose2 {
    Pose2 {
        x: r.f() * s,
        y: r.f() * s,
        heading: r.f() * 3.0,
    }
}

pub fn traj(r: &mut SplitMix, n: usize, dt: f32) -> Trajectory {
    Trajectory {
        dt,
        poses: (0..n).map(|_| pose(r, 30.0)).collect(),
    }
}

/// `sizes[v]` = (width, height) of camera v; names from CAMERA_NAMES.
pub fn sample(seed: u64, t: u64, sizes: &[(u32, u32)], masks: bool) -> Sample {
    let mut r = SplitMix::new(seed);
    let cameras = sizes
        .iter()
        .enumerate()
        .map(|(v, &(w, h))| {
            let (a, b, c) = (r.f(), r.f(), r.f());
            let mut rgb = Vec::with_capacity((w * h * 3) as usize);
            for y in 0..h {
                for x in 0..w {
                    let u = x as f32 / w as f32;
                    let q = y as f32 / h as f32;
                    for ch in 0..3 {
                        let s = 0.5 + 0.4 * ((u * 3.0 * (a + ch as f32)) + q * 2.0 * b + c).sin();
                        rgb.push((s * 255.0) as u8);
                    }
                }
            }
            // Random bits in 4x4 blocks: exercises every bit, compresses like real masks.
            let mask_bits = if masks {
                let bw = w.div_ceil(4);
                let blocks: Vec<u8> = (0..bw * h.div_ceil(4))
                    .map(|_| r.next_u64() as u8)
                    .collect();
                (0..w * h)
                    .map(|i| blocks[((i / w / 4) * bw + (i % w) / 4) as usize])
                    .collect()
            } else {
                Vec::new()
            };
            let rot = glam::Quat::from_rotation_z(r.f()) * glam::Quat::from_rotation_x(r.f());
            CameraImage {
                calib: CameraCalib {
                    name: CAMERA_NAMES[v % 4].to_string() + &"x".repeat(v / 4),
                    width: w,
                    height: h,
                    fx: 100.0 + r.f() * 10.0,
                    fy: 100.0 + r.f() * 10.0,
                    cx: w as f32 / 2.0 + r.f(),
                    cy: h as f32 / 2.0 + r.f(),
                    cam_to_ego: glam::Affine3A::from_rotation_translation(
                        rot,
                        glam::Vec3::new(r.f(), r.f(), 1.5 + r.f()),
                    ),
                },
                rgb,
                mask_bits,
            }
        })
        .collect();
    let command = [
        DrivingCommand::Left,
        DrivingCommand::Straight,
        DrivingCommand::Right,
        DrivingCommand::Unknown,
    ][r.below(4) as usize];
    let raters = (0..r.below(3))
        .map(|_| RaterTrajectory {
            trajectory: traj(&mut r, 20, 0.25),
            score: (r.f() + 1.0) * 5.0,
        })
        .collect();
    let geometry = (r.below(2) == 0).then(|| SceneGeometry {
        dt: 0.5,
        agents: (0..3)
            .map(|i| AgentTrack {
                kind: [
                    AgentKind::Vehicle,
                    AgentKind::Pedestrian,
                    AgentKind::Cyclist,
                ][i],
                length: 4.0 + r.f(),
                width: 2.0 + r.f(),
                poses: (0..9).map(|_| pose(&mut r, 40.0)).collect(),
            })
            .collect(),
        drivable_area: vec![(0..5)
            .map(|_| glam::Vec2::new(r.f() * 50.0, r.f() * 50.0))
            .collect()],
        route: (0..7).map(|_| glam::Vec2::new(r.f(), r.f())).collect(),
        traffic_lights: vec![TrafficLight {
            stop_line: [glam::Vec2::new(r.f(), r.f()), glam::Vec2::new(r.f(), r.f())],
            states: vec![LightState::Green, LightState::Red, LightState::Yellow],
        }],
        ego_size: [4.5, 1.9],
    });
    Sample {
        timestamp_ns: t,
        scene: format!("scene-{}", seed % 3),
        cameras,
        ego: EgoState {
            pose: pose(&mut r, 1000.0),
            velocity: [r.f() * 10.0, r.f()],
            acceleration: [r.f(), r.f()],
            command,
        },
        expert: traj(&mut r, 8, 0.5),
        raters,
        geometry,
    }
}

/// `n` samples 0.5 s apart starting at 1 s.
pub fn samples(seed: u64, n: usize, sizes: &[(u32, u32)], masks: bool) -> Vec<Sample> {
    (0..n)
        .map(|i| {
            sample(
                seed * 1000 + i as u64,
                1_000_000_000 + i as u64 * 500_000_000,
                sizes,
                masks,
            )
        })
        .collect()
}
