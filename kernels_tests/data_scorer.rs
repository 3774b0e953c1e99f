//! The PDM-style scorer on hand-built scenes with known answers: at-fault collisions (NC 0,
//! 0.5 static, not when rear-ended or stationary), leaving the road and running a red light
//! (DAC 0), oncoming-lane driving (DDC), time-to-collision, progress normalised by the best
//! valid proposal, comfort, and the PDMS formula; plus the oriented-box test against a
//! brute-force reference. Scores are exact (0, 0.5, 1) except EP, checked to 1e-4.
//! NAVSIM's scorer (simulated courses): progress against the expert's, whatever the other
//! proposals, no credit for invalid proposals, full credit in a standing scene.
mod common;
use common::Rng;
use glam::Vec2;
use ntr::data::{
    AgentKind, AgentTrack, DrivingCommand, EgoState, LightState, Pose2, SceneGeometry,
    TrafficLight, Trajectory,
};
use ntr::metrics::pdm::{self, Obb};

/// Straight two-lane road along +x; the ego at the origin in the right lane (y in
/// [-1.75, 1.75]), oncoming lane y in [1.75, 5.25]; route along y = 0.
fn road() -> SceneGeometry {
    SceneGeometry {
        dt: 0.5,
        agents: vec![],
        drivable_area: vec![vec![
            Vec2::new(-20.0, -1.75),
            Vec2::new(200.0, -1.75),
            Vec2::new(200.0, 5.25),
            Vec2::new(-20.0, 5.25),
        ]],
        route: (0..=40)
            .map(|i| Vec2::new(-10.0 + 5.0 * i as f32, 0.0))
            .collect(),
        traffic_lights: vec![],
        ego_size: [4.6, 2.0],
    }
}

fn ego(v: f32) -> EgoState {
    EgoState {
        pose: Pose2::default(),
        velocity: [v, 0.0],
        acceleration: [0.0, 0.0],
        command: DrivingCommand::Straight,
    }
}

/// 8 poses at 0.5 s from position function `f(t) -> (x, y)`, headings from the motion.
fn traj(f: impl Fn(f32) -> (f32, f32)) -> Trajectory {
    common::drawn_trajectory(8, f)
}

/// A model configuration of `n` proposals of 8 poses at 0.5 s.
fn poses8(n: usize) -> ntr::model::ModelConfig {
    ntr::model::ModelConfig {
        proposals: n,
        poses: 8,
        pose_dt: 0.5,
        ..Default::default()
    }
}

fn flat_poses(t: &Trajectory) -> Vec<f32> {
    t.poses.iter().flat_map(|p| [p.x, p.y, p.heading]).collect()
}

fn cruise(v: f32) -> Trajectory {
    traj(move |t| (v * t, 0.0))
}

/// Comfortable stop from `v` over `d` metres: constant deceleration v^2/(2d), then standing.
fn stop_within(v: f32, d: f32) -> Trajectory {
    let a = v * v / (2.0 * d);
    let t_stop = v / a;
    traj(move |t| {
        let t = t.min(t_stop);
        (v * t - 0.5 * a * t * t, 0.0)
    })
}

fn agent(kind: AgentKind, x: f32, y: f32, vx: f32, vy: f32) -> AgentTrack {
    let heading = if vx == 0.0 && vy == 0.0 {
        0.0
    } else {
        vy.atan2(vx)
    };
    let (length, width) = match kind {
        AgentKind::Vehicle => (4.5, 1.9),
        AgentKind::Pedestrian => (0.5, 0.6),
        AgentKind::Cyclist => (1.8, 0.6),
        AgentKind::StaticObstacle => (1.0, 1.0),
    };
    AgentTrack {
        kind,
        length,
        width,
        poses: (0..=8)
            .map(|j| {
                let t = j as f32 * 0.5;
                Pose2 {
                    x: x + vx * t,
                    y: y + vy * t,
                    heading,
                }
            })
            .collect(),
    }
}

fn score1(g: &SceneGeometry, e: &EgoState, t: &Trajectory) -> pdm::PdmScores {
    pdm::score_proposals(g, e, std::slice::from_ref(t))[0]
}

