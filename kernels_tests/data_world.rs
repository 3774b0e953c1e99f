//! The synthetic world: determinism, sample shapes and config variants, the QP expert's
//! constraints (checked on its solution, and its cost against a hand-made feasible profile),
//! stopping for red lights / following a lead, and the renderer's pixel-exact masks and
//! pinhole calibration.
//! Tolerances: QP constraints hold to 1e-3 (clarabel's default feasibility tolerance 1e-8
//! relative, f32 output); the comfort bounds to 1e-3 on top of the QP's own margin.
mod common;
use common::Rng as TestRng;
use ntr::data::{AgentKind, LightState, Pose2, CATEGORIES};
use ntr::metrics::pdm;
use ntr::world::expert::{self, SpeedProblem, QP_COMFORT};
use ntr::world::types::{Agent, Gate, GateKind, Lead, Light};
use ntr::world::{self as world, render, World, WorldConfig, EGO_S0};

fn small() -> WorldConfig {
    WorldConfig {
        width: 64,
        height: 40,
        samples_per_scene: 3,
        ..Default::default()
    }
}

#[test]
fn same_seed_same_samples_different_seed_differs() {
    let cfg = small();
    let a = world::generate_scene(11, &cfg).unwrap();
    let b = world::generate_scene(11, &cfg).unwrap();
    assert_eq!(a, b, "generate_scene is not deterministic");
    let c = world::generate_scene(12, &cfg).unwrap();
    assert_ne!(a[0].cameras[0].rgb, c[0].cameras[0].rgb);
}

#[test]
fn sample_shapes_follow_the_config() {
    for (cams, w, h, horizon, dt) in [
        (4, 64, 40, 8, 0.5),
        (1, 33, 17, 20, 0.25),
        (6, 24, 16, 3, 1.0),
    ] {
        let cfg = WorldConfig {
            cameras: cams,
            width: w,
            height: h,
            horizon,
            dt,
            samples_per_scene: 3,
            ..Default::default()
        };
        let samples = world::generate_scene(3, &cfg).unwrap();
        assert_eq!(samples.len(), 3);
        for (i, s) in samples.iter().enumerate() {
            assert_eq!(s.cameras.len(), cams);
            for c in &s.cameras {
                assert_eq!((c.calib.width, c.calib.height), (w, h));
                assert_eq!(c.rgb.len(), (w * h * 3) as usize);
                assert_eq!(c.mask_bits.len(), (w * h) as usize);
            }
            assert_eq!(s.expert.poses.len(), horizon);
            assert_eq!(s.expert.dt, dt);
            assert_eq!(s.raters.len(), 3);
            assert_eq!(s.raters[0].score, 10.0);
            assert_eq!(s.raters[0].trajectory, s.expert);
            for r in &s.raters[1..] {
                assert!((0.0..=9.0).contains(&r.score), "rater score {}", r.score);
                assert_eq!(r.trajectory.poses.len(), horizon);
            }
            let g = s.geometry.as_ref().unwrap();
            assert!(g.agents.iter().all(|a| a.poses.len() == horizon + 1));
            assert!(g
                .traffic_lights
                .iter()
                .all(|l| l.states.len() == horizon + 1));
            assert!(!g.drivable_area.is_empty() && g.route.len() > 10);
            if i > 0 {
                let gap = s.timestamp_ns - samples[i - 1].timestamp_ns;
                assert!((gap as f64 - 1e9).abs() < 0.15e9, "sample spacing {gap} ns");
            }
        }
        if cams == 4 {
            let names: Vec<&str> = samples[0]
                .cameras
                .iter()
                .map(|c| c.calib.name.as_str())
                .collect();
            assert_eq!(names, ["front", "left", "right", "back"]);
        }
    }
}

#[test]
fn bad_config_is_an_error() {
    for cfg in [
        WorldConfig {
            cameras: 0,
            ..Default::default()
        },
        WorldConfig {
            dt: 0.0,
            ..Default::default()
        },
        WorldConfig {
            width: 2,
            ..Default::default()
        },
    ] {
        let e = world::generate_scene(0, &cfg).unwrap_err().to_string();
        assert!(e.contains("world config"), "{e}");
    }
}

/// Check every hard and soft constraint of a solved speed QP.
fn check_profile(p: &SpeedProblem, s: &expert::SpeedProfile) {
    let tol = 1e-3;
    let h = p.h;
    assert!(s.s[0].abs() < tol && (s.v[0] - p.v0).abs() < tol);
    for k in 0..p.steps {
        let ds = s.s[k] + h * s.v[k] + h * h / 2.0 * s.a[k] - s.s[k + 1];
        assert!(ds.abs() < tol, "position dynamics at {k}: {ds}");
        assert!(
            (s.v[k] + h * s.a[k] - s.v[k + 1]).abs() < tol,
            "speed dynamics at {k}"
        );
        assert!(
            (s.a[k + 1] - s.a[k]).abs() <= p.comfort.jerk * h + tol,
            "jerk at {k}"
        );
    }
    assert!((s.a[0] - p.a0).abs() <= p.comfort.jerk * h + tol);
    for k in 0..=p.steps {
        assert!(s.v[k] >= -tol);
        assert!(
            s.a[k] >= p.comfort.a_min - tol && s.a[k] <= p.comfort.a_max + tol,
            "accel {} at {k}",
            s.a[k]
        );
        assert!(s.v[k] <= p.v_max[k] + s.max_slack + tol);
    }
    for &(k, smax) in &p.stops {
        assert!(
            s.s[k] <= smax + s.max_slack + tol,
            "stop at {k}: {} > {smax}",
            s.s[k]
        );
    }
    for &(k, lim) in &p.follow {
        assert!(
            s.s[k] + p.headway * s.v[k] <= lim + s.max_slack + tol,
            "follow at {k}"
        );
    }
}

