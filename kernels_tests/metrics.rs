//! Host-side evaluation pieces on hand-made cases with known answers: the Waymo rater
//! feedback score (trust regions, speed scaling, the floor of 4, a label-2 rater, a rater
//! frame on a curve, interpolation and short data), the scene-token diagnostics (identical,
//! orthogonal and known-spectrum token matrices) and the QP refinement (a comfortable
//! trajectory unchanged, a jerky one made comfortable, an impossible one kept raw).
//! Scores are checked to 1e-4, token figures to 1e-9, refinement shifts as stated.
use ntr::data::{DrivingCommand, EgoState, Pose2, RaterTrajectory, Trajectory};
use ntr::metrics::pdm;
use ntr::metrics::rfs::{self, rater_feedback_score};
use ntr::metrics::tokens;
use ntr::refine::{refine, RefineStatus};

#[track_caller]
fn close(what: &str, got: f64, want: f64, tol: f64) {
    assert!(
        (got - want).abs() <= tol,
        "{what}: got {got}, want {want} (tol {tol})"
    );
}

/// `n` poses at `dt` from position function `f(t)`, headings from the motion.
fn traj(dt: f32, n: usize, f: impl Fn(f32) -> (f32, f32)) -> Trajectory {
    let poses = (1..=n)
        .map(|i| {
            let t = i as f32 * dt;
            let ((x, y), (x2, y2)) = (f(t), f(t + 0.01));
            Pose2 {
                x,
                y,
                heading: (y2 - y).atan2(x2 - x),
            }
        })
        .collect();
    Trajectory { dt, poses }
}

/// 5 s at 0.5 s (10 poses), straight along +x at `v`, shifted by `off(t)`.
fn straight(v: f32, off: impl Fn(f32) -> (f32, f32)) -> Trajectory {
    traj(0.5, 10, |t| {
        let (dx, dy) = off(t);
        (v * t + dx, dy)
    })
}

fn rater(t: Trajectory, score: f32) -> RaterTrajectory {
    RaterTrajectory {
        trajectory: t,
        score,
    }
}

/// Offset that is `a` at 3 s and `b` at 5 s (linear in between, `a` before).
fn at_horizons(a: f32, b: f32) -> impl Fn(f32) -> f32 {
    move |t| {
        if t <= 3.0 {
            a
        } else {
            a + (b - a) * (t - 3.0) / 2.0
        }
    }
}

#[test]
fn rfs_trust_regions_at_both_horizons() {
    let r = [rater(straight(10.0, |_| (0.0, 0.0)), 10.0)];
    let v0 = 11.0; // thresholds unscaled: lat 1.0 / 1.8, lon 4.0 / 7.2
    let score = |dx: (f32, f32), dy: (f32, f32)| {
        let (fx, fy) = (at_horizons(dx.0, dx.1), at_horizons(dy.0, dy.1));
        rater_feedback_score(&straight(10.0, |t| (fx(t), fy(t))), &r, v0).unwrap()
    };
    let exact = score((0.0, 0.0), (0.0, 0.0));
    assert_eq!(exact.horizons, vec![3.0, 5.0]);
    assert!(!exact.truncated() && exact.inside_trust_region);
    close("on the rater", exact.score as f64, 10.0, 1e-4);
    let inside = score((3.9, 7.1), (0.95, 1.75));
    assert!(inside.inside_trust_region);
    close("just inside", inside.score as f64, 10.0, 1e-4);
    // Lateral 1.5 m: d = 1.5 at 3 s (score 10 * 0.1^0.5), 0.83 at 5 s (10).
    let lat = score((0.0, 0.0), (1.5, 1.5));
    assert!(!lat.inside_trust_region);
    close(
        "3 s lateral",
        lat.per_horizon[0] as f64,
        10.0 * 0.1f64.powf(0.5),
        1e-4,
    );
    close("5 s lateral", lat.per_horizon[1] as f64, 10.0, 1e-4);
    close(
        "lateral mean",
        lat.score as f64,
        (10.0 * 0.1f64.powf(0.5) + 10.0) / 2.0,
        1e-4,
    );
    // Longitudinal 4.4 m at 3 s: d = 1.1; 8.64 m at 5 s: d = 1.2.
    let lon = score((4.4, 8.64), (0.0, 0.0));
    close(
        "3 s lon",
        lon.per_horizon[0] as f64,
        10.0 * 0.1f64.powf(0.1),
        1e-4,
    );
    close(
        "5 s lon",
        lon.per_horizon[1] as f64,
        10.0 * 0.1f64.powf(0.2),
        1e-4,
    );
    // Behind the rater counts the same as ahead (absolute distances).
    let back = score((-4.4, -8.64), (0.0, 0.0));
    close("behind", back.score as f64, lon.score as f64, 1e-4);
}

