//! Road layouts: the ego route and the roads around it (straight, curve, four-way
//! intersection with the ego turning left, going straight or turning right).
use super::path::{Path, Piece};
use super::types::*;
use crate::data::{DrivingCommand, Pose2};
use crate::rng::Rng;
use glam::Vec2;
use std::f32::consts::FRAC_PI_2;

/// Centreline sampling of every road and route (m).
pub const ROAD_STEP: f32 = 0.5;

/// Draw lighting, layout and cruise speed, lay out the route and roads of `w`; returns the
/// highest initial ego speed the layout allows.
pub fn lay_out(rng: &mut Rng, w: &mut World) -> f32 {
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
    let step = ROAD_STEP;
    let mut v0_cap = 12.0f32;
    // Route length a drive of this duration needs (long logs go further).
    let reach = route_reach(w.steps, w.h);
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
                    Piece::straight((reach - lead_in - 2.0 * ramp - arc).max(120.0)),
                ],
                step,
            );
            w.command = DrivingCommand::Straight;
            v0_cap = (3.0 * radius).sqrt();
        }
        Layout::Intersection => {
            // Three in ten intersection scenes start waiting at a red light a few metres before
            // the stop line (a standstill at the first samples, then a start on green).
            w.waiting_at_light = rng.uniform() < 0.3;
            let nominal = if w.waiting_at_light {
                rng.range(12.0, 16.0)
            } else {
                rng.range(25.0, 60.0)
            };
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
                // `Path::from_pieces` takes whole steps per piece, so the pieces are whole
                // steps here and the curvature turns exactly 90 degrees over them: a turn a
                // fraction of a degree short (the right turn's arc was 0.07 m short) drifts
                // the long leg after it metres off the cross road, and the expert off the
                // drivable area.
                let whole = |len: f32| (len / step).round() * step;
                let arc = whole(FRAC_PI_2 * radius - ramp);
                let k = sign * FRAC_PI_2 / (ramp + arc);
                let lead_in = whole(nominal - half + 0.5 + EGO_S0);
                w.route = Path::from_pieces(
                    start,
                    &[
                        Piece::straight(lead_in),
                        Piece::ramp(ramp, 0.0, k),
                        Piece::ramp(arc, k, k),
                        Piece::ramp(ramp, k, 0.0),
                        Piece::straight((reach - lead_in - arc - 2.0 * ramp).max(140.0)),
                    ],
                    step,
                );
                let s_end = lead_in + 2.0 * ramp + arc;
                // The cross road's centre is half a lane left of the route where it leaves
                // the turn.
                x_c = w.route.pose_at(s_end).x - sign * LANE / 2.0;
                w.command = DrivingCommand::Straight;
                w.turn = Some(Turn {
                    s_start: lead_in,
                    s_end,
                    command: if cmd == 0 {
                        DrivingCommand::Left
                    } else {
                        DrivingCommand::Right
                    },
                });
                v0_cap = 9.0;
            }
            // Slow enough on arrival to stop comfortably at the stop line.
            v0_cap = v0_cap.min((5.0 * (nominal - half - 6.0).max(1.0)).sqrt());
            let half = half.max(x_c - (nominal - half + 0.5) + 0.5);
            w.junctions.push(Junction {
                center: Vec2::new(x_c, 0.0),
                half,
            });
            let cross = (reach - nominal).max(140.0);
            w.roads.push(Road {
                center: Path::straight(
                    Pose2 {
                        x: x_c,
                        y: -cross,
                        heading: FRAC_PI_2,
                    },
                    2.0 * cross,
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
                (reach + 20.0).max(300.0),
                step,
            ),
            marking: CenterMarking::DoubleYellow,
        };
    }
    v0_cap
}
