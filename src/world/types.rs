//! The scene types every part of the world shares: road layout, lights, agents, gates,
//! leads, nudges and lighting, the `World` they make up, and its constants. Everything is in
//! the world frame and sampled on a fine time grid (`h` seconds per step).
use super::path::{Nudge, Path};
use crate::data::{AgentKind, DrivingCommand, LightState, Pose2};
use glam::{Vec2, Vec3};

/// Lane width; every road has one lane per direction, the ego drives in the right one.
pub const LANE: f32 = 3.5;
/// Ego box (length, width), metres.
pub const EGO_SIZE: [f32; 2] = [4.6, 2.0];
/// Ego starts this far along its route (the route reaches behind the ego).
pub const EGO_S0: f32 = 30.0;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    Straight,
    Curve,
    Intersection,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CenterMarking {
    DoubleYellow,
    DashedWhite,
}

/// A two-lane road around `center`, `LANE` per side.
#[derive(Clone, Debug)]
pub struct Road {
    pub center: Path,
    pub marking: CenterMarking,
}

/// An axis-aligned square of pavement without markings where roads meet.
#[derive(Clone, Copy, Debug)]
pub struct Junction {
    pub center: Vec2,
    pub half: f32,
}

/// A zebra crossing across `road` at arc length `s`.
#[derive(Clone, Copy, Debug)]
pub struct Crosswalk {
    pub road: usize,
    pub s: f32,
    pub width: f32,
}

/// A traffic light head (housing centre `pos`, lamps facing `yaw`) and the stop line it controls.
#[derive(Clone, Debug)]
pub struct Light {
    pub pos: Vec3,
    pub yaw: f32,
    pub stop_line: [Vec2; 2],
    /// State per fine step.
    pub states: Vec<LightState>,
}

/// A moving (or parked) box with its pose per fine step.
#[derive(Clone, Debug)]
pub struct Agent {
    pub kind: AgentKind,
    pub length: f32,
    pub width: f32,
    pub height: f32,
    pub color: Vec3,
    pub poses: Vec<Pose2>,
}

#[derive(Clone, Copy, Debug)]
pub struct Sign {
    pub pos: Vec2,
    pub yaw: f32,
    pub color: Vec3,
}

/// What a gate stops the ego for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GateKind {
    Light,
    Crosswalk,
    Obstacle,
}

/// The expert may not pass route arc length `s` (ego centre) at the steps where `blocked`.
/// A conditional gate (light, crosswalk) only binds when the plan would cross it while blocked.
#[derive(Clone, Debug)]
pub struct Gate {
    pub s: f32,
    pub blocked: Vec<bool>,
    pub conditional: bool,
    pub kind: GateKind,
}

/// An agent the ego keeps a gap behind: its route arc length per step, binding from step
/// `from` on (0 for a lead in the ego lane from the start; a cut-in's merge step otherwise).
#[derive(Clone, Debug)]
pub struct Lead {
    pub agent: usize,
    pub s: Vec<f32>,
    pub from: usize,
}

#[derive(Clone, Copy, Debug)]
pub struct Lighting {
    pub name: &'static str,
    pub sky_top: Vec3,
    pub sky_horizon: Vec3,
    pub sun_dir: Vec3,
    pub ambient: f32,
    pub diffuse: f32,
    pub tint: Vec3,
}

impl Lighting {
    pub const SUN: Lighting = Lighting {
        name: "sun",
        sky_top: Vec3::new(0.30, 0.52, 0.90),
        sky_horizon: Vec3::new(0.75, 0.85, 0.95),
        sun_dir: Vec3::new(0.42, 0.30, 0.86),
        ambient: 0.55,
        diffuse: 0.50,
        tint: Vec3::new(1.0, 1.0, 1.0),
    };
    pub const OVERCAST: Lighting = Lighting {
        name: "overcast",
        sky_top: Vec3::new(0.58, 0.60, 0.64),
        sky_horizon: Vec3::new(0.80, 0.81, 0.82),
        sun_dir: Vec3::new(0.0, 0.0, 1.0),
        ambient: 0.80,
        diffuse: 0.15,
        tint: Vec3::new(0.90, 0.92, 0.95),
    };
    pub const DUSK: Lighting = Lighting {
        name: "dusk",
        sky_top: Vec3::new(0.22, 0.18, 0.42),
        sky_horizon: Vec3::new(0.95, 0.55, 0.30),
        sun_dir: Vec3::new(-0.62, 0.50, 0.18),
        ambient: 0.40,
        diffuse: 0.45,
        tint: Vec3::new(1.0, 0.76, 0.60),
    };
}