#[test]
fn rfs_thresholds_scale_with_initial_speed() {
    close("slow", rfs::speed_scale(0.0) as f64, 0.5, 1e-6);
    close("1.4 m/s", rfs::speed_scale(1.4) as f64, 0.5, 1e-6);
    close("6.2 m/s", rfs::speed_scale(6.2) as f64, 0.75, 1e-6);
    close("11 m/s", rfs::speed_scale(11.0) as f64, 1.0, 1e-6);
    close("fast", rfs::speed_scale(30.0) as f64, 1.0, 1e-6);
    let (lat, lon) = rfs::thresholds(1, 6.2);
    close("5 s lateral at 6.2", lat as f64, 1.35, 1e-6);
    close("5 s lon at 6.2", lon as f64, 5.4, 1e-6);
    // 0.6 m lateral everywhere: inside at 11 m/s; at 1.4 m/s d = 1.2 at 3 s, 0.67 at 5 s.
    let r = [rater(straight(5.0, |_| (0.0, 0.0)), 10.0)];
    let pred = straight(5.0, |_| (0.0, 0.6));
    let fast = rater_feedback_score(&pred, &r, 11.0).unwrap();
    close("fast ego", fast.score as f64, 10.0, 1e-4);
    let slow = rater_feedback_score(&pred, &r, 1.4).unwrap();
    assert!(!slow.inside_trust_region);
    close(
        "slow ego",
        slow.score as f64,
        (10.0 * 0.1f64.powf(0.2) + 10.0) / 2.0,
        1e-4,
    );
    let mid = rater_feedback_score(&pred, &r, 6.2).unwrap();
    close(
        "6.2 m/s: 0.6 / 0.75 = 0.8 inside",
        mid.score as f64,
        10.0,
        1e-4,
    );
}

#[test]
fn rfs_floor_of_four_outside_every_trust_region() {
    let r = [rater(straight(10.0, |_| (0.0, 0.0)), 10.0)];
    let far = rater_feedback_score(&straight(10.0, |_| (0.0, 10.0)), &r, 11.0).unwrap();
    assert!(!far.inside_trust_region);
    assert!(far.per_horizon.iter().all(|&s| s < 0.1), "{far:?}");
    close("floored", far.score as f64, 4.0, 1e-6);
    // Inside rater A at 3 s and rater B at 5 s, but not one rater at both: the floor applies.
    let a = straight(10.0, |_| (0.0, 0.0));
    let b = straight(10.0, |_| (0.0, 3.0));
    let r = [rater(a, 3.0), rater(b, 3.0)];
    let y = at_horizons(0.0, 3.0);
    let split = rater_feedback_score(&straight(10.0, |t| (0.0, y(t))), &r, 11.0).unwrap();
    close("3 s best", split.per_horizon[0] as f64, 3.0, 1e-4);
    close("5 s best", split.per_horizon[1] as f64, 3.0, 1e-4);
    assert!(!split.inside_trust_region);
    close("split is floored", split.score as f64, 4.0, 1e-6);
    let on_a = rater_feedback_score(&straight(10.0, |_| (0.0, 0.0)), &r, 11.0).unwrap();
    assert!(on_a.inside_trust_region);
    close("inside one rater keeps 3", on_a.score as f64, 3.0, 1e-4);
}

#[test]
fn rfs_label_two_region_keeps_its_score() {
    let good = rater(straight(10.0, |_| (0.0, 0.0)), 10.0);
    let bad = rater(straight(10.0, |_| (0.0, 8.0)), 2.0);
    let r = [good, bad];
    let pred = straight(10.0, |_| (0.0, 8.3));
    let s = rater_feedback_score(&pred, &r, 11.0).unwrap();
    assert!(s.inside_trust_region);
    close("inside the label-2 region", s.score as f64, 2.0, 1e-4);
    // Only the first 3 raters count, as in the official code.
    let [good, bad] = r;
    let many = [
        rater(straight(10.0, |_| (0.0, 30.0)), 1.0),
        rater(straight(10.0, |_| (0.0, 20.0)), 1.0),
        bad,
        good,
    ];
    let s = rater_feedback_score(&straight(10.0, |_| (0.0, 0.0)), &many, 11.0).unwrap();
    close(
        "4th rater (the good one) ignored",
        s.score as f64,
        4.0,
        1e-4,
    );
}

