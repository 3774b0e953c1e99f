//! Procedural scenes: road layout (straight, curved, four-way intersection), traffic lights
//! with a phase program, moving agents (lead vehicle or cyclist, oncoming and crossing
//! traffic, pedestrians on sidewalks and crosswalks), static obstacles, signs and lighting.
//! Everything is in the world frame and sampled on a fine time grid (`h` seconds per step),
//! and deterministic given the seed.
use super::path::{Path, Piece};
use super::Rng;
use crate::data::{AgentKind, DrivingCommand, LightState, Pose2};
use glam::{Vec2, Vec3};
use std::f32::consts::{FRAC_PI_2, PI};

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

/// The expert may not pass route arc length `s` (ego centre) at the steps where `blocked`.
/// A conditional gate (light, crosswalk) only binds when the plan would cross it while blocked.
#[derive(Clone, Debug)]
pub struct Gate {
    pub s: f32,
    pub blocked: Vec<bool>,
    pub conditional: bool,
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
    pub ego_v0: f32,
    /// Desired cruise speed (m/s).
    pub v_cruise: f32,
    pub command: DrivingCommand,
    pub gates: Vec<Gate>,
    /// Lead agent index and its route arc length per step (the ego keeps a gap behind it).
    pub lead: Option<(usize, Vec<f32>)>,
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
            260.0,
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
            route,
            ego_v0: 8.0,
            v_cruise: 10.0,
            command: DrivingCommand::Straight,
            gates: vec![],
            lead: None,
        }
    }

    /// Ego-approach stop gate for a light: stop the ego centre this far before the line.
    pub fn gate_before(s_line: f32) -> f32 {
        s_line - EGO_SIZE[0] / 2.0 - 1.0
    }
}

fn still(p: Pose2, n: usize) -> Vec<Pose2> {
    vec![p; n]
}

/// Longitudinal motion of a non-ego agent along a path: relaxes to `v_des`, brakes for
/// blocked gates (its stop lines) and never passes a blocked gate. Returns s per step.
pub fn drive_along(
    s0: f32,
    v_des: f32,
    gates: &[(f32, &[bool])],
    steps: usize,
    h: f32,
) -> Vec<f32> {
    let (mut s, mut v) = (s0, v_des);
    let mut out = vec![s];
    for k in 0..steps {
        let mut a = if v_des > 0.0 {
            1.5 * (1.0 - (v / v_des).powi(4))
        } else {
            -3.0
        };
        for &(g, blocked) in gates {
            let d = g - s;
            if blocked[k] && d > -0.05 {
                let need = v * v / (2.0 * d.max(0.3));
                if need > 0.8 || d < 1.0 {
                    a = a.min(-need.min(7.0));
                }
            }
        }
        v = (v + a * h).max(0.0);
        let mut next = s + v * h;
        for &(g, blocked) in gates {
            if blocked[k + 1] && s <= g && next > g {
                next = g;
                v = 0.0;
            }
        }
        s = next;
        out.push(s);
    }
    out
}

fn poses_on(path: &Path, s: &[f32], backward: bool) -> Vec<Pose2> {
    s.iter()
        .map(|&s| {
            let mut p = path.pose_at(s);
            if backward {
                p.heading += PI;
            }
            p
        })
        .collect()
}

const CAR_COLORS: [[f32; 3]; 8] = [
    [0.80, 0.10, 0.10],
    [0.10, 0.25, 0.70],
    [0.90, 0.90, 0.90],
    [0.15, 0.15, 0.17],
    [0.55, 0.57, 0.60],
    [0.90, 0.75, 0.10],
    [0.10, 0.50, 0.25],
    [0.45, 0.20, 0.55],
];

fn car_color(rng: &mut Rng) -> Vec3 {
    Vec3::from(CAR_COLORS[rng.below(CAR_COLORS.len())])
}

fn vehicle(rng: &mut Rng, poses: Vec<Pose2>) -> Agent {
    Agent {
        kind: AgentKind::Vehicle,
        length: rng.range(4.2, 5.0),
        width: rng.range(1.8, 2.0),
        height: rng.range(1.4, 1.8),
        color: car_color(rng),
        poses,
    }
}

fn cyclist(rng: &mut Rng, poses: Vec<Pose2>) -> Agent {
    Agent {
        kind: AgentKind::Cyclist,
        length: 1.8,
        width: 0.6,
        height: 1.8,
        color: Vec3::from(CAR_COLORS[rng.below(CAR_COLORS.len())]),
        poses,
    }
}