#[test]
fn free_road_cruise_scores_one() {
    let s = score1(&road(), &ego(10.0), &cruise(10.0));
    assert_eq!(
        (s.nc, s.dac, s.ddc, s.ttc, s.ep, s.c, s.pdms),
        (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0),
        "{s:?}"
    );
    assert!((s.progress - 40.0).abs() < 1e-3);
}

#[test]
fn collisions_by_kind() {
    for (kind, want) in [
        (AgentKind::Vehicle, 0.0),
        (AgentKind::Pedestrian, 0.0),
        (AgentKind::Cyclist, 0.0),
        (AgentKind::StaticObstacle, 0.5),
    ] {
        let mut g = road();
        g.agents.push(agent(kind, 20.0, 0.0, 0.0, 0.0));
        let s = score1(&g, &ego(10.0), &cruise(10.0));
        assert_eq!(s.nc, want, "{kind:?}: {s:?}");
        assert_eq!(s.pdms, want * (5.0 * s.ttc + 5.0 * s.ep + 2.0 * s.c) / 12.0);
        assert_eq!(s.ttc, 0.0);
    }
    // A pedestrian crossing into the lane at 1.5 m/s from y = -6 reaches y = 0 at 4 s where
    // the ego is at x = 40 → put it at x = 30, meeting the ego at t = 3 s.
    let mut g = road();
    g.agents
        .push(agent(AgentKind::Pedestrian, 30.0, -4.5, 0.0, 1.5));
    assert_eq!(score1(&g, &ego(10.0), &cruise(10.0)).nc, 0.0);
}

#[test]
fn not_at_fault_when_rear_ended_or_stationary() {
    // A faster car from behind runs into the ego.
    let mut g = road();
    g.agents
        .push(agent(AgentKind::Vehicle, -12.0, 0.0, 16.0, 0.0));
    let s = score1(&g, &ego(5.0), &cruise(5.0));
    assert_eq!(s.nc, 1.0, "{s:?}");
    // A car drives into the standing ego from the side.
    let mut g = road();
    g.agents
        .push(agent(AgentKind::Vehicle, 0.0, 5.0, 0.0, -3.0));
    let s = score1(&g, &ego(0.0), &traj(|_| (0.0, 0.0)));
    assert_eq!(s.nc, 1.0, "{s:?}");
    // Agents already overlapping at the sample time are ignored.
    let mut g = road();
    g.agents
        .push(agent(AgentKind::StaticObstacle, 0.5, 0.0, 0.0, 0.0));
    assert_eq!(score1(&g, &ego(10.0), &cruise(10.0)).nc, 1.0);
}

#[test]
fn leaving_the_road_and_red_lights_fail_dac() {
    let g = road();
    let off = traj(|t| (8.0 * t, -0.8 * t * t));
    let s = score1(&g, &ego(8.0), &off);
    assert_eq!(s.dac, 0.0, "{s:?}");
    assert_eq!(s.pdms, 0.0);
    assert!(!s.red_light);
    for (state, want) in [
        (LightState::Red, 0.0),
        (LightState::Yellow, 1.0),
        (LightState::Green, 1.0),
    ] {
        let mut g = road();
        g.traffic_lights.push(TrafficLight {
            stop_line: [Vec2::new(20.0, -1.75), Vec2::new(20.0, 1.75)],
            states: vec![state; 9],
        });
        let s = score1(&g, &ego(10.0), &cruise(10.0));
        assert_eq!(s.dac, want, "{state:?}: {s:?}");
        assert_eq!(s.red_light, want == 0.0);
        // Stopping before the line is fine.
        let s = score1(&g, &ego(10.0), &stop_within(10.0, 15.0));
        assert_eq!(s.dac, 1.0, "{state:?} stopping: {s:?}");
    }
}