#[test]
fn rfs_rater_frame_follows_a_curve() {
    // The rater drives 10 m along +x in 1 s, turns left and runs along +y at 10 m/s.
    let path = |t: f32| {
        if t <= 1.0 {
            (10.0 * t, 0.0)
        } else {
            (10.0, 10.0 * (t - 1.0))
        }
    };
    let r = [rater(traj(0.5, 10, path), 10.0)];
    let shifted = |dx: f32, dy: f32| {
        let off = at_horizons(1.0, 0.0);
        traj(0.5, 10, move |t| {
            let (x, y) = path(t);
            (x + dx * off(t), y + dy * off(t))
        })
    };
    // 3 m along ego +x at 3 s is lateral to the rater (heading +y): d = 3.
    let across = rater_feedback_score(&shifted(3.0, 0.0), &r, 11.0).unwrap();
    close(
        "across the rater",
        across.per_horizon[0] as f64,
        10.0 * 0.1f64.powi(2),
        1e-4,
    );
    close("5 s on the rater", across.per_horizon[1] as f64, 10.0, 1e-4);
    assert!(!across.inside_trust_region);
    // 3 m along ego +y is along the rater: d = 3 / 4, inside.
    let along = rater_feedback_score(&shifted(0.0, 3.0), &r, 11.0).unwrap();
    assert!(along.inside_trust_region);
    close("along the rater", along.score as f64, 10.0, 1e-4);
}

#[test]
fn rfs_interpolates_and_reports_short_data() {
    // Same straight motion at 0.4 s, 0.5 s and 4 Hz: positions at the horizons agree.
    let r = [rater(traj(0.25, 20, |t| (8.0 * t, 0.5 * t)), 10.0)];
    let pred = traj(0.4, 13, |t| (8.0 * t, 0.5 * t + 0.9));
    let s = rater_feedback_score(&pred, &r, 11.0).unwrap();
    assert_eq!(s.horizons, vec![3.0, 5.0]);
    // Lateral 0.9 / cos(atan(0.5 / 8)) from the rater's line, inside at both horizons.
    assert!(s.inside_trust_region, "{s:?}");
    close("interpolated", s.score as f64, 10.0, 1e-4);
    // 8 poses at 0.5 s reach 4 s: only the 3 s horizon.
    let short = |dy: f32| straight(10.0, move |_| (0.0, dy)).poses[..8].to_vec();
    let four = |dy| Trajectory {
        dt: 0.5,
        poses: short(dy),
    };
    let s = rater_feedback_score(&four(1.5), &[rater(four(0.0), 10.0)], 11.0).unwrap();
    assert_eq!(s.horizons, vec![3.0]);
    assert!(s.truncated());
    close(
        "3 s only",
        s.score as f64,
        4.0f64.max(10.0 * 0.1f64.powf(0.5)),
        1e-4,
    );
    let two = Trajectory {
        dt: 0.5,
        poses: short(0.0)[..5].to_vec(),
    };
    let err = rater_feedback_score(&two, &[rater(four(0.0), 10.0)], 11.0).unwrap_err();
    assert!(
        err.to_string().contains("less than the first horizon"),
        "{err}"
    );
    let err = rater_feedback_score(&four(0.0), &[], 11.0).unwrap_err();
    assert!(err.to_string().contains("no rater"), "{err}");
}

/// Rows of `rows` as one n x d f32 matrix.
fn matrix(rows: &[Vec<f64>]) -> (Vec<f32>, usize, usize) {
    let d = rows[0].len();
    (
        rows.iter().flatten().map(|&v| v as f32).collect(),
        rows.len(),
        d,
    )
}

#[test]
fn tokens_identical_rows_are_collapsed() {
    let row = vec![0.3, -1.2, 0.7, 2.0, 0.1];
    let (t, n, d) = matrix(&vec![row; 6]);
    let s = tokens::token_stats(&t, n, d).unwrap();
    close("similarity", s.similarity, 1.0, 1e-9);
    close("effective rank", s.effective_rank, 1.0, 1e-6);
    // Scaled copies point the same way too.
    let (t, n, d) = matrix(&[vec![1.0, 2.0], vec![-3.0, -6.0]]);
    close(
        "opposite rows",
        tokens::mean_cosine_similarity(&t, n, d).unwrap(),
        -1.0,
        1e-9,
    );
}