fn cost(p: &SpeedProblem, v: &[f32], a: &[f32]) -> f64 {
    let mut c = 0.0;
    for k in 0..=p.steps {
        c += ((v[k] - p.v_ref) as f64).powi(2) + (a[k] as f64).powi(2);
        if k < p.steps {
            c += 0.3 * (((a[k + 1] - a[k]) / p.h) as f64).powi(2);
        }
    }
    c
}

#[test]
fn speed_qp_respects_stops_follow_and_comfort() {
    let n = 60;
    let h = 0.1;
    // Red light 40 m ahead for the first 4.5 s, a lead vehicle, a 6 m/s curve limit late.
    let p = SpeedProblem {
        h,
        steps: n,
        v0: 10.0,
        a0: 0.0,
        v_ref: 12.0,
        v_max: (0..=n).map(|k| if k > 50 { 6.0 } else { 14.0 }).collect(),
        stops: (0..=45).map(|k| (k, 40.0)).collect(),
        follow: (1..=n)
            .map(|k| (k, 60.0 + 4.0 * k as f32 * h - 7.0))
            .collect(),
        headway: 1.0,
        pull: 0.0,
        w_speed: 1.0,
        comfort: QP_COMFORT,
    };
    let s = expert::solve_speed_profile(&p).unwrap();
    assert!(
        s.max_slack < 1e-3,
        "feasible problem needed slack {}",
        s.max_slack
    );
    check_profile(&p, &s);
    // It does brake for the line (the QP knows the light turns at 4.5 s and times it).
    assert!(
        s.v[30] < 9.0 && s.s[45] <= 40.001,
        "v {} s {}",
        s.v[30],
        s.s[45]
    );
    // Optimal: no worse than a hand-made feasible profile, a raised-cosine brake to a stop
    // over 4.5 s (peak decel 3.5 m/s^2, peak jerk 2.4 m/s^3), checked feasible first.
    let big_t = 4.5f32;
    let vel = |t: f32| {
        if t < big_t {
            p.v0 * (1.0 + (std::f32::consts::PI * t / big_t).cos()) / 2.0
        } else {
            0.0
        }
    };
    let hv: Vec<f32> = (0..=n).map(|k| vel(k as f32 * h)).collect();
    let mut ha: Vec<f32> = (0..n).map(|k| (hv[k + 1] - hv[k]) / h).collect();
    ha.push(0.0);
    let mut hs = vec![0.0f32];
    for k in 0..n {
        hs.push(hs[k] + h * hv[k] + h * h / 2.0 * ha[k]);
    }
    let hand = expert::SpeedProfile {
        s: hs,
        v: hv.clone(),
        a: ha.clone(),
        max_slack: 0.0,
    };
    check_profile(&p, &hand);
    assert!(cost(&p, &s.v, &s.a) <= cost(&p, &hv, &ha) + 1e-3);
}