fn pedestrian(rng: &mut Rng, poses: Vec<Pose2>) -> Agent {
    const CLOTHES: [[f32; 3]; 5] = [
        [0.20, 0.25, 0.60],
        [0.70, 0.20, 0.20],
        [0.25, 0.25, 0.25],
        [0.85, 0.80, 0.30],
        [0.30, 0.55, 0.35],
    ];
    Agent {
        kind: AgentKind::Pedestrian,
        length: 0.5,
        width: 0.6,
        height: rng.range(1.55, 1.9),
        color: Vec3::from(CLOTHES[rng.below(CLOTHES.len())]),
        poses,
    }
}

/// Ego light phase per step: `Green` always, red then green, or green-yellow-red.
fn ego_phase(rng: &mut Rng, steps: usize, h: f32) -> Vec<LightState> {
    let t_end = steps as f32 * h;
    let r = rng.uniform();
    let state_at: Box<dyn Fn(f32) -> LightState> = if r < 0.3 {
        Box::new(|_| LightState::Green)
    } else if r < 0.65 {
        let t_g = rng.range(1.0, (t_end - 1.0).max(1.5));
        Box::new(move |t| {
            if t < t_g {
                LightState::Red
            } else {
                LightState::Green
            }
        })
    } else {
        let t_y = rng.range(0.0, (t_end - 3.0).max(0.5));
        Box::new(move |t| {
            if t < t_y {
                LightState::Green
            } else if t < t_y + 2.5 {
                LightState::Yellow
            } else {
                LightState::Red
            }
        })
    };
    (0..=steps).map(|k| state_at(k as f32 * h)).collect()
}

/// Cross traffic is green only while the ego has been red for 2 s and stays red for 4 s more.
fn cross_phase(ego: &[LightState], h: f32) -> Vec<LightState> {
    let n = ego.len();
    let (back, ahead) = ((2.0 / h).round() as isize, (4.0 / h).round() as isize);
    (0..n as isize)
        .map(|k| {
            let all_red = (k - back..=k + ahead)
                .all(|j| ego[j.clamp(0, n as isize - 1) as usize] == LightState::Red);
            if all_red {
                LightState::Green
            } else {
                LightState::Red
            }
        })
        .collect()
}