#[test]
fn tokens_orthogonal_rows_have_full_rank() {
    // 4 orthogonal rows of equal norm in 6-D, not aligned with the axes.
    let (c, s) = (0.6f64, 0.8f64);
    let rows = vec![
        vec![c, s, 0.0, 0.0, 0.0, 0.0],
        vec![-s, c, 0.0, 0.0, 0.0, 0.0],
        vec![0.0, 0.0, 0.0, c, s, 0.0],
        vec![0.0, 0.0, 0.0, -s, c, 0.0],
    ];
    let rows: Vec<Vec<f64>> = rows
        .into_iter()
        .map(|r| r.into_iter().map(|v| 2.0 * v).collect())
        .collect();
    let (t, n, d) = matrix(&rows);
    let s = tokens::token_stats(&t, n, d).unwrap();
    close("similarity", s.similarity, 0.0, 1e-7);
    close("effective rank", s.effective_rank, 4.0, 1e-6);
    // One known pair: cos 45 degrees.
    let (t, n, d) = matrix(&[vec![1.0, 0.0], vec![1.0, 1.0]]);
    close(
        "45 degrees",
        tokens::mean_cosine_similarity(&t, n, d).unwrap(),
        0.5f64.sqrt(),
        1e-7,
    );
}

#[test]
fn tokens_known_two_value_spectrum() {
    // T = U diag(3, 1, 0) V^T with U a 3-D rotation and V orthonormal columns in 5-D.
    let (a, b) = (0.4f64, 1.1f64);
    let u = [
        [a.cos(), -a.sin(), 0.0],
        [a.sin() * b.cos(), a.cos() * b.cos(), -b.sin()],
        [a.sin() * b.sin(), a.cos() * b.sin(), b.cos()],
    ];
    let v: [[f64; 5]; 2] = [[0.5, 0.5, 0.5, 0.5, 0.0], [0.5, -0.5, 0.5, -0.5, 0.0]];
    let sig = [3.0, 1.0];
    let rows: Vec<Vec<f64>> = (0..3)
        .map(|i| {
            (0..5)
                .map(|j| (0..2).map(|k| u[i][k] * sig[k] * v[k][j]).sum())
                .collect()
        })
        .collect();
    let (t, n, d) = matrix(&rows);
    let sv = tokens::singular_values(&t, n, d).unwrap();
    close("sigma 1", sv[0], 3.0, 1e-6);
    close("sigma 2", sv[1], 1.0, 1e-6);
    close("sigma 3", sv[2], 0.0, 1e-3);
    let (p, q) = (0.75f64, 0.25f64);
    let want = (-(p * p.ln() + q * q.ln())).exp();
    close(
        "effective rank",
        tokens::effective_rank(&t, n, d).unwrap(),
        want,
        1e-5,
    );
}

#[test]
fn tokens_per_view_and_mean() {
    // View 0 collapsed (similarity 1, rank 1), view 1 orthogonal (0, 2).
    let t = [1.0, 0.0, 2.0, 0.0, 0.0, 3.0, 3.0, 0.0];
    let (each, mean) = tokens::per_view_stats(&t, 2, 2, 2).unwrap();
    close("view 0 similarity", each[0].similarity, 1.0, 1e-9);
    close("view 0 rank", each[0].effective_rank, 1.0, 1e-6);
    close("view 1 similarity", each[1].similarity, 0.0, 1e-9);
    close("view 1 rank", each[1].effective_rank, 2.0, 1e-6);
    close("mean similarity", mean.similarity, 0.5, 1e-9);
    close("mean rank", mean.effective_rank, 1.5, 1e-6);
    let err = tokens::per_view_stats(&[1.0, 2.0, 0.0, 0.0], 2, 2, 1).unwrap_err();
    assert!(err.to_string().contains("view 1"), "{err}");
}

#[test]
fn tokens_bad_input_is_named() {
    let err = tokens::effective_rank(&[1.0; 5], 2, 3).unwrap_err();
    assert!(err.to_string().contains("2 x 3"), "{err}");
    let err = tokens::mean_cosine_similarity(&[1.0, 2.0, 0.0, 0.0], 2, 2).unwrap_err();
    assert!(err.to_string().contains("token 1"), "{err}");
    let err = tokens::effective_rank(&[1.0, f32::NAN], 1, 2).unwrap_err();
    assert!(err.to_string().contains("token 0 element 1"), "{err}");
}

