//! Traffic lights at the intersection: the ego approach's phase program, the cross phase,
//! the four heads with their stop lines, and crossing traffic that obeys them.
use super::agents::{drive_along, poses_on, vehicle};
use super::path::Path;
use super::roads::ROAD_STEP;
use super::types::*;
use crate::data::{LightState, Pose2};
use crate::rng::Rng;
use glam::{Vec2, Vec3};
use std::f32::consts::{FRAC_PI_2, PI};

/// Ego light phase per step: `Green` always, red then green, or green-yellow-red.
/// With `waiting` (the ego starts at the stop line) always red, then green after the warm-up.
pub fn ego_phase(rng: &mut Rng, steps: usize, h: f32, waiting: bool) -> Vec<LightState> {
    let t_end = steps as f32 * h;
    let r = if waiting { 0.5 } else { rng.uniform() };
    let state_at: Box<dyn Fn(f32) -> LightState> = if r < 0.3 {
        Box::new(|_| LightState::Green)
    } else if r < 0.65 {
        let t_g = if waiting {
            rng.range(WARM_UP_S + 0.5, (t_end - 2.0).max(3.0))
        } else {
            rng.range(1.0, (t_end - 1.0).max(1.5))
        };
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
pub fn cross_phase(ego: &[LightState], h: f32) -> Vec<LightState> {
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

/// Lights and crossing traffic at the first junction of `w` (none without a junction).
/// Returns the ego's light gates (stop line arc length, blocked per step) for agents ahead of it.
pub fn intersection_lights(rng: &mut Rng, w: &mut World) -> Vec<(f32, Vec<bool>)> {
    let (steps, h, step) = (w.steps, w.h, ROAD_STEP);
    let mut ego_gates: Vec<(f32, Vec<bool>)> = vec![];
    if let Some(j) = w.junctions.first().copied() {
        let ego_states = ego_phase(rng, steps, h, w.waiting_at_light);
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
            kind: GateKind::Light,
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
                let mut a = vehicle(rng, vec![]);
                let s_gate = 140.0 - d - a.length / 2.0 - 0.5;
                let s0 = s_gate - rng.range(5.0, 50.0);
                let v = rng.range(6.0, 11.0);
                let s = drive_along(s0, v, v, &[(s_gate, &cross_blocked)], steps, h);
                a.poses = poses_on(&path, &s, false);
                w.agents.push(a);
            }
        }
    }

    ego_gates
}