/// A whole synthetic drive: static layout, agents and lights over time, the ego's route.
#[derive(Clone, Debug)]
pub struct World {
    pub layout: Layout,
    /// Fine time step (s) and number of steps; time index k covers 0..=steps.
    pub h: f32,
    pub steps: usize,
    pub roads: Vec<Road>,
    pub junctions: Vec<Junction>,
    pub crosswalks: Vec<Crosswalk>,
    pub stop_lines: Vec<[Vec2; 2]>,
    pub lights: Vec<Light>,
    pub agents: Vec<Agent>,
    pub signs: Vec<Sign>,
    pub lighting: Lighting,
    /// Ego lane centreline, ego centre starts at `EGO_S0`.
    pub route: Path,
    /// The line the ego centre drives: the route, shifted around `nudges` (same arc lengths).
    pub drive: Path,
    pub nudges: Vec<Nudge>,
    pub ego_v0: f32,
    /// Desired cruise speed (m/s).
    pub v_cruise: f32,
    pub command: DrivingCommand,
    pub gates: Vec<Gate>,
    /// Agents the ego keeps a gap behind (a lead, a cut-in).
    pub leads: Vec<Lead>,
    /// The route's turn at the intersection, if it turns there.
    pub turn: Option<Turn>,
    /// The ego starts close to its stop line, its light red until after the warm-up.
    pub waiting_at_light: bool,
}

/// A turn of the route at a decision point (intersection): route arc lengths (ego centre)
/// where it starts and ends, and its command.
#[derive(Clone, Copy, Debug)]
pub struct Turn {
    pub s_start: f32,
    pub s_end: f32,
    pub command: DrivingCommand,
}

/// The expert drives this long before the first sample, so that every sample's ego state
/// (speed, acceleration) comes from the drive itself rather than from the world's start.
pub const WARM_UP_S: f32 = 2.0;

/// The command is the next decision point's turn once it starts within this distance.
pub const COMMAND_LOOKAHEAD: f32 = 40.0;

impl World {
    /// Driving command at route arc length `s` (ego centre), as NAVSIM defines it: the
    /// direction the route takes at the next decision point ahead (`COMMAND_LOOKAHEAD`), until
    /// the turn is done; otherwise the world's base command (straight, or unknown).
    pub fn command_at(&self, s: f32) -> DrivingCommand {
        match self.turn {
            Some(t) if s < t.s_end && t.s_start - s <= COMMAND_LOOKAHEAD => t.command,
            _ => self.command,
        }
    }
}

impl World {
    /// An empty world: one straight road along +x, the ego route in its right lane, no agents.
    /// Tests build hand-made worlds from this.
    pub fn empty(steps: usize, h: f32) -> World {
        let route = Path::straight(
            Pose2 {
                x: -EGO_S0,
                y: -LANE / 2.0,
                heading: 0.0,
            },
            route_reach(steps, h),
            0.5,
        );
        World {
            layout: Layout::Straight,
            h,
            steps,
            roads: vec![Road {
                center: route.shifted(LANE / 2.0),
                marking: CenterMarking::DashedWhite,
            }],
            junctions: vec![],
            crosswalks: vec![],
            stop_lines: vec![],
            lights: vec![],
            agents: vec![],
            signs: vec![],
            lighting: Lighting::SUN,
            drive: route.clone(),
            nudges: vec![],
            route,
            ego_v0: 8.0,
            v_cruise: 10.0,
            command: DrivingCommand::Straight,
            gates: vec![],
            leads: vec![],
            turn: None,
            waiting_at_light: false,
        }
    }

    /// Ego-approach stop gate for a light: stop the ego centre this far before the line.
    pub fn gate_before(s_line: f32) -> f32 {
        s_line - EGO_SIZE[0] / 2.0 - 1.0
    }
}

/// Route length from its start that a drive of `steps` x `h` seconds needs: the ego's start,
/// its travel at up to 13 m/s, and the 150 m it looks and sees ahead (at least 260 m).
pub fn route_reach(steps: usize, h: f32) -> f32 {
    (EGO_S0 + 13.0 * steps as f32 * h + 150.0).max(260.0)
}

/// Distance the ego may cover before its last sample's horizon ends (cruise speed): the world
/// places its events (crosswalks, obstacles, roadside objects) along this stretch.
pub fn event_span(w: &World) -> f32 {
    (w.v_cruise * w.steps as f32 * w.h).max(60.0)
}

/// Starts (arc length beyond `EGO_S0`) of the stretches of `SEGMENT` metres that each get
/// their own draw of events; one for a short drive, more for a long log.
pub fn segments(w: &World) -> Vec<f32> {
    let span = event_span(w);
    (0..)
        .map(|i| i as f32 * SEGMENT)
        .take_while(|&b| b == 0.0 || b + 20.0 < span)
        .collect()
}

/// Length of one stretch of events along the route (m).
pub const SEGMENT: f32 = 90.0;

impl World {
    /// Is `p` within `margin` of a junction square?
    pub fn near_junction(&self, p: Vec2, margin: f32) -> bool {
        self.junctions.iter().any(|j| {
            (p.x - j.center.x).abs() < j.half + margin && (p.y - j.center.y).abs() < j.half + margin
        })
    }
}
