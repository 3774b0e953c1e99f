//! Agents: vehicles, cyclists and pedestrians, their longitudinal motion along paths, and
//! the traffic that does not gate the ego (oncoming, sidewalks, roadside objects, signs).
use super::path::Path;
use super::roads::ROAD_STEP;
use super::types::*;
use crate::data::{AgentKind, Pose2};
use crate::rng::Rng;
use glam::{Vec2, Vec3};
use std::f32::consts::PI;

pub fn still(p: Pose2, n: usize) -> Vec<Pose2> {
    vec![p; n]
}

/// Longitudinal motion of a non-ego agent along a path from speed `v0`: relaxes to `v_des`,
/// brakes for blocked gates (its stop lines) and never passes a blocked gate. Returns s per step.
pub fn drive_along(
    s0: f32,
    v0: f32,
    v_des: f32,
    gates: &[(f32, &[bool])],
    steps: usize,
    h: f32,
) -> Vec<f32> {
    let (mut s, mut v) = (s0, v0);
    let mut out = vec![s];
    for k in 0..steps {
        let mut a = if v_des > 0.0 {
            (1.5 * (1.0 - (v / v_des).powi(4))).max(-2.0)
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

pub fn poses_on(path: &Path, s: &[f32], backward: bool) -> Vec<Pose2> {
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

pub fn car_color(rng: &mut Rng) -> Vec3 {
    Vec3::from(CAR_COLORS[rng.below(CAR_COLORS.len())])
}

pub fn vehicle(rng: &mut Rng, poses: Vec<Pose2>) -> Agent {
    Agent {
        kind: AgentKind::Vehicle,
        length: rng.range(4.2, 5.0),
        width: rng.range(1.8, 2.0),
        height: rng.range(1.4, 1.8),
        color: car_color(rng),
        poses,
    }
}

pub fn cyclist(rng: &mut Rng, poses: Vec<Pose2>) -> Agent {
    Agent {
        kind: AgentKind::Cyclist,
        length: 1.8,
        width: 0.6,
        height: 1.8,
        color: Vec3::from(CAR_COLORS[rng.below(CAR_COLORS.len())]),
        poses,
    }
}

pub fn pedestrian(rng: &mut Rng, poses: Vec<Pose2>) -> Agent {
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

/// Oncoming vehicles and cyclists in the opposite lane (more, spread further, on a long log).
pub fn oncoming(rng: &mut Rng, w: &mut World) {
    let (n, h, step) = (w.steps + 1, w.h, ROAD_STEP);
    let extra = segments(w).len() - 1;
    let far = 140.0 + 2.0 * extra as f32 * SEGMENT;
    let n_oncoming = rng.below(3) + extra;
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
            let s0 = opp.length() - (EGO_S0 + rng.range(15.0, far));
            (opp, s0)
        };
        let s: Vec<f32> = (0..n).map(|k| s0 + v * k as f32 * h).collect();
        let poses = poses_on(&path, &s, false);
        let a = if is_cyclist {
            cyclist(rng, poses)
        } else {
            vehicle(rng, poses)
        };
        w.agents.push(a);
    }
}

/// Pedestrians walking along the sidewalks from `base` metres ahead, kept away from the junction.
pub fn sidewalk_pedestrians(rng: &mut Rng, w: &mut World, base: f32) {
    let (n, h) = (w.steps + 1, w.h);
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
        let s0 = s_ego_on_main + base + rng.range(-10.0, 80.0);
        let s: Vec<f32> = (0..n).map(|k| s0 + speed * k as f32 * h).collect();
        let poses = poses_on(&walk, &s, speed < 0.0);
        if poses
            .iter()
            .any(|p| w.near_junction(Vec2::new(p.x, p.y), 3.0))
        {
            continue;
        }
        let a = pedestrian(rng, poses);
        w.agents.push(a);
    }
}

/// Roadside obstacles and parked cars right of the ego lane, and signs, from `base` metres ahead.
pub fn roadside(rng: &mut Rng, w: &mut World, base: f32) {
    let n = w.steps + 1;
    for _ in 0..(1 + rng.below(4)) {
        let s = EGO_S0 + base + rng.range(5.0, 90.0);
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
            _ => (4.5, 1.9, 1.5, car_color(rng), AgentKind::Vehicle),
        };
        let d = -(LANE / 2.0 + width / 2.0 + rng.range(0.2, 1.4));
        let mut p = w.route.pose_at(s);
        let c = w.route.offset(s, d);
        let by_nudge = w
            .nudges
            .iter()
            .any(|nd| s > nd.s_in + nd.len_in - 8.0 && s < nd.s_out + 8.0);
        if w.near_junction(c, 6.0) || by_nudge {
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
        let s = EGO_S0 + base + rng.range(10.0, 100.0);
        let d = if rng.below(2) == 0 {
            -(LANE / 2.0 + 3.0)
        } else {
            LANE * 1.5 + 1.5
        };
        let c = w.route.offset(s, d);
        if w.near_junction(c, 2.0) {
            continue;
        }
        const SIGN_COLORS: [[f32; 3]; 3] = [[0.85, 0.1, 0.1], [0.1, 0.3, 0.8], [0.95, 0.95, 0.95]];
        w.signs.push(Sign {
            pos: c,
            yaw: w.route.pose_at(s).heading + PI,
            color: Vec3::from(SIGN_COLORS[rng.below(3)]),
        });
    }
}