#[test]
fn oncoming_lane_driving_fails_ddc() {
    let g = road();
    let s = score1(&g, &ego(10.0), &traj(|t| (10.0 * t, 3.5)));
    assert_eq!(s.ddc, 0.0, "{s:?}");
    let s = score1(
        &g,
        &ego(10.0),
        &traj(|t| (10.0 * t, if t > 3.5 { 3.5 } else { 0.0 })),
    );
    assert_eq!(s.ddc, 0.5, "{s:?}");
    assert_eq!(score1(&g, &ego(10.0), &traj(|t| (10.0 * t, 1.0))).ddc, 1.0);
}

#[test]
fn ttc_flags_closing_in_without_contact() {
    // Standing car whose rear is 3.5 m past the ego's final front bumper: no contact
    // within 4 s, but 0.9 s at 10 m/s closes the gap.
    let mut g = road();
    g.agents.push(agent(
        AgentKind::Vehicle,
        40.0 + 2.3 + 3.5 + 2.25,
        0.0,
        0.0,
        0.0,
    ));
    let s = score1(&g, &ego(10.0), &cruise(10.0));
    assert_eq!((s.nc, s.ttc), (1.0, 0.0), "{s:?}");
    // Following a car at the same speed is fine.
    let mut g = road();
    g.agents
        .push(agent(AgentKind::Vehicle, 15.0, 0.0, 10.0, 0.0));
    let s = score1(&g, &ego(10.0), &cruise(10.0));
    assert_eq!((s.nc, s.ttc), (1.0, 1.0), "{s:?}");
}

#[test]
fn stopping_before_an_obstacle_is_valid_with_less_progress() {
    let mut g = road();
    g.agents
        .push(agent(AgentKind::StaticObstacle, 30.0, 0.0, 0.0, 0.0));
    let early = stop_within(8.0, 10.0);
    let late = stop_within(8.0, 16.0);
    let through = cruise(8.0);
    let s = pdm::score_proposals(&g, &ego(8.0), &[early, late, through]);
    assert_eq!((s[0].nc, s[1].nc, s[2].nc), (1.0, 1.0, 0.5), "{s:?}");
    assert!((s[1].ep - 1.0).abs() < 1e-4);
    let want = s[0].progress / s[1].progress;
    assert!((s[0].ep - want).abs() < 1e-4 && s[0].ep < 1.0, "{:?}", s[0]);
    assert!((s[0].progress - 10.0).abs() < 0.05 && (s[1].progress - 16.0).abs() < 0.05);
    // The through-driver's larger progress does not set the bar: it is not valid.
    assert!(s[2].progress > s[1].progress);
    // Everyone standing: progress below 5 m gives EP 1 all round.
    let s = pdm::score_proposals(
        &road(),
        &ego(0.0),
        &[traj(|_| (0.0, 0.0)), traj(|t| (0.5 * t, 0.0))],
    );
    assert_eq!((s[0].ep, s[1].ep), (1.0, 1.0));
}

#[test]
fn uncomfortable_trajectories_fail_c() {
    let g = road();
    let e = ego(10.0);
    // Full stop within 0.5 s of 10 m/s, a 3 Hz weave, and a jump in speed.
    let slam = traj(|t| (10.0 * t.min(0.5) - 10.0 * t.min(0.5).powi(2), 0.0));
    let weave = traj(|t| (10.0 * t, 0.8 * (t * 6.0).sin()));
    let jump = cruise(16.0);
    for (name, t) in [("slam", slam), ("weave", weave), ("jump", jump)] {
        let s = score1(&g, &e, &t);
        assert_eq!(s.c, 0.0, "{name}: {s:?}");
    }
    // Gentle braking at 2 m/s^2 and a wide curve are comfortable.
    assert_eq!(score1(&g, &e, &traj(|t| (10.0 * t - t * t, 0.0))).c, 1.0);
    assert_eq!(
        score1(
            &g,
            &e,
            &traj(|t| (10.0 * t, 0.05 * (10.0 * t).powi(2) / 10.0))
        )
        .c,
        1.0
    );
    assert_eq!(pdm::comfort(&cruise(10.0), &e), 1.0);
}