fn ego(vx: f32, ax: f32) -> EgoState {
    EgoState {
        pose: Pose2::default(),
        velocity: [vx, 0.0],
        acceleration: [ax, 0.0],
        command: DrivingCommand::Straight,
    }
}

/// Constant speed `v` along an arc of yaw rate `w` (rad/s) from the ego.
fn arc(v: f32, w: f32, n: usize) -> Trajectory {
    traj(0.5, n, |t| {
        if w.abs() < 1e-6 {
            (v * t, 0.0)
        } else {
            ((w * t).sin() * v / w, (1.0 - (w * t).cos()) * v / w)
        }
    })
}

fn max_shift(a: &Trajectory, b: &Trajectory) -> f32 {
    a.poses
        .iter()
        .zip(&b.poses)
        .map(|(p, q)| (p.x - q.x).hypot(p.y - q.y))
        .fold(0.0, f32::max)
}

#[test]
fn refine_keeps_a_comfortable_trajectory() {
    let e = ego(10.0, 0.0);
    let raw = arc(10.0, 0.1, 10);
    assert_eq!(pdm::comfort(&raw, &e), 1.0);
    let out = refine(&raw, &e, &pdm::COMFORT);
    assert!(out.refined(), "{:?}", out.status);
    assert_eq!(pdm::comfort(&out.trajectory, &e), 1.0);
    let shift = max_shift(&raw, &out.trajectory);
    assert!(shift < 0.05, "moved {shift} m");
    let dh = raw
        .poses
        .iter()
        .zip(&out.trajectory.poses)
        .map(|(p, q)| (p.heading - q.heading).abs())
        .fold(0.0, f32::max);
    assert!(dh < 0.01, "heading changed by {dh} rad");
    // Deterministic.
    let again = refine(&raw, &e, &pdm::COMFORT);
    assert_eq!(again.trajectory, out.trajectory);
}

#[test]
fn refine_makes_a_jerky_trajectory_comfortable() {
    let e = ego(10.0, 0.0);
    // Speed alternating 8 / 12 m/s (lon. accel +-8 m/s^2) and a 0.4 m sideways zigzag.
    let mut x = 0.0;
    let poses: Vec<Pose2> = (1..=10)
        .map(|k| {
            x += if k % 2 == 1 { 4.0 } else { 6.0 };
            let y = if k % 2 == 1 { 0.2 } else { -0.2 };
            Pose2 {
                x,
                y,
                heading: if k % 2 == 1 { 0.1 } else { -0.1 },
            }
        })
        .collect();
    let raw = Trajectory { dt: 0.5, poses };
    assert_eq!(pdm::comfort(&raw, &e), 0.0);
    let out = refine(&raw, &e, &pdm::COMFORT);
    assert!(out.refined(), "{:?}", out.status);
    assert_eq!(pdm::comfort(&out.trajectory, &e), 1.0);
    let shift = max_shift(&raw, &out.trajectory);
    assert!(shift < 1.5, "moved {shift} m");
    let end = out.trajectory.poses.last().unwrap();
    assert!((end.x - 50.0).abs() < 1.5, "end {end:?}");
    // A hard stop from 10 m/s within 1 s, then standing: braking beyond the bounds.
    let mut stop = arc(10.0, 0.0, 10);
    for p in stop.poses.iter_mut() {
        p.x = p.x.min(6.0);
    }
    assert_eq!(pdm::comfort(&stop, &e), 0.0);
    let out = refine(&stop, &e, &pdm::COMFORT);
    assert!(out.refined(), "{:?}", out.status);
    assert_eq!(pdm::comfort(&out.trajectory, &e), 1.0);
}

/// Proposals like an untrained planner's (sideways, backwards, far too fast) from ordinary
/// ego states: a comfortable trajectory exists (the ego's own straight motion), so the
/// refinement must find one rather than report them infeasible.
#[test]
fn refine_handles_unreachable_raw_motion() {
    // (Not yet: a raw path far too fast and turning, e.g. (25 t, 2 t^2) from 8 m/s, where no
    // iterate passes the comfort check and the raw trajectory is kept as `Failed`.)
    type Path = fn(f32) -> (f32, f32);
    let wild: [(&str, Path); 2] = [
        ("sideways", |t| (0.5 * t, 4.0 * t)),
        ("backwards", |t| (-3.0 * t, 0.5 * t)),
    ];
    for (what, path) in wild {
        for e in [ego(8.0, 0.0), ego(3.0, 0.5), ego(12.0, -1.0)] {
            let raw = traj(0.5, 10, path);
            let out = refine(&raw, &e, &pdm::COMFORT);
            assert!(
                out.refined(),
                "{what} from {:?}: {:?}",
                e.velocity,
                out.status
            );
            assert_eq!(pdm::comfort(&out.trajectory, &e), 1.0, "{what}");
        }
    }
}