/// Build a random world for `seed`, sampled over `steps` fine steps of `h` seconds.
pub fn build_world(seed: u64, steps: usize, h: f32) -> World {
    let mut rng = super::world_rng(seed);
    let n = steps + 1;
    let mut w = World::empty(steps, h);
    w.lighting = match rng.below(3) {
        0 => Lighting::SUN,
        1 => Lighting::OVERCAST,
        _ => Lighting::DUSK,
    };
    w.layout = match rng.below(10) {
        0..=2 => Layout::Straight,
        3..=5 => Layout::Curve,
        _ => Layout::Intersection,
    };
    w.v_cruise = rng.range(8.0, 13.0);
    let start = Pose2 {
        x: -EGO_S0,
        y: -LANE / 2.0,
        heading: 0.0,
    };
    let step = 0.5;
    let mut v0_cap = 12.0f32;
    // Route and roads.
    match w.layout {
        Layout::Straight => {
            w.command = if rng.below(8) == 0 {
                DrivingCommand::Unknown
            } else {
                DrivingCommand::Straight
            };
        }
        Layout::Curve => {
            let radius = rng.range(28.0, 90.0);
            let k = if rng.below(2) == 0 { 1.0 } else { -1.0 } / radius;
            let ramp = 15.0;
            let turn = rng.range(0.5, 1.5).max(ramp / radius + 0.05);
            let arc = turn / k.abs() - ramp;
            let lead_in = EGO_S0 + rng.range(5.0, 45.0);
            w.route = Path::from_pieces(
                start,
                &[
                    Piece::straight(lead_in),
                    Piece::ramp(ramp, 0.0, k),
                    Piece::ramp(arc, k, k),
                    Piece::ramp(ramp, k, 0.0),
                    Piece::straight(120.0),
                ],
                step,
            );
            w.command = DrivingCommand::Straight;
            v0_cap = (3.0 * radius).sqrt();
        }
        Layout::Intersection => {
            let nominal = rng.range(40.0, 65.0);
            let half = 8.0;
            let cmd = rng.below(3);
            let x_c;
            let (radius, ramp, sign) = match cmd {
                0 => (7.0, 4.0, 1.0),
                2 => (4.5, 3.0, -1.0),
                _ => (0.0, 0.0, 0.0),
            };
            if cmd == 1 {
                w.command = DrivingCommand::Straight;
                x_c = nominal;
            } else {
                let k = sign / radius;
                let arc = FRAC_PI_2 * radius - ramp;
                let lead_in = nominal - half + 0.5 + EGO_S0;
                w.route = Path::from_pieces(
                    start,
                    &[
                        Piece::straight(lead_in),
                        Piece::ramp(ramp, 0.0, k),
                        Piece::ramp(arc, k, k),
                        Piece::ramp(ramp, k, 0.0),
                        Piece::straight(140.0),
                    ],
                    step,
                );
                let end = *w.route.pts.last().unwrap();
                x_c = end.x - sign * LANE / 2.0;
                w.command = if cmd == 0 {
                    DrivingCommand::Left
                } else {
                    DrivingCommand::Right
                };
                v0_cap = 9.0;
            }
            let half = half.max(x_c - (nominal - half + 0.5) + 0.5);
            w.junctions.push(Junction {
                center: Vec2::new(x_c, 0.0),
                half,
            });
            w.roads.push(Road {
                center: Path::straight(
                    Pose2 {
                        x: x_c,
                        y: -140.0,
                        heading: FRAC_PI_2,
                    },
                    280.0,
                    step,
                ),
                marking: CenterMarking::DoubleYellow,
            });
        }
    }
    if w.layout != Layout::Intersection {
        w.roads[0] = Road {
            center: w.route.shifted(LANE / 2.0),
            marking: if rng.below(2) == 0 {
                CenterMarking::DashedWhite
            } else {
                CenterMarking::DoubleYellow
            },
        };
    } else {
        w.roads[0] = Road {
            center: Path::straight(
                Pose2 {
                    x: -EGO_S0 - 10.0,
                    y: 0.0,
                    heading: 0.0,
                },
                300.0,
                step,
            ),
            marking: CenterMarking::DoubleYellow,
        };
    }
    let has_lead = rng.uniform() < 0.5;
    w.ego_v0 = rng.range(2.0, 11.0).min(v0_cap);
    let near_junction = |p: Vec2, margin: f32, w: &World| {
        w.junctions.iter().any(|j| {
            (p.x - j.center.x).abs() < j.half + margin && (p.y - j.center.y).abs() < j.half + margin
        })
    };

    // Traffic lights at the intersection: ego approach plus the three others (cross phase).
    let mut ego_gates: Vec<(f32, Vec<bool>)> = vec![];
    if let Some(j) = w.junctions.first().copied() {
        let ego_states = ego_phase(&mut rng, steps, h);
        let cross_states = cross_phase(&ego_states, h);
        let (c, d) = (j.center, j.half + 0.5);
        let approaches = [
            // (stop line a, b, light pos, lamp yaw, ego phase?)
            (
                Vec2::new(c.x - d, -LANE),
                Vec2::new(c.x - d, 0.0),
                Vec2::new(c.x + d + 1.0, -LANE - 1.5),
                PI,
                true,
            ),
            (
                Vec2::new(c.x + d, LANE),
                Vec2::new(c.x + d, 0.0),
                Vec2::new(c.x - d - 1.0, LANE + 1.5),
                0.0,
                true,
            ),
            (
                Vec2::new(c.x + LANE, -d),
                Vec2::new(c.x, -d),
                Vec2::new(c.x + LANE + 1.5, d + 1.0),
                -FRAC_PI_2,
                false,
            ),
            (
                Vec2::new(c.x - LANE, d),
                Vec2::new(c.x, d),
                Vec2::new(c.x - LANE - 1.5, -d - 1.0),
                FRAC_PI_2,
                false,
            ),
        ];
        for (a, b, pos, yaw, ego_phase) in approaches {
            let states = if ego_phase {
                ego_states.clone()
            } else {
                cross_states.clone()
            };
            w.stop_lines.push([a, b]);
            w.lights.push(Light {
                pos: Vec3::new(pos.x, pos.y, 3.6),
                yaw,
                stop_line: [a, b],
                states,
            });
        }
        let s_line = c.x - d + EGO_S0;
        let blocked: Vec<bool> = ego_states.iter().map(|&s| s != LightState::Green).collect();
        ego_gates.push((s_line, blocked.clone()));
        w.gates.push(Gate {
            s: World::gate_before(s_line),
            blocked,
            conditional: true,
        });
        // Crossing traffic, one per direction at most, stopping at its own line.
        let cross_blocked: Vec<bool> = cross_states
            .iter()
            .map(|&s| s != LightState::Green)
            .collect();
        for dir in [1.0f32, -1.0] {
            if rng.uniform() < 0.6 {
                let path = Path::straight(
                    Pose2 {
                        x: c.x + dir * LANE / 2.0,
                        y: -dir * 140.0,
                        heading: dir * FRAC_PI_2,
                    },
                    280.0,
                    step,
                );
                let mut a = vehicle(&mut rng, vec![]);
                let s_gate = 140.0 - d - a.length / 2.0 - 0.5;
                let s0 = s_gate - rng.range(5.0, 50.0);
                let s = drive_along(
                    s0,
                    rng.range(6.0, 11.0),
                    &[(s_gate, &cross_blocked)],
                    steps,
                    h,
                );
                a.poses = poses_on(&path, &s, false);
                w.agents.push(a);
            }
        }
    }

    // Crosswalk with a crossing pedestrian (not at intersections).
    if w.layout != Layout::Intersection && rng.uniform() < 0.35 {
        let s_cw = EGO_S0 + rng.range(20.0, 60.0);
        w.crosswalks.push(Crosswalk {
            road: 0,
            s: s_cw,
            width: 3.0,
        });
        let right_to_left = rng.below(2) == 0;
        let (d_from, d_to) = if right_to_left {
            (-4.0, 7.5)
        } else {
            (7.5, -4.0)
        };
        let (from, to) = (w.route.offset(s_cw, d_from), w.route.offset(s_cw, d_to));
        let dir = (to - from).normalize();
        let heading = dir.y.atan2(dir.x);
        let (t_start, speed) = (rng.range(0.0, 4.0), rng.range(1.1, 1.5));
        let total = (to - from).length();
        let mut blocked = vec![];
        let poses: Vec<Pose2> = (0..n)
            .map(|k| {
                let walked = ((k as f32 * h - t_start) * speed).clamp(0.0, total);
                // Lateral position relative to the route: on the road or about to step onto it.
                let lat = d_from + (d_to - d_from) * walked / total;
                blocked.push((-2.75..=LANE + LANE / 2.0 + 0.5).contains(&lat) && walked < total);
                let p = from + dir * walked;
                Pose2 {
                    x: p.x,
                    y: p.y,
                    heading,
                }
            })
            .collect();
        w.agents.push(pedestrian(&mut rng, poses));
        let s_line = s_cw - 1.5;
        ego_gates.push((s_line, blocked.clone()));
        w.gates.push(Gate {
            s: World::gate_before(s_line),
            blocked,
            conditional: true,
        });
    }

    // An obstacle blocking the ego lane (never together with a lead).
    let mut in_lane_obstacle = false;
    if w.layout != Layout::Intersection && !has_lead && rng.uniform() < 0.2 {
        let s_obs = EGO_S0 + rng.range(22.0, 55.0);
        let p = w.route.pose_at(s_obs);
        let barrier = rng.below(2) == 0;
        let (length, width, height) = if barrier {
            (0.5, 2.2, 1.0)
        } else {
            (1.2, 1.2, 0.8)
        };
        w.agents.push(Agent {
            kind: AgentKind::StaticObstacle,
            length,
            width,
            height,
            color: if barrier {
                Vec3::new(0.85, 0.15, 0.1)
            } else {
                Vec3::new(0.5, 0.42, 0.3)
            },
            poses: still(p, n),
        });
        w.gates.push(Gate {
            s: s_obs - length / 2.0 - EGO_SIZE[0] / 2.0 - 2.5,
            blocked: vec![true; n],
            conditional: false,
        });
        in_lane_obstacle = true;
    }

    // Lead vehicle or cyclist in the ego lane.
    if has_lead && !in_lane_obstacle {
        let is_cyclist = rng.uniform() < 0.25;
        let mut a = if is_cyclist {
            cyclist(&mut rng, vec![])
        } else {
            vehicle(&mut rng, vec![])
        };
        let v_des = if is_cyclist {
            rng.range(3.0, 6.0)
        } else if rng.uniform() < 0.15 {
            0.0
        } else {
            rng.range(3.0, 11.0)
        };
        let s0 = EGO_S0 + rng.range(14.0, 35.0);
        let gates: Vec<(f32, &[bool])> = ego_gates
            .iter()
            .map(|(s, b)| (*s - a.length / 2.0 - 0.5, b.as_slice()))
            .collect();
        let s = drive_along(s0, v_des, &gates, steps, h);
        a.poses = poses_on(&w.route, &s, false);
        w.agents.push(a);
        w.lead = Some((w.agents.len() - 1, s));
        w.ego_v0 = w.ego_v0.min(v_des + 3.0);
    }

    // Oncoming traffic in the opposite lane.
    let n_oncoming = rng.below(3);
    for _ in 0..n_oncoming {
        let is_cyclist = rng.uniform() < 0.2;
        let v = if is_cyclist {
            rng.range(3.0, 6.0)
        } else {
            rng.range(5.0, 12.0)
        };
        let (path, s0) = if let Some(j) = w.junctions.first() {
            let path = Path::straight(
                Pose2 {
                    x: 300.0,
                    y: LANE / 2.0,
                    heading: PI,
                },
                400.0,
                step,
            );
            let x = rng.range(8.0, (j.center.x - j.half - 10.0).max(9.0));
            (path, 300.0 - x)
        } else {
            let opp = w.route.shifted(LANE).reversed();
            let s0 = opp.length() - (EGO_S0 + rng.range(15.0, 140.0));
            (opp, s0)
        };
        let s: Vec<f32> = (0..n).map(|k| s0 + v * k as f32 * h).collect();
        let poses = poses_on(&path, &s, false);
        let a = if is_cyclist {
            cyclist(&mut rng, poses)
        } else {
            vehicle(&mut rng, poses)
        };
        w.agents.push(a);
    }

    // Pedestrians on the sidewalks, kept away from the junction.
    let main = w.roads[0].center.clone();
    let s_ego_on_main = if w.layout == Layout::Intersection {
        EGO_S0 + 10.0
    } else {
        EGO_S0
    };
    for _ in 0..(2 + rng.below(5)) {
        let side = if rng.below(2) == 0 { 1.0 } else { -1.0 };
        let walk = main.shifted(side * (LANE + 2.0));
        let speed = rng.range(0.8, 1.6) * if rng.below(2) == 0 { 1.0 } else { -1.0 };
        let s0 = s_ego_on_main + rng.range(-10.0, 80.0);
        let s: Vec<f32> = (0..n).map(|k| s0 + speed * k as f32 * h).collect();
        let poses = poses_on(&walk, &s, speed < 0.0);
        if poses
            .iter()
            .any(|p| near_junction(Vec2::new(p.x, p.y), 3.0, &w))
        {
            continue;
        }
        let a = pedestrian(&mut rng, poses);
        w.agents.push(a);
    }

    // Roadside obstacles and parked cars right of the ego lane, and signs.
    for _ in 0..(1 + rng.below(4)) {
        let s = EGO_S0 + rng.range(5.0, 90.0);
        let kind = rng.below(3);
        let (length, width, height, color, agent_kind) = match kind {
            0 => (
                0.4,
                0.4,
                0.75,
                Vec3::new(1.0, 0.45, 0.05),
                AgentKind::StaticObstacle,
            ),
            1 => (
                2.0,
                0.5,
                1.0,
                Vec3::new(0.9, 0.9, 0.9),
                AgentKind::StaticObstacle,
            ),
            _ => (4.5, 1.9, 1.5, car_color(&mut rng), AgentKind::Vehicle),
        };
        let d = -(LANE / 2.0 + width / 2.0 + rng.range(0.2, 1.4));
        let mut p = w.route.pose_at(s);
        let c = w.route.offset(s, d);
        if near_junction(c, 6.0, &w) {
            continue;
        }
        (p.x, p.y) = (c.x, c.y);
        w.agents.push(Agent {
            kind: agent_kind,
            length,
            width,
            height,
            color,
            poses: still(p, n),
        });
    }
    for _ in 0..(1 + rng.below(3)) {
        let s = EGO_S0 + rng.range(10.0, 100.0);
        let d = if rng.below(2) == 0 {
            -(LANE / 2.0 + 3.0)
        } else {
            LANE * 1.5 + 1.5
        };
        let c = w.route.offset(s, d);
        if near_junction(c, 2.0, &w) {
            continue;
        }
        const SIGN_COLORS: [[f32; 3]; 3] = [[0.85, 0.1, 0.1], [0.1, 0.3, 0.8], [0.95, 0.95, 0.95]];
        w.signs.push(Sign {
            pos: c,
            yaw: w.route.pose_at(s).heading + PI,
            color: Vec3::from(SIGN_COLORS[rng.below(3)]),
        });
    }
    w
}