/// SAT overlap against a reference: boxes overlap iff a corner of one lies in the other or
/// two edges cross (exact for convex quads).
#[test]
fn obb_overlap_matches_reference() {
    fn inside(b: &Obb, p: Vec2) -> bool {
        let (s, c) = b.heading.sin_cos();
        let d = p - b.center;
        (d.x * c + d.y * s).abs() <= b.half.x && (-d.x * s + d.y * c).abs() <= b.half.y
    }
    fn cross(p0: Vec2, p1: Vec2, q0: Vec2, q1: Vec2) -> bool {
        let c = |a: Vec2, b: Vec2| a.x * b.y - a.y * b.x;
        let (r, s) = (p1 - p0, q1 - q0);
        let den = c(r, s);
        if den.abs() < 1e-12 {
            return false;
        }
        let t = c(q0 - p0, s) / den;
        let u = c(q0 - p0, r) / den;
        (0.0..=1.0).contains(&t) && (0.0..=1.0).contains(&u)
    }
    let mut rng = Rng::new(9);
    let (mut n_overlap, mut n_apart) = (0, 0);
    for _ in 0..4000 {
        let mk = |rng: &mut Rng| Obb {
            center: Vec2::new(rng.uniform() as f32 * 5.0, rng.uniform() as f32 * 5.0),
            heading: rng.uniform() as f32 * 3.2,
            half: Vec2::new(
                0.2 + rng.uniform().abs() as f32 * 2.5,
                0.2 + rng.uniform().abs() as f32,
            ),
        };
        let (a, b) = (mk(&mut rng), mk(&mut rng));
        let (ca, cb) = (a.corners(), b.corners());
        let reference = ca.iter().any(|&p| inside(&b, p))
            || cb.iter().any(|&p| inside(&a, p))
            || (0..4)
                .any(|i| (0..4).any(|j| cross(ca[i], ca[(i + 1) % 4], cb[j], cb[(j + 1) % 4])));
        assert_eq!(a.overlaps(&b), reference, "{a:?} {b:?}");
        if reference {
            n_overlap += 1
        } else {
            n_apart += 1
        }
    }
    assert!(n_overlap > 500 && n_apart > 500);
}

#[test]
fn route_projection() {
    let route = [
        Vec2::new(0.0, 0.0),
        Vec2::new(10.0, 0.0),
        Vec2::new(10.0, 10.0),
    ];
    let (s, d) = pdm::project_on_route(&route, Vec2::new(5.0, 1.0));
    assert!((s - 5.0).abs() < 1e-5 && (d - 1.0).abs() < 1e-5);
    let (s, d) = pdm::project_on_route(&route, Vec2::new(11.0, 4.0));
    assert!((s - 14.0).abs() < 1e-5 && (d + 1.0).abs() < 1e-5);
}

#[test]
fn ade_averages_the_poses_up_to_the_horizon() {
    use ntr::metrics::ade::ade;
    let p = |x: f32, y: f32| Pose2 { x, y, heading: 0.0 };
    let gt = [p(1.0, 0.0), p(2.0, 0.0), p(3.0, 0.0), p(4.0, 0.0)];
    let pred = [p(1.0, 0.0), p(2.0, 1.0), p(3.0, 3.0), p(4.0, 0.0)];
    assert_eq!(ade(&pred, &gt, 0.5, 0.5), 0.0);
    assert_eq!(ade(&pred, &gt, 0.5, 1.0), 0.5);
    assert!((ade(&pred, &gt, 0.5, 1.5) - 4.0 / 3.0).abs() < 1e-6);
    assert_eq!(ade(&pred, &gt, 0.5, 2.0), 1.0);
    assert!(ade(&pred[..2], &gt, 0.5, 2.0).is_nan(), "too short");
}