#[test]
fn speed_qp_infeasible_world_uses_slack_and_bad_input_errors() {
    let n = 20;
    let p = SpeedProblem {
        h: 0.1,
        steps: n,
        v0: 15.0,
        a0: 0.0,
        v_ref: 15.0,
        v_max: vec![20.0; n + 1],
        stops: vec![(n, 3.0)], // cannot stop from 15 m/s in 3 m
        follow: vec![],
        headway: 1.0,
        pull: 0.0,
        w_speed: 1.0,
        comfort: QP_COMFORT,
    };
    let s = expert::solve_speed_profile(&p).unwrap();
    assert!(s.max_slack > 1.0);
    check_profile(&p, &s);
    let e = expert::solve_speed_profile(&SpeedProblem {
        v_max: vec![1.0; 3],
        ..p
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("speed QP") && e.contains("v_max 3"), "{e}");
}

/// Every seed plans (the seeds that once stopped `gen-data --seed 2` and `--seed 977` among
/// them): a world whose QP fails or whose expert is unclean is re-drawn, never an error.
#[test]
fn many_seeds_always_plan() {
    use ntr::world::gen;
    let cfg = WorldConfig::default();
    let extra = std::env::var("NTR_PLAN_SEEDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(PLAN_SEEDS);
    // Scene 45 of `--seed 2` and scene 31 of `--seed 977` used to fail.
    let seeds: Vec<u64> = [gen::scene_seed(2, 45), gen::scene_seed(977, 31)]
        .into_iter()
        .chain((0..extra).map(|i| 0xC0FFEE + i))
        .collect();
    let redrawn = std::sync::atomic::AtomicUsize::new(0);
    std::thread::scope(|sc| {
        for part in seeds.chunks(seeds.len().div_ceil(2)) {
            let (redrawn, cfg) = (&redrawn, &cfg);
            sc.spawn(move || {
                for &seed in part {
                    let info =
                        world::plan_scene(seed, cfg).unwrap_or_else(|e| panic!("seed {seed}: {e}"));
                    if info.attempt > 0 {
                        redrawn.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    }
                }
            });
        }
    });
    let redrawn = redrawn.into_inner();
    eprintln!(
        "{} seeds planned, {redrawn} re-drew their world",
        seeds.len()
    );
    assert!(
        redrawn * 4 < seeds.len(),
        "{redrawn} of {} re-drawn",
        seeds.len()
    );
}

/// Extra seeds planned (about 0.1 s each in the test build): `NTR_PLAN_SEEDS=2000` for the
/// long check.
const PLAN_SEEDS: u64 = 40;

/// Fine-grid comfort of a generated expert plan along its (curved) route.
#[test]
fn generated_experts_are_comfortable_and_clean() {
    let cfg = small();
    let mut clean = 0;
    for seed in 0..12u64 {
        let info = world::plan_scene(seed, &cfg).unwrap();
        let (w, p) = (&info.world, &info.plan);
        if p.max_slack <= 0.05 {
            clean += 1;
        }
        let h = w.h;
        for k in 0..w.steps {
            assert!(
                p.a[k] >= -4.05 && p.a[k] <= 2.40,
                "seed {seed} accel {}",
                p.a[k]
            );
            assert!(
                ((p.a[k + 1] - p.a[k]) / h).abs() <= 4.13,
                "seed {seed} jerk"
            );
            let kappa = w.route.kappa_at(EGO_S0 + p.s[k]);
            assert!(
                p.v[k] * p.v[k] * kappa.abs() <= 4.89 + 1e-3,
                "seed {seed} lat accel"
            );
            assert!(p.v[k] * kappa.abs() <= 0.95 + 1e-3, "seed {seed} yaw rate");
            assert!(p.s[k + 1] >= p.s[k] - 1e-3, "seed {seed} goes backwards");
        }
        // Obstacles are never passed (lights and crosswalks are checked by the scorer's
        // red-light rule in `experts_score_high_and_raters_rank_below`).
        for g in w.gates.iter().filter(|g| !g.conditional) {
            let crosses =
                (0..=w.steps).any(|k| g.blocked[k] && EGO_S0 + p.s[k] > g.s + 0.05 + p.max_slack);
            assert!(!crosses, "seed {seed}: expert passes a blocked gate");
        }
    }
    assert!(clean >= 11, "only {clean}/12 scenes planned without slack");
}

fn world_with(steps: usize, h: f32) -> World {
    let mut w = World::empty(steps, h);
    w.ego_v0 = 10.0;
    w.v_cruise = 10.0;
    w
}

#[test]
fn expert_stops_for_red_light_and_passes_green() {
    let (steps, h) = (110, 0.1);
    let line = EGO_S0 + 35.0;
    // Red until 8 s: the ego (3.5 s away at 10 m/s) must stop before the line, then go.
    for (red_until, must_stop) in [(8.0f32, true), (0.0, false)] {
        let mut w = world_with(steps, h);
        let blocked: Vec<bool> = (0..=steps).map(|k| (k as f32 * h) < red_until).collect();
        w.gates.push(Gate {
            s: World::gate_before(line),
            blocked: blocked.clone(),
            conditional: true,
            kind: GateKind::Light,
        });
        let p = expert::plan_expert(&w).unwrap();
        let k_green = (red_until / h) as usize;
        assert!(p.max_slack < 0.05);
        if must_stop {
            // It does not know when the light turns: it comes to a halt and waits.
            for k in 0..k_green {
                assert!(
                    EGO_S0 + p.s[k] + 2.3 < line,
                    "front bumper past the stop line at step {k}"
                );
            }
            let slowest = p.v[..k_green].iter().cloned().fold(f32::MAX, f32::min);
            assert!(slowest < 0.5, "never stopped: slowest {slowest}");
            assert!(p.s[steps] > p.s[k_green] + 1.0, "did not go on green");
        } else {
            assert!(EGO_S0 + p.s[steps] > line + 10.0, "stopped on green");
        }
    }
    // Yellow->red after the ego has passed: no stop.
    let mut w = world_with(steps, h);
    w.gates.push(Gate {
        s: World::gate_before(EGO_S0 + 10.0),
        blocked: (0..=steps).map(|k| k as f32 * h > 3.0).collect(),
        conditional: true,
        kind: GateKind::Light,
    });
    let p = expert::plan_expert(&w).unwrap();
    assert!(p.s[steps] > 60.0, "stopped for a light it had passed");
}

#[test]
fn expert_follows_a_slower_lead() {
    let (steps, h) = (80, 0.1);
    let mut w = world_with(steps, h);
    let s_lead: Vec<f32> = (0..=steps)
        .map(|k| EGO_S0 + 30.0 + 5.0 * k as f32 * h)
        .collect();
    w.agents.push(Agent {
        kind: AgentKind::Vehicle,
        length: 4.5,
        width: 1.9,
        height: 1.5,
        color: glam::Vec3::X,
        poses: s_lead.iter().map(|&s| w.route.pose_at(s)).collect(),
    });
    w.leads = vec![Lead {
        agent: 0,
        s: s_lead.clone(),
        from: 0,
    }];
    let p = expert::plan_expert(&w).unwrap();
    assert!(p.max_slack < 0.05, "slack {}", p.max_slack);
    let gap = 4.5 / 2.0 + 2.3 + expert::FOLLOW_GAP;
    for (k, s_k) in s_lead.iter().enumerate().take(steps + 1).skip(1) {
        let lim = s_k - EGO_S0 - gap;
        assert!(
            p.s[k] + expert::HEADWAY * p.v[k] <= lim + 1e-2,
            "too close at {k}"
        );
    }
    assert!(
        (p.v[steps] - 5.0).abs() < 1.0,
        "does not settle near the lead's speed: {}",
        p.v[steps]
    );
}

/// One red car 15 m ahead on an empty road: the pixels that change when it is added are
/// exactly its vehicle-bit pixels, and its centre projects (through the sample's calibration)
/// onto a vehicle pixel.
#[test]
fn masks_are_pixel_exact_and_calibration_projects() {
    let cfg = WorldConfig {
        width: 96,
        height: 64,
        ..Default::default()
    };
    let rig = world::camera_rig(&cfg);
    let mut w = World::empty(4, 0.5);
    let ego = w.route.pose_at(EGO_S0);
    let map = render::GroundMap::build(&w, &[ego], 120.0);
    let empty: Vec<_> = rig
        .iter()
        .map(|c| render::render_camera(&w, &map, &render::parts_at(&w, 0), ego, c))
        .collect();
    let car = Pose2 {
        x: ego.x + 15.0,
        y: ego.y + 0.5,
        heading: 0.3,
    };
    w.agents.push(Agent {
        kind: AgentKind::Vehicle,
        length: 4.5,
        width: 1.9,
        height: 1.5,
        color: glam::Vec3::new(0.9, 0.05, 0.05),
        poses: vec![car; 5],
    });
    let parts = render::parts_at(&w, 0);
    for (ci, cam) in rig.iter().enumerate() {
        let (rgb, mask) = render::render_camera(&w, &map, &parts, ego, cam);
        let mut n_car = 0;
        for i in 0..mask.len() {
            let changed = rgb[i * 3..i * 3 + 3] != empty[ci].0[i * 3..i * 3 + 3];
            let is_car = mask[i] & render::BIT_VEHICLE != 0;
            assert_eq!(
                changed, is_car,
                "camera {ci} pixel {i}: changed {changed} vehicle bit {is_car}"
            );
            n_car += is_car as usize;
        }
        if ci == 0 {
            assert!(n_car > 50, "front camera sees {n_car} car pixels");
            // Project the car's centre (0.75 m up) with the calibration alone.
            let p_ego = glam::Vec3::new(15.0, 0.5, 0.75);
            let pc = cam.cam_to_ego.inverse().transform_point3(p_ego);
            let (u, v) = (cam.fx * pc.x / pc.z + cam.cx, cam.fy * pc.y / pc.z + cam.cy);
            let i = v as usize * cam.width as usize + u as usize;
            assert!(
                mask[i] & render::BIT_VEHICLE != 0,
                "centre projects to ({u}, {v}) without the vehicle bit"
            );
        } else if ci == 3 {
            assert_eq!(n_car, 0, "back camera sees the car ahead");
        }
        // Ground straight below the horizon ahead is drivable; the top row is sky.
        if ci == 0 {
            let bottom = (cam.height as usize - 1) * cam.width as usize + cam.width as usize / 2;
            assert!(mask[bottom] & render::BIT_DRIVABLE != 0);
            assert!(mask[..cam.width as usize].iter().all(|&m| m == 0));
        }
    }
    assert_eq!(CATEGORIES[0], "vehicle");
    assert_eq!(CATEGORIES[3], "drivable_area");
}

/// Commands as NAVSIM defines them: a sample whose expert turns within its horizon says
/// which way, and left/right samples exist that turn within theirs. The ego state's
/// acceleration and velocity come from the drive (also in each scene's first sample); some
/// samples start from standstill (waiting at a red light).
#[test]
fn commands_follow_the_route_and_ego_state_matches_the_motion() {
    use ntr::data::DrivingCommand as C;
    let cfg = WorldConfig {
        cameras: 1,
        width: 16,
        height: 8,
        ..Default::default()
    };
    let (mut turning, mut first_accel, mut starts) = (0, 0.0f32, 0);
    for seed in 0..24u64 {
        let samples = world::generate_scene(seed, &cfg).unwrap();
        // Curves are not decision points: only turns at an intersection set the command.
        let at_junction = world::plan_scene(seed, &cfg).unwrap().world.turn.is_some();
        for (i, s) in samples.iter().enumerate() {
            let last = s.expert.poses.last().unwrap();
            let turn = last.heading.to_degrees();
            if at_junction && turn.abs() > 30.0 {
                let want = if turn > 0.0 { C::Left } else { C::Right };
                assert_eq!(
                    s.ego.command, want,
                    "seed {seed} sample {i}: turns {turn} deg"
                );
                turning += 1;
            }
            // Speed from the motion: the first expert step at the ego's speed and acceleration.
            let (v, a) = (s.ego.velocity[0], s.ego.acceleration[0]);
            let d = s.expert.poses[0].x.hypot(s.expert.poses[0].y);
            let dt = s.expert.dt;
            assert!(
                (d - (v * dt + a * dt * dt / 2.0).max(0.0)).abs() < 0.6,
                "seed {seed} sample {i}: v {v} a {a} first step {d}"
            );
            if i == 0 {
                first_accel += a.abs();
            }
            if v < 0.3 && s.expert.poses.last().unwrap().x > 2.0 {
                starts += 1;
            }
        }
    }
    assert!(
        turning >= 3,
        "only {turning} samples turn within their horizon"
    );
    assert!(first_accel > 0.5, "first samples all at zero acceleration");
    assert!(starts >= 1, "no sample starts from standstill");
}

/// Intersection turns on both sides. The route leaves its turn at exactly +-90 degrees and
/// stays in the right lane of the cross road (half a lane right of its centre) to its end;
/// scenes turning either way are accepted as often as each other (a right turn whose route
/// drifted off the cross road used to be re-drawn almost always, so right-turn commands were
/// rare and the few accepted ones seldom reached their turn); and every sample whose expert
/// turns more than 30 degrees at the intersection within its horizon says which way, with the
/// expert on the drivable area.
#[test]
fn turns_at_intersections_get_their_command_on_both_sides() {
    use ntr::data::DrivingCommand as C;
    use ntr::world::build::build_world;
    use ntr::world::types::{self, Layout};
    use std::f32::consts::FRAC_PI_2;
    // 12 s logs: long enough to drive well past the turn (the benchmark's are 20 s).
    let cfg = WorldConfig {
        cameras: 1,
        width: 16,
        height: 8,
        samples_per_scene: 12,
        ..Default::default()
    };
    // The layout alone (no QP): the route after the turn and the cross road agree.
    let mut drawn = [0usize; 2];
    for seed in 0..400u64 {
        let w = build_world(seed, 120, 0.1);
        let Some(t) = w.turn else { continue };
        let (i, sign) = if t.command == C::Left {
            (0, 1.0)
        } else {
            (1, -1.0)
        };
        drawn[i] += 1;
        let x_c = w.junctions[0].center.x;
        let mut s = t.s_end;
        while s <= w.route.length() {
            let p = w.route.pose_at(s);
            assert!(
                (p.heading - sign * FRAC_PI_2).abs() < 1e-4
                    && (p.x - (x_c + sign * types::LANE / 2.0)).abs() < 0.05,
                "seed {seed} {:?} turn: route at s {s} is {p:?}, cross road centre x {x_c}",
                t.command
            );
            s += 5.0;
        }
        if drawn.iter().all(|&n| n >= 6) {
            break;
        }
    }
    assert!(drawn.iter().all(|&n| n >= 6), "turn worlds drawn {drawn:?}");
    // Accepted scenes: both sides, the command against the expert's turn.
    let (mut scenes, mut turning) = ([0usize; 2], [0usize; 2]);
    for seed in 0..20u64 {
        let info = world::plan_scene(seed, &cfg).unwrap();
        let Some(t) = info.world.turn else { continue };
        assert_eq!(info.world.layout, Layout::Intersection);
        scenes[(t.command == C::Right) as usize] += 1;
        for (i, s) in world::generate_scene(seed, &cfg)
            .unwrap()
            .iter()
            .enumerate()
        {
            let turn = s.expert.poses.last().unwrap().heading.to_degrees();
            if turn.abs() <= 30.0 {
                continue;
            }
            let want = if turn > 0.0 { C::Left } else { C::Right };
            assert_eq!(
                s.ego.command, want,
                "seed {seed} sample {i}: the expert turns {turn} deg"
            );
            let sc = pdm::score_proposals(
                s.geometry.as_ref().unwrap(),
                &s.ego,
                std::slice::from_ref(&s.expert),
            );
            assert_eq!(
                (sc[0].nc, sc[0].dac, sc[0].ddc),
                (1.0, 1.0, 1.0),
                "seed {seed} sample {i}: turning expert not clean"
            );
            turning[(want == C::Right) as usize] += 1;
        }
    }
    assert!(
        scenes.iter().all(|&n| n >= 2) && turning.iter().all(|&n| n >= 4),
        "left / right: {scenes:?} turn scenes, {turning:?} samples turning more than 30 deg"
    );
    eprintln!("left / right: {scenes:?} turn scenes, {turning:?} turning samples; drawn {drawn:?}");
    let (lo, hi) = (scenes[0].min(scenes[1]), scenes[0].max(scenes[1]));
    assert!(hi <= 3 * lo, "left / right turn scenes {scenes:?}");
}

/// At the training resolution (224x128, front camera) the ego's light shows a lit lamp of
/// its state over several pixels while the ego approaches or waits at its stop line (within
/// 40 m); counted with the traffic-light mask bit.
#[test]
fn ego_light_is_visible_at_training_resolution() {
    let cfg = WorldConfig {
        cameras: 1,
        ..Default::default()
    };
    let lit = |state: LightState, c: &[u8]| match state {
        LightState::Red => c[0] > 200 && c[1] < 90,
        LightState::Green => c[1] > 200 && c[0] < 90,
        _ => c[0] > 200 && c[1] > 120 && c[2] < 90,
    };
    let (mut governed, mut visible, mut pixels) = (0, 0, vec![]);
    for seed in 0..40u64 {
        for s in world::generate_scene(seed, &cfg).unwrap() {
            let g = s.geometry.as_ref().unwrap();
            let Some(light) = g.traffic_lights.first() else {
                continue;
            };
            let ahead = light.stop_line[0].x.min(light.stop_line[1].x);
            if !(0.0..40.0).contains(&ahead) {
                continue;
            }
            let cam = &s.cameras[0];
            let n = cam
                .mask_bits
                .iter()
                .enumerate()
                .filter(|&(i, &m)| {
                    m & render::BIT_TRAFFIC_LIGHT != 0
                        && lit(light.states[0], &cam.rgb[i * 3..i * 3 + 3])
                })
                .count();
            governed += 1;
            visible += (n >= 3) as usize;
            pixels.push(n);
        }
    }
    pixels.sort();
    eprintln!(
        "ego light within 40 m in {governed} samples: lit lamp >= 3 px in {visible}, median {} px",
        pixels.get(pixels.len() / 2).copied().unwrap_or(0)
    );
    assert!(governed >= 20, "only {governed} samples approach a light");
    assert!(
        visible * 10 >= governed * 9,
        "{visible} of {governed} show the lit lamp"
    );
}

/// A light ahead shows its state: the lit lamp's colour appears only for that state.
#[test]
fn traffic_light_state_is_visible() {
    let cfg = WorldConfig {
        width: 160,
        height: 96,
        hfov_deg: 40.0,
        ..Default::default()
    };
    let cam = &world::camera_rig(&cfg)[0];
    let mut w = World::empty(2, 0.5);
    let ego = w.route.pose_at(EGO_S0);
    let map = render::GroundMap::build(&w, &[ego], 120.0);
    // Lit lamps are emissive (only fog dims them): a strongly red or green light pixel.
    let red = |c: &[u8]| c[0] > 200 && c[1] < 90;
    let green = |c: &[u8]| c[1] > 200 && c[0] < 90;
    let count = |w: &World, want: &dyn Fn(&[u8]) -> bool| {
        let (rgb, mask) = render::render_camera(w, &map, &render::parts_at(w, 0), ego, cam);
        (0..mask.len())
            .filter(|&i| mask[i] & render::BIT_TRAFFIC_LIGHT != 0 && want(&rgb[i * 3..i * 3 + 3]))
            .count()
    };
    for (state, lit, other) in [
        (
            LightState::Red,
            &red as &dyn Fn(&[u8]) -> bool,
            &green as &dyn Fn(&[u8]) -> bool,
        ),
        (LightState::Green, &green, &red),
    ] {
        w.lights = vec![Light {
            pos: glam::Vec3::new(ego.x + 20.0, ego.y + 1.0, 2.2),
            yaw: std::f32::consts::PI,
            stop_line: [glam::Vec2::ZERO, glam::Vec2::ONE],
            states: vec![state; 3],
        }];
        assert!(count(&w, lit) > 0, "{state:?} lamp not visible");
        assert_eq!(count(&w, other), 0, "{state:?}: the other lamp is lit");
    }
}

/// Raters as a person would rate them: never backwards, heading along the motion, the
/// cautious alternative plausible (5-9) unless it breaks a rule, a full swerve unsafe (0-3).
fn check_raters(s: &ntr::data::Sample, seed: u64) {
    for (ri, r) in s.raters.iter().enumerate() {
        let mut prev = Pose2::default();
        for p in &r.trajectory.poses {
            let (dx, dy) = (p.x - prev.x, p.y - prev.y);
            let along = dx * p.heading.cos() + dy * p.heading.sin();
            assert!(along > -0.05, "seed {seed} rater {ri} backwards by {along}");
            if dx.hypot(dy) > 1.0 {
                let off = world::wrap(dy.atan2(dx) - p.heading).abs().to_degrees();
                assert!(
                    off < 20.0,
                    "seed {seed} rater {ri}: heading {off} deg off the motion"
                );
            }
            prev = *p;
        }
    }
    let g = s.geometry.as_ref().unwrap();
    let sc = pdm::score_proposals(g, &s.ego, &[s.raters[1].trajectory.clone()])[0];
    if sc.nc == 1.0 && sc.dac == 1.0 && sc.ddc == 1.0 && sc.ttc == 1.0 {
        assert!(
            (5.0..=9.0).contains(&s.raters[1].score),
            "seed {seed}: {sc:?}"
        );
    }
    let driven = s.expert.poses.last().map_or(0.0, |p| p.x.hypot(p.y));
    if driven > 2.0 * world::raters::SWERVE_LENGTH {
        assert!(
            s.raters[2].score <= 3.0,
            "seed {seed}: full swerve scores {}",
            s.raters[2].score
        );
    }
}

/// The expert of every sample scores cleanly with the PDM scorer and raters rank below it.
#[test]
fn experts_score_high_and_raters_rank_below() {
    let cfg = small();
    let mut total = 0.0;
    let mut n = 0;
    let mut rng = TestRng::new(5);
    for _ in 0..6 {
        let seed = rng.next_u64() % 1000;
        for s in world::generate_scene(seed, &cfg).unwrap() {
            let g = s.geometry.as_ref().unwrap();
            let sc = pdm::score_proposals(g, &s.ego, std::slice::from_ref(&s.expert))[0];
            assert_eq!((sc.nc, sc.dac), (1.0, 1.0), "seed {seed}: expert {sc:?}");
            total += sc.pdms;
            n += 1;
            assert!(s.raters[1].score < 10.0 && s.raters[2].score < 10.0);
            check_raters(&s, seed);
        }
    }
    assert!(
        total / n as f32 > 0.9,
        "mean expert PDMS {}",
        total / n as f32
    );
}

/// gen-data: deterministic splits and manifest, MCAP files that read back to the same samples,
/// thread count not changing the output, and `ensure_dataset_with` generating only once.
#[test]
fn gen_data_writes_splits_that_read_back() {
    use ntr::data::mcap::{open_samples, ReadOptions};
    use ntr::world::gen;
    let dir = std::env::temp_dir().join(format!("ntr_gen_test_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = WorldConfig {
        cameras: 2,
        width: 32,
        height: 24,
        samples_per_scene: 2,
        ..Default::default()
    };
    let s = gen::generate_dataset(&dir.join("a"), 5, 7, &cfg, 2, false, &gen::write_scene).unwrap();
    assert_eq!((s.scenes, s.samples, s.per_split), (5, 10, [6, 2, 2]));
    assert_eq!(
        ["train", "train", "train", "val", "test"],
        [0, 1, 2, 3, 4].map(|i| gen::split_of(i, 5))
    );
    let manifest = std::fs::read_to_string(dir.join("a/dataset.json")).unwrap();
    assert!(manifest.contains("\"complete\": true"));
    let opts = ReadOptions {
        horizon: 0,
        ..Default::default()
    };
    let read: Vec<_> = open_samples(&dir.join("a/val/scene_00003.mcap"), &opts)
        .unwrap()
        .collect::<ntr::Result<Vec<_>>>()
        .unwrap();
    let want = world::generate_scene(gen::scene_seed(7, 3), &cfg).unwrap();
    assert_eq!(read.len(), want.len());
    for (r, w) in read.iter().zip(&want) {
        assert_eq!(r.timestamp_ns, w.timestamp_ns);
        assert_eq!(r.cameras.len(), 2);
        assert_eq!(
            r.cameras[0].rgb, w.cameras[0].rgb,
            "PNG round trip is lossless"
        );
        assert_eq!(r.cameras[1].mask_bits, w.cameras[1].mask_bits);
        assert_eq!(r.expert.poses.len(), w.expert.poses.len());
        for (a, b) in r.expert.poses.iter().zip(&w.expert.poses) {
            assert!((a.x - b.x).abs() < 1e-4 && (a.y - b.y).abs() < 1e-4);
        }
        assert_eq!(r.raters.len(), 3);
        assert!(r.geometry.is_some());
    }
    // One thread gives byte-identical files.
    gen::generate_dataset(&dir.join("b"), 5, 7, &cfg, 1, false, &gen::write_scene).unwrap();
    for (split, i) in [("train", 0), ("val", 3), ("test", 4)] {
        let f = format!("{split}/scene_{i:05}.mcap");
        assert_eq!(
            std::fs::read(dir.join("a").join(&f)).unwrap(),
            std::fs::read(dir.join("b").join(&f)).unwrap(),
            "{f}"
        );
    }
    // Missing parent is an error naming the path.
    let blocker = dir.join("file");
    std::fs::write(&blocker, b"x").unwrap();
    let e = gen::generate_dataset(
        &blocker.join("sub"),
        1,
        0,
        &cfg,
        1,
        false,
        &gen::write_scene,
    )
    .unwrap_err();
    assert!(e.to_string().contains("file"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// ensure_dataset_with: generates once (counting writes), then returns the existing root.
#[test]
fn ensure_dataset_generates_once() {
    use ntr::world::gen;
    use std::sync::atomic::{AtomicUsize, Ordering};
    let dir = std::env::temp_dir().join(format!("ntr_ensure_test_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let writes = AtomicUsize::new(0);
    let sink = |p: &std::path::Path, s: &[ntr::data::Sample]| {
        writes.fetch_add(1, Ordering::Relaxed);
        assert_eq!(s.len(), 4);
        assert_eq!(s[0].cameras.len(), 4);
        std::fs::write(p, b"").map_err(ntr::Error::from)
    };
    let t0 = std::time::Instant::now();
    let root = gen::ensure_dataset_with(&dir, &sink).unwrap();
    eprintln!(
        "default dataset (in-memory sink): {:.2} s",
        t0.elapsed().as_secs_f64()
    );
    assert_eq!(writes.load(Ordering::Relaxed), gen::DEFAULT_SCENES);
    assert_eq!(root, dir.join(gen::DEFAULT_NAME));
    assert!(root.join("test/scene_00023.mcap").exists());
    let again = gen::ensure_dataset_with(&dir, &sink).unwrap();
    assert_eq!(again, root);
    assert_eq!(
        writes.load(Ordering::Relaxed),
        gen::DEFAULT_SCENES,
        "regenerated"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Cut-ins and nudges: among 40 seeds some scenes have a vehicle that overtakes and merges in
/// front of the ego within a sample's horizon, and some a partial lane blockage the expert
/// eases around; in both the expert is collision-free, in the drivable area and in its own
/// lane by the PDM scorer, keeps its gap behind the cut-in once it enters the lane, passes
/// the blockage with clearance, and the cut-in vehicle is in a camera before it merges.
#[test]
fn cut_ins_and_nudges_are_driven_safely() {
    let cfg = small();
    let (mut cut_ins, mut nudges, mut seen_before) = (0, 0, 0);
    for seed in 0..40u64 {
        let info = world::plan_scene(seed, &cfg).unwrap();
        let (w, p) = (&info.world, &info.plan);
        let cut_in = w.leads.iter().find(|l| l.from > 0);
        if cut_in.is_none() && w.nudges.is_empty() {
            continue;
        }
        let samples = world::generate_scene(seed, &cfg).unwrap();
        let mut shows = world::shares::Behaviours::default();
        for (i, s) in samples.iter().enumerate() {
            let k = world::sample_step(&info, i);
            shows.add(&world::shares::of_sample(&info, k, &cfg, &s.expert));
            let g = s.geometry.as_ref().unwrap();
            let sc = pdm::score_proposals(g, &s.ego, std::slice::from_ref(&s.expert))[0];
            assert_eq!(
                (sc.nc, sc.dac, sc.ddc),
                (1.0, 1.0, 1.0),
                "seed {seed} sample {i}: expert {sc:?}"
            );
        }
        if let Some(l) = cut_in {
            let a = &w.agents[l.agent];
            let gap = (a.length + 4.6) / 2.0 + expert::FOLLOW_GAP - 0.1;
            for k in l.from..=w.steps {
                assert!(
                    l.s[k] - EGO_S0 - p.s[k] >= gap,
                    "seed {seed}: {} m behind the cut-in at step {k}",
                    l.s[k] - EGO_S0 - p.s[k]
                );
            }
            // The last sample before it enters the lane sees it (centre projected onto a
            // vehicle pixel of some camera).
            if let Some(i) = (0..samples.len())
                .rev()
                .find(|&i| world::sample_step(&info, i) < l.from)
            {
                let s = &samples[i];
                let c = world::to_ego(s.ego.pose, a.poses[world::sample_step(&info, i)]);
                let visible = s.cameras.iter().any(|cam| {
                    let pc = cam
                        .calib
                        .cam_to_ego
                        .inverse()
                        .transform_point3(glam::Vec3::new(c.x, c.y, a.height / 2.0));
                    let (u, v) = (
                        cam.calib.fx * pc.x / pc.z + cam.calib.cx,
                        cam.calib.fy * pc.y / pc.z + cam.calib.cy,
                    );
                    pc.z > 0.0
                        && (0.0..cam.calib.width as f32).contains(&u)
                        && (0.0..cam.calib.height as f32).contains(&v)
                        && cam.mask_bits[v as usize * cam.calib.width as usize + u as usize]
                            & render::BIT_VEHICLE
                            != 0
                });
                seen_before += visible as usize;
            }
            cut_ins += (shows.cut_in > 0) as usize;
        }
        if let Some(n) = w.nudges.first() {
            // The ego drives past the blockage, its side 0.4 m or more clear of it.
            let end = EGO_S0 + p.s[w.steps];
            if end > n.s_out {
                let mid = w.route.pose_at((n.s_in + n.len_in + n.s_out) / 2.0);
                let obstacle = w
                    .agents
                    .iter()
                    .map(|a| (a, world::to_ego(mid, a.poses[0])))
                    .find(|(a, q)| {
                        a.poses.iter().all(|&r| r == a.poses[0])
                            && q.x.abs() < 4.0
                            && q.y.abs() < 3.0
                    })
                    .expect("nudge without its obstacle");
                let left = obstacle.1.y + obstacle.0.width / 2.0;
                assert!(
                    n.offset - 1.0 - left >= 0.4,
                    "seed {seed}: {} m clear of the blockage",
                    n.offset - 1.0 - left
                );
            }
            nudges += (shows.nudge > 0) as usize;
        }
    }
    eprintln!(
        "cut-in scenes {cut_ins}, nudge scenes {nudges}, cut-ins seen before merging {seen_before}"
    );
    assert!(cut_ins >= 2, "only {cut_ins} cut-in scenes of 40");
    assert!(nudges >= 2, "only {nudges} nudge scenes of 40");
    assert!(
        seen_before >= 1,
        "no cut-in vehicle visible before it merges"
    );
}

/// A 20 s log at 2 Hz (the benchmark preset's log length, at twice its sample rate): 40
/// samples 0.5 s apart, each with the usual 10-pose horizon, the expert clean in every one,
/// and the world's events spread along the whole drive rather than only its first stretch.
#[test]
fn long_logs_keep_the_horizon_and_spread_events() {
    let cfg = WorldConfig {
        cameras: 1,
        width: 16,
        height: 8,
        samples_per_scene: 40,
        sample_interval: 0.5,
        ..Default::default()
    };
    let mut late_events = 0;
    for seed in 0..4u64 {
        let info = world::plan_scene(seed, &cfg).unwrap();
        let w = &info.world;
        let samples = world::generate_scene(seed, &cfg).unwrap();
        assert_eq!(samples.len(), 40);
        let span = (samples[39].timestamp_ns - samples[0].timestamp_ns) as f64 * 1e-9;
        assert!(
            (span - 19.5).abs() < 1e-3,
            "seed {seed}: log spans {span} s"
        );
        for (i, s) in samples.iter().enumerate() {
            assert_eq!((s.expert.poses.len(), s.expert.dt), (10, 0.5));
            let g = s.geometry.as_ref().unwrap();
            let sc = pdm::score_proposals(g, &s.ego, std::slice::from_ref(&s.expert))[0];
            assert_eq!(
                (sc.nc, sc.dac),
                (1.0, 1.0),
                "seed {seed} sample {i}: {sc:?}"
            );
        }
        // Events (gates, nudges, crosswalks) placed beyond the first 90 m stretch.
        let far = EGO_S0 + world::types::SEGMENT;
        late_events += w.gates.iter().filter(|g| g.s > far).count()
            + w.nudges.iter().filter(|n| n.s_in > far).count()
            + w.crosswalks.iter().filter(|c| c.s > far).count();
    }
    assert!(
        late_events >= 1,
        "no event beyond the first stretch in 4 long logs"
    );
}
