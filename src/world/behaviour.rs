//! What the ego must react to in its lane: a pedestrian on a crosswalk, an obstacle
//! blocking the lane (stop) or part of it (nudge around), a lead vehicle or cyclist, a
//! vehicle that overtakes and cuts in. Each adds its gate, nudge or lead to the world.
use super::agents::{car_color, cyclist, drive_along, pedestrian, poses_on, still, vehicle};
use super::path::Nudge;
use super::types::*;
use crate::data::{AgentKind, Pose2};
use crate::rng::Rng;
use glam::Vec3;

/// Maybe a crosswalk with a crossing pedestrian (not at intersections) in the stretch from
/// `base` metres ahead; its gate joins `ego_gates`.
pub fn crosswalk(rng: &mut Rng, w: &mut World, ego_gates: &mut Vec<(f32, Vec<bool>)>, base: f32) {
    let (n, h) = (w.steps + 1, w.h);
    if w.layout != Layout::Intersection && rng.uniform() < 0.35 {
        let s_cw = EGO_S0 + base + rng.range(20.0, 60.0);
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
        // About when the ego gets there (later stretches of a long log).
        let t_start = base / w.v_cruise + rng.range(0.0, 4.0);
        let speed = rng.range(1.1, 1.5);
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
            kind: GateKind::Crosswalk,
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
            kind: GateKind::Obstacle,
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
    let s = drive_along(s0, v_des, v_des, &gates, steps, h);
    a.poses = poses_on(&w.route, &s, false);
    w.agents.push(a);
    w.leads.push(Lead {
        agent: w.agents.len() - 1,
        s,
        from: 0,
    });
    w.ego_v0 = w.ego_v0.min(v_des + 3.0);
}

/// Clearance the nudging ego keeps to the obstacle it passes (m, side to side).
pub const NUDGE_CLEARANCE: f32 = 0.5;

/// Maybe (on a straight stretch from `base` metres ahead, away from junctions, gates,
/// crosswalks and other nudges) a stopped vehicle or roadworks standing partly in the ego
/// lane, its left side 0.2-0.6 m right of the lane centre: the ego eases left past it (its
/// centre stays in its own lane, its left side up to 0.55 m over the centre line) and back.
pub fn nudge_obstacle(rng: &mut Rng, w: &mut World, base: f32) {
    if rng.uniform() >= 0.3 {
        return;
    }
    let s_obs = EGO_S0 + base + rng.range(25.0, 70.0);
    let vehicle_like = rng.below(2) == 0;
    let (length, width, height, color, kind) = if vehicle_like {
        let (l, wd, ht) = (
            rng.range(4.2, 5.5),
            rng.range(1.8, 2.0),
            rng.range(1.5, 2.2),
        );
        (l, wd, ht, car_color(rng), AgentKind::Vehicle)
    } else {
        (
            3.0,
            1.4,
            1.0,
            Vec3::new(0.95, 0.5, 0.1),
            AgentKind::StaticObstacle,
        )
    };
    let left_edge = -rng.range(0.2, 0.6);
    let offset = left_edge + EGO_SIZE[1] / 2.0 + NUDGE_CLEARANCE;
    // Ease over at least 2.2 s of cruise so that lateral acceleration and yaw stay gentle.
    let ease = (2.2 * w.v_cruise).max(20.0);
    let reach = length / 2.0 + EGO_SIZE[0] / 2.0 + 1.5;
    let nudge = Nudge {
        s_in: s_obs - reach - ease,
        len_in: ease,
        s_out: s_obs + reach,
        len_out: ease,
        offset,
    };
    let (lo, hi) = (nudge.s_in - 10.0, nudge.s_out + ease + 10.0);
    // Straight and away from a junction (at an intersection: on the road beyond it).
    let straight = (0..=((hi - lo) / w.route.step) as usize).all(|i| {
        let s = lo + i as f32 * w.route.step;
        w.route.kappa_at(s).abs() < 1e-4 && !w.near_junction(w.route.offset(s, 0.0), 15.0)
    });
    let clear = w
        .crosswalks
        .iter()
        .all(|c| c.s < lo - 10.0 || c.s > hi + 10.0)
        && w.nudges
            .iter()
            .all(|o| o.s_out + o.len_out < lo || o.s_in > hi)
        && w.gates.iter().all(|g| g.s < lo || g.s > hi)
        && nudge.s_in > EGO_S0 + 1.0;
    if !straight || !clear {
        return;
    }
    let mut p = w.route.pose_at(s_obs);
    let c = w.route.offset(s_obs, left_edge - width / 2.0);
    (p.x, p.y) = (c.x, c.y);
    w.agents.push(Agent {
        kind,
        length,
        width,
        height,
        color,
        poses: still(p, w.steps + 1),
    });
    w.nudges.push(nudge);
}

/// A vehicle that overtakes in the oncoming lane and merges in front of the ego, 2-10 m
/// ahead of its front bumper, then slows to about the ego's speed; the ego keeps its gap from
/// the moment the vehicle starts to enter its lane. The merge time is drawn so that it falls
/// within the log; the ego's position then is estimated from its cruise.
pub fn cut_in(rng: &mut Rng, w: &mut World, ego_gates: &[(f32, Vec<bool>)]) {
    let (steps, h) = (w.steps, w.h);
    let t_end = steps as f32 * h;
    if rng.uniform() >= 0.4 || t_end < 6.0 {
        return;
    }
    let t_m = rng.range(1.5, t_end - 4.5);
    // The ego's arc length at t_m, cruising from v0 towards v_cruise at 1 m/s^2.
    let (mut s_e, mut v_e) = (0.0f32, w.ego_v0);
    for _ in 0..(t_m / h).round() as usize {
        v_e = (v_e + h * (w.v_cruise - v_e).clamp(-1.0, 1.0)).max(0.0);
        s_e += v_e * h;
    }
    let mut a = vehicle(rng, vec![]);
    let gap = rng.range(2.0, 10.0);
    let v_c = v_e + rng.range(2.0, 4.5);
    let v_after = (v_e + rng.range(-3.0, 1.0)).max(3.0);
    let s_m = EGO_S0 + s_e + EGO_SIZE[0] / 2.0 + a.length / 2.0 + gap;
    let k_m = (t_m / h).round() as usize;
    let gates: Vec<(f32, &[bool])> = ego_gates
        .iter()
        .map(|(s, b)| (*s - a.length / 2.0 - 0.5, &b[k_m..]))
        .collect();
    // After the merge it drives like a lead (slowing to v_after, stopping at gates).
    let after = drive_along(s_m, v_c, v_after, &gates, steps - k_m, h);
    let s: Vec<f32> = (0..=steps)
        .map(|k| {
            if k <= k_m {
                s_m - v_c * (k_m - k) as f32 * h
            } else {
                after[k - k_m]
            }
        })
        .collect();
    const MERGE_S: f32 = 3.0;
    let lateral = |k: usize| {
        let u = ((k as f32 - k_m as f32) * h / MERGE_S).clamp(0.0, 1.0);
        LANE * (1.0 - u * u * u * (10.0 - 15.0 * u + 6.0 * u * u))
    };
    a.poses = (0..=steps)
        .map(|k| {
            let (d, d_next) = (lateral(k), lateral((k + 1).min(steps)));
            let ds = (s[(k + 1).min(steps)] - s[k]).max(1e-3);
            let c = w.route.offset(s[k], d);
            let heading = w.route.pose_at(s[k]).heading
                + if k < steps {
                    ((d_next - d) / ds).atan()
                } else {
                    0.0
                };
            Pose2 {
                x: c.x,
                y: c.y,
                heading,
            }
        })
        .collect();
    // Not through a junction while it overtakes and merges.
    let merged = (k_m + (MERGE_S / h) as usize).min(steps);
    if a.poses[..=merged]
        .iter()
        .any(|p| w.near_junction(glam::Vec2::new(p.x, p.y), 5.0))
    {
        return;
    }
    let from = (0..=steps)
        .find(|&k| lateral(k) < LANE / 2.0 + a.width / 2.0 + 0.2)
        .unwrap_or(steps);
    w.agents.push(a);
    w.leads.push(Lead {
        agent: w.agents.len() - 1,
        s,
        from,
    });
}