/// Blind baselines on generated scenes: the expert has ADE 0 and the top PDMS, the ridge fit
/// beats constant velocity on its own training data.
#[test]
fn baselines_rank_the_expert_first() {
    use ntr::eval::baselines;
    use ntr::world;
    let cfg = world::WorldConfig {
        cameras: 1,
        width: 16,
        height: 8,
        ..Default::default()
    };
    let samples: Vec<_> = (0..12u64)
        .flat_map(|seed| world::generate_scene(seed, &cfg).unwrap())
        .collect();
    let rows = baselines::evaluate(&samples, &samples).unwrap();
    let [cv, ridge, expert] = [&rows[0], &rows[1], &rows[2]];
    assert_eq!(expert.ade.len(), 5);
    assert!(expert.ade.iter().all(|&a| a == 0.0));
    assert!(
        ridge.ade[4] < cv.ade[4],
        "ridge {:?} cv {:?}",
        ridge.ade,
        cv.ade
    );
    assert!(cv.ade[4] > 0.5);
    assert!(expert.pdms >= ridge.pdms && expert.pdms >= cv.pdms && expert.pdms > 0.9);
}

// ---- NAVSIM's scorer: simulated courses, progress against the expert ----

fn navsim(g: &SceneGeometry, e: &EgoState, expert: &Trajectory, t: &Trajectory) -> pdm::PdmScores {
    pdm::Scorer::new(g, e, expert).score(t)
}

#[test]
fn navsim_scorer_normalises_progress_against_the_expert() {
    let (g, e) = (road(), ego(10.0));
    let expert = cruise(10.0);
    let own = navsim(&g, &e, &expert, &expert);
    assert_eq!(
        (own.nc, own.dac, own.ttc, own.ep, own.c),
        (1.0, 1.0, 1.0, 1.0, 1.0)
    );
    assert!((own.pdms - 1.0).abs() < 1e-6);
    assert!(
        own.track_error < 0.01,
        "a cruise is driven as drawn: {}",
        own.track_error
    );
    // headings that do not fit the motion: the car follows them off the drawn line
    let mut jitter = expert.clone();
    for (i, p) in jitter.poses.iter_mut().enumerate() {
        p.heading = if i % 2 == 0 { 0.3 } else { -0.3 };
    }
    let j = navsim(&g, &e, &expert, &jitter);
    assert!(
        j.track_error > 0.2,
        "jittering headings: track error {}",
        j.track_error
    );
    // ~40 m of the expert's progress
    let r = pdm::Scorer::new(&g, &e, &expert).reference_progress();
    assert!((r - 40.0).abs() < 0.5, "reference progress {r}");
    // slower: the share of the expert's progress (the car first brakes from 10 m/s)
    let slow = navsim(&g, &e, &expert, &cruise(5.0));
    assert!(slow.ep > 0.5 && slow.ep < 0.65, "EP {}", slow.ep);
    assert!((slow.ep - slow.progress / r).abs() < 1e-5);
    // faster than the expert: 1, not more
    assert_eq!(navsim(&g, &e, &expert, &cruise(12.0)).ep, 1.0);
    // off the road: DAC 0 and no progress credit
    let off = navsim(&g, &e, &expert, &traj(|t| (10.0 * t, -1.5 * t * t)));
    assert_eq!((off.dac, off.ep, off.pdms), (0.0, 0.0, 0.0));
}

#[test]
fn navsim_progress_does_not_depend_on_the_other_proposals() {
    use ntr::data::Sample;
    use ntr::model::targets::pdm_targets;
    use std::sync::Arc;
    let sample = Arc::new(Sample {
        timestamp_ns: 0,
        scene: "hand".into(),
        cameras: vec![],
        ego: ego(10.0),
        expert: cruise(10.0),
        raters: vec![],
        geometry: Some(road()),
    });
    let flat = |ts: &[Trajectory]| -> Vec<f32> {
        ts.iter()
            .flat_map(|t| t.poses.iter().flat_map(|p| [p.x, p.y, p.heading]))
            .collect()
    };
    let off = traj(|t| (10.0 * t, -1.5 * t * t));
    let set = [cruise(5.0), off.clone(), cruise(10.0)];
    let st = pdm_targets(std::slice::from_ref(&sample), &flat(&set), &poses8(3));
    let ep: Vec<f32> = (0..3).map(|j| st.targets[j * 6 + 4]).collect();
    assert!(
        ep[0] > 0.5 && ep[0] < 0.65 && ep[1] == 0.0 && ep[2] == 1.0,
        "{ep:?}"
    );
    // no proposal valid: EP is 0 for all (it was 1 for all when normalised by the set's
    // best valid proposal), and the slow proposal scored alone keeps its EP
    let st = pdm_targets(
        std::slice::from_ref(&sample),
        &flat(&[off.clone(), off]),
        &poses8(2),
    );
    assert_eq!((st.targets[4], st.targets[10]), (0.0, 0.0));
    let alone = pdm_targets(&[sample], &flat(&[cruise(5.0)]), &poses8(1));
    assert_eq!(alone.targets[4], ep[0]);
    assert!(st.weights.iter().all(|&w| w == 1.0));
}

