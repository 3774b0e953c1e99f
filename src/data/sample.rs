//! One training sample: what the model sees (cameras, ego state), what it is trained
//! towards (expert trajectory, semantic masks, rater trajectories) and what a PDM-style
//! scorer needs to score any proposal (scene geometry).
//!
//! Frames: everything except `EgoState::pose` is in the ego frame at the sample's time
//! (x forward, y left, z up, metres, heading in radians counter-clockwise from +x).

/// Semantic prompt categories, in mask-bit order: bit k of a mask pixel is category k.
pub const CATEGORIES: [&str; 8] = [
    "vehicle",
    "pedestrian",
    "cyclist",
    "drivable_area",
    "lane_marking",
    "traffic_light",
    "traffic_sign",
    "static_obstacle",
];

/// Default camera rig order.
pub const CAMERA_NAMES: [&str; 4] = ["front", "left", "right", "back"];

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DrivingCommand {
    Left = 0,
    Straight = 1,
    Right = 2,
    Unknown = 3,
}

/// Planar poses live with the geometry (a lower layer); samples hold them.
pub use crate::geom::Pose2;

/// Poses at `t = dt, 2dt, ...` after the sample time.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    pub dt: f32,
    pub poses: Vec<Pose2>,
}

/// Pinhole intrinsics plus the camera-to-ego transform.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraCalib {
    pub name: String,
    pub width: u32,
    pub height: u32,
    /// fx, fy, cx, cy in pixels.
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// Camera-to-ego rigid transform; camera axes are optical (x right, y down, z forward).
    pub cam_to_ego: glam::Affine3A,
}

#[derive(Clone, Debug, PartialEq)]
pub struct CameraImage {
    pub calib: CameraCalib,
    /// Row-major RGB8, `width * height * 3` bytes.
    pub rgb: Vec<u8>,
    /// Row-major, one byte per pixel, bit k set when category `CATEGORIES[k]` covers it.
    /// Empty when the source has no masks.
    pub mask_bits: Vec<u8>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct EgoState {
    /// World-frame pose at the sample time.
    pub pose: Pose2,
    /// Ego-frame velocity and acceleration (m/s, m/s^2).
    pub velocity: [f32; 2],
    pub acceleration: [f32; 2],
    pub command: DrivingCommand,
}

impl EgoState {
    /// The planner's 11-number input: [x, y, heading, vx, vy, ax, ay, one-hot command x 4],
    /// pose in the ego frame at the sample time (so zero), as DrivoR feeds it.
    pub fn features(&self) -> [f32; 11] {
        let mut f = [0.0; 11];
        f[3] = self.velocity[0];
        f[4] = self.velocity[1];
        f[5] = self.acceleration[0];
        f[6] = self.acceleration[1];
        f[7 + self.command as usize] = 1.0;
        f
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AgentKind {
    Vehicle,
    Pedestrian,
    Cyclist,
    StaticObstacle,
}

/// An oriented box that moves: `poses[0]` is at the sample time, then every `dt`
/// of the owning `SceneGeometry`.
#[derive(Clone, Debug, PartialEq)]
pub struct AgentTrack {
    pub kind: AgentKind,
    pub length: f32,
    pub width: f32,
    pub poses: Vec<Pose2>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LightState {
    Green,
    Yellow,
    Red,
    Unknown,
}

/// A traffic light controlling a stop line (segment a-b); `states[i]` at time `i * dt`.
#[derive(Clone, Debug, PartialEq)]
pub struct TrafficLight {
    pub stop_line: [glam::Vec2; 2],
    pub states: Vec<LightState>,
}

/// What a PDM-style scorer needs to score any proposal, in the ego frame.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneGeometry {
    pub dt: f32,
    pub agents: Vec<AgentTrack>,
    /// Closed polygons (counter-clockwise); their union is the drivable area.
    pub drivable_area: Vec<Vec<glam::Vec2>>,
    /// Route centerline the ego should follow, ordered in driving direction.
    pub route: Vec<glam::Vec2>,
    pub traffic_lights: Vec<TrafficLight>,
    /// Ego box size (length, width).
    pub ego_size: [f32; 2],
}

#[derive(Clone, Debug, PartialEq)]
pub struct RaterTrajectory {
    pub trajectory: Trajectory,
    /// 0..=10
    pub score: f32,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    /// Log time in nanoseconds.
    pub timestamp_ns: u64,
    /// Scene / log identifier.
    pub scene: String,
    pub cameras: Vec<CameraImage>,
    pub ego: EgoState,
    pub expert: Trajectory,
    pub raters: Vec<RaterTrajectory>,
    pub geometry: Option<SceneGeometry>,
}