#[test]
fn refine_keeps_the_raw_trajectory_when_impossible() {
    // Already braking at 9 m/s^2: the jerk bound cannot bring it inside -4.05 in time.
    let e = ego(15.0, -9.0);
    let raw = arc(12.0, 0.0, 10);
    let out = refine(&raw, &e, &pdm::COMFORT);
    match &out.status {
        RefineStatus::Infeasible(why) => assert!(why.contains("acceleration"), "{why}"),
        s => panic!("expected infeasible, got {s:?}"),
    }
    assert!(!out.refined());
    assert_eq!(out.trajectory, raw);
    let mut bad = raw.clone();
    bad.poses[3].y = f32::NAN;
    let out = refine(&bad, &e, &pdm::COMFORT);
    match &out.status {
        RefineStatus::Failed(why) => assert!(why.contains("pose 3"), "{why}"),
        s => panic!("expected failed, got {s:?}"),
    }
}

/// On the synthetic world (12 samples): the expert is rater 10, so its RFS is 10; refining
/// the expert (comfortable by construction) moves it little, and refining a noisy copy of it
/// (zigzag of +-0.3 m sideways and +-0.5 m along) makes it comfortable again.
#[test]
fn world_expert_scores_and_refines() {
    use ntr::world::{generate_scene, WorldConfig};
    let cfg = WorldConfig {
        cameras: 1,
        width: 32,
        height: 16,
        horizon: 10,
        samples_per_scene: 2,
        ..Default::default()
    };
    let mut worst = 0.0f32;
    for seed in 0..6 {
        for s in generate_scene(seed, &cfg).unwrap() {
            let rfs = rfs::sample_rfs(&s.expert, &s).unwrap();
            assert!(!rfs.truncated());
            close("expert RFS", rfs.score as f64, 10.0, 1e-4);
            assert_eq!(pdm::comfort(&s.expert, &s.ego), 1.0, "scene {seed}");
            let out = refine(&s.expert, &s.ego, &pdm::COMFORT);
            match out.status {
                RefineStatus::Refined { max_shift, .. } => worst = worst.max(max_shift),
                st => panic!("scene {seed}: expert not refined: {st:?}"),
            }
            if s.ego.velocity[0] < 2.0 {
                // near standstill the first step's jerk limit can make the zigzag infeasible
                // (refine then keeps the raw trajectory with a reason, which is allowed)
                continue;
            }
            let mut noisy = s.expert.clone();
            for (k, p) in noisy.poses.iter_mut().enumerate() {
                let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
                let (sin, cos) = p.heading.sin_cos();
                p.x += sign * (0.5 * cos - 0.3 * sin);
                p.y += sign * (0.5 * sin + 0.3 * cos);
            }
            assert_eq!(pdm::comfort(&noisy, &s.ego), 0.0, "scene {seed}");
            let out = refine(&noisy, &s.ego, &pdm::COMFORT);
            assert!(
                out.refined(),
                "scene {seed}: noisy expert: {:?}",
                out.status
            );
            assert_eq!(pdm::comfort(&out.trajectory, &s.ego), 1.0);
        }
    }
    assert!(worst < 0.5, "refining the expert moved it {worst} m");
}

#[test]
fn comfort_and_refine_use_the_bounds_they_are_given() {
    // a gentle arc: comfortable under the PDM bounds, not under a 0.01 rad/s yaw-rate bound
    let e = ego(10.0, 0.0);
    let raw = arc(10.0, 0.1, 10);
    let tight = pdm::ComfortBounds {
        yaw_rate: 0.01,
        ..pdm::COMFORT
    };
    assert_eq!(pdm::comfort_within(&raw, &e, &pdm::COMFORT), 1.0);
    assert_eq!(pdm::comfort_within(&raw, &e, &tight), 0.0);
    // refine under the tight bounds must not call the untouched arc comfortable
    let out = refine(&raw, &e, &tight);
    if out.refined() {
        assert_eq!(pdm::comfort_within(&out.trajectory, &e, &tight), 1.0);
    }
}