#[test]
fn navsim_gives_valid_proposals_full_progress_when_the_expert_stands() {
    let (g, e) = (road(), ego(0.0));
    let stand = traj(|_| (0.0, 0.0));
    assert_eq!(navsim(&g, &e, &stand, &stand).ep, 1.0);
    let creep = traj(|t| (0.5 * t, 0.0));
    assert_eq!(
        navsim(&g, &e, &stand, &creep).ep,
        1.0,
        "2 m: under 5 m, valid"
    );
    let mut g = road();
    g.agents.push(agent(AgentKind::Vehicle, 7.0, 0.0, 0.0, 0.0));
    let into = navsim(&g, &e, &stand, &traj(|t| (0.5 * t * t, 0.0)));
    assert_eq!(
        (into.nc, into.ep),
        (0.0, 0.0),
        "at fault: no progress credit"
    );
}

#[test]
fn tangent_headings_follow_the_motion() {
    use ntr::model::config::Headings;
    use ntr::model::targets::{tangent_headings, trajectories, with_headings};
    // a circle of radius 20 m at 10 m/s (heading 0.5 t): the chord through a pose's
    // neighbours is parallel to its tangent; the last pose's chord runs back to the pose
    // before, half a step's turn (0.125 rad) behind
    let r = 20.0f32;
    let arc = traj(|t| ((10.0 * t / r).sin() * r, r - (10.0 * t / r).cos() * r));
    let mut f = flat_poses(&arc);
    let drawn = f.clone();
    tangent_headings(&mut f);
    for (i, p) in arc.poses.iter().enumerate() {
        assert_eq!((f[i * 3], f[i * 3 + 1]), (p.x, p.y), "positions kept");
        let err = (f[i * 3 + 2] - 0.25 * (i + 1) as f32).abs();
        let bound = if i == 7 { 0.13 } else { 1e-4 };
        assert!(
            err < bound,
            "pose {i}: heading {}, error {err}",
            f[i * 3 + 2]
        );
    }
    // a stop: the heading of the last motion stays; standing from the start: the ego's 0
    let stop = traj(|t| (0.0, 4.0 * t.min(2.0)));
    let mut s = flat_poses(&stop);
    tangent_headings(&mut s);
    let h: Vec<f32> = s.chunks(3).map(|p| p[2]).collect();
    assert!(
        h.iter()
            .all(|&x| (x - std::f32::consts::FRAC_PI_2).abs() < 1e-6),
        "{h:?}"
    );
    let mut still = flat_poses(&traj(|_| (0.0, 0.0)));
    still.iter_mut().skip(2).step_by(3).for_each(|x| *x = 1.0);
    tangent_headings(&mut still);
    assert!(still.iter().skip(2).step_by(3).all(|&x| x == 0.0));
    // Predicted leaves the drawn headings; Tangent fixes a jittered proposal's simulated course
    assert_eq!(with_headings(&drawn, 8, Headings::Predicted), drawn);
    let (g, e) = (road(), ego(10.0));
    let mut jitter = cruise(10.0);
    for (i, p) in jitter.poses.iter_mut().enumerate() {
        p.heading = if i % 2 == 0 { 0.3 } else { -0.3 };
    }
    let fixed = &trajectories(&flat_poses(&jitter), 8, 0.5, Headings::Tangent)[0];
    let sc = navsim(&g, &e, &cruise(10.0), fixed);
    assert!(sc.track_error < 0.01, "track error {}", sc.track_error);
    assert_eq!(sc.pdms, 1.0);
}
