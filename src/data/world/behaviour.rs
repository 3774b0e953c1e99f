//! What the ego must react to in its lane: a pedestrian on a crosswalk, an obstacle
//! blocking the lane, a lead vehicle or cyclist. Each adds its gate or lead to the world.
use super::agents::{cyclist, drive_along, pedestrian, poses_on, still, vehicle};
use super::scene::*;
use super::Rng;
use crate::data::{AgentKind, Pose2};
use glam::Vec3;

/// Maybe a crosswalk with a crossing pedestrian (not at intersections); its gate joins `ego_gates`.
pub fn crosswalk(rng: &mut Rng, w: &mut World, ego_gates: &mut Vec<(f32, Vec<bool>)>) {
    let (n, h) = (w.steps + 1, w.h);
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
        w.agents.push(pedestrian(rng, poses));
        let s_line = s_cw - 1.5;
        ego_gates.push((s_line, blocked.clone()));
        w.gates.push(Gate {
            s: World::gate_before(s_line),
            blocked,
            conditional: true,
        });
    }
}

/// Maybe an obstacle blocking the ego lane (never together with a lead); true if placed.
pub fn blocking_obstacle(rng: &mut Rng, w: &mut World, has_lead: bool) -> bool {
    let n = w.steps + 1;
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

    in_lane_obstacle
}

/// A lead vehicle or cyclist in the ego lane that stops at the ego's gates.
pub fn lead(rng: &mut Rng, w: &mut World, ego_gates: &[(f32, Vec<bool>)]) {
    let (steps, h) = (w.steps, w.h);
    let is_cyclist = rng.uniform() < 0.25;
    let mut a = if is_cyclist {
        cyclist(rng, vec![])
    } else {
        vehicle(rng, vec![])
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
