//! NAVSIM's proposal simulator (`metrics::sim`) and its pieces, on cases with known answers
//! and against an independent numpy implementation (`data/navsim_sim.py`, explicit matrices
//! and pinv where ours is closed form): every state of every case to 1e-4. Also the
//! Savitzky-Golay filter against scipy's values (1e-8) and exact on polynomials, NAVSIM's
//! comfort on simulated states, and the AUC of the scorer's diagnostics.
mod common;
use ntr::data::{DrivingCommand, EgoState, Pose2, Trajectory};
use ntr::metrics::auc::auc;
use ntr::metrics::pdm::comfort_of_states;
use ntr::metrics::savgol::savgol;
use ntr::metrics::sim::{simulate, SimState, SIM_DT, WHEEL_BASE};

fn ego(v: f32, a: f32, ay: f32) -> EgoState {
    EgoState {
        pose: Pose2::default(),
        velocity: [v, 0.0],
        acceleration: [a, ay],
        command: DrivingCommand::Straight,
    }
}

/// 10 poses at 0.5 s from position function `f(t) -> (x, y)`, headings from the motion.
fn traj(f: impl Fn(f32) -> (f32, f32)) -> Trajectory {
    common::drawn_trajectory(10, f)
}

fn at(states: &[SimState], t: f32) -> SimState {
    states[(t / SIM_DT).round() as usize]
}

#[test]
fn savgol_matches_scipy() {
    // scipy.signal.savgol_filter(y, window, poly, deriv=d, delta=0.1), scipy 1.17
    let y = [0.3, -1.2, 0.8, 2.5, 1.1, -0.4, 0.0, 3.3, 2.2, -1.7, 0.9];
    let cases: [(usize, usize, usize, [f64; 11]); 4] = [
        (
            11,
            2,
            0,
            [
                -0.3034965035,
                0.2004195804,
                0.6038694639,
                0.9068531469,
                1.1093706294,
                1.2114219114,
                1.213006993,
                1.1141258741,
                0.9147785548,
                0.614965035,
                0.2146853147,
            ],
        ),
        (
            11,
            2,
            1,
            [
                5.5414918415,
                4.5368298368,
                3.5321678322,
                2.5275058275,
                1.5228438228,
                0.5181818182,
                -0.4864801865,
                -1.4911421911,
                -2.4958041958,
                -3.5004662005,
                -4.5051282051,
            ],
        ),
        (
            5,
            2,
            1,
            [
                5.5857142857,
                5.4428571429,
                5.3,
                1.9,
                -4.5,
                0.5,
                5.9,
                -0.4,
                -3.2,
                -9.2,
                -15.2,
            ],
        ),
        (
            5,
            3,
            2,
            [
                658.5714285714,
                328.5714285714,
                -1.4285714286,
                -144.2857142857,
                -38.5714285714,
                161.4285714286,
                52.8571428571,
                -185.7142857143,
                -60.0,
                485.0,
                1030.0,
            ],
        ),
    ];
    for (w, p, d, want) in cases {
        let got = savgol(&y, w, p, d, 0.1);
        for (i, (g, e)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - e).abs() < 1e-8 * e.abs().max(1.0),
                "window {w} poly {p} deriv {d} at {i}: {g} vs scipy {e}"
            );
        }
    }
}

#[test]
fn savgol_is_exact_on_polynomials() {
    // a cubic through 21 samples at 0.1: poly 3 reproduces it and its derivatives everywhere,
    // the edges included
    let f = |t: f64| 1.0 - 2.0 * t + 3.0 * t * t - 0.5 * t * t * t;
    let df = |t: f64| -2.0 + 6.0 * t - 1.5 * t * t;
    let ddf = |t: f64| 6.0 - 3.0 * t;
    let ts: Vec<f64> = (0..21).map(|i| i as f64 * 0.1).collect();
    let y: Vec<f64> = ts.iter().map(|&t| f(t)).collect();
    for w in [5, 7, 21] {
        let (v, d1, d2) = (
            savgol(&y, w, 3, 0, 0.1),
            savgol(&y, w, 3, 1, 0.1),
            savgol(&y, w, 3, 2, 0.1),
        );
        for (i, &t) in ts.iter().enumerate() {
            assert!((v[i] - f(t)).abs() < 1e-9, "w {w} value at {t}");
            assert!((d1[i] - df(t)).abs() < 1e-8, "w {w} slope at {t}");
            assert!((d2[i] - ddf(t)).abs() < 1e-6, "w {w} curvature at {t}");
        }
    }
    // a window longer than the series is clamped to it; too short for the order gives zeros
    assert_eq!(savgol(&y[..3], 5, 2, 0, 0.1).len(), 3);
    assert_eq!(savgol(&y[..2], 5, 2, 0, 0.1), vec![0.0, 0.0]);
}

/// The cases both implementations simulate: (what, proposal, ego speed, accel, lateral accel).
fn cases() -> Vec<(&'static str, Trajectory, f32, f32, f32)> {
    let mut jitter = traj(|t| (8.0 * t, 0.0));
    for (i, p) in jitter.poses.iter_mut().enumerate() {
        p.heading = if i % 2 == 0 { 0.3 } else { -0.3 };
    }
    let r = 20.0f32;
    vec![
        ("cruise", traj(|t| (10.0 * t, 0.0)), 10.0, 0.0, 0.0),
        (
            "accelerate",
            traj(|t| (5.0 * t + 0.75 * t * t, 0.0)),
            5.0,
            0.0,
            0.0,
        ),
        (
            "brake to a stop",
            traj(|t| {
                let t = t.min(4.0);
                (8.0 * t - t * t, 0.0)
            }),
            8.0,
            -2.0,
            0.0,
        ),
        (
            "lane change",
            traj(|t| {
                let u = (t / 5.0).min(1.0);
                (9.0 * t, 3.5 * (3.0 * u * u - 2.0 * u * u * u))
            }),
            9.0,
            0.0,
            0.0,
        ),
        (
            "left turn already steering",
            traj(move |t| {
                let a = 6.0 * t / r;
                (r * a.sin(), r * (1.0 - a.cos()))
            }),
            6.0,
            0.0,
            36.0 / r,
        ),
        ("heading jitter", jitter, 8.0, 0.5, 0.0),
        ("sideways", traj(|t| (0.0, 2.0 * t)), 3.0, 0.0, 0.0),
        ("standstill", traj(|_| (0.0, 0.0)), 0.0, 0.0, 0.0),
    ]
}

#[test]
fn the_simulator_matches_an_independent_numpy_implementation() {
    let cases = cases();
    let json: Vec<serde_json::Value> = cases
        .iter()
        .map(|(_, t, v, a, ay)| {
            serde_json::json!({
                "dt": t.dt,
                "poses": t.poses.iter().map(|p| [p.x, p.y, p.heading]).collect::<Vec<_>>(),
                "v": v, "a": a, "ay": ay,
            })
        })
        .collect();
    let path = std::env::temp_dir().join(format!("ntr-sim-cases-{}.json", std::process::id()));
    std::fs::write(&path, serde_json::to_string(&json).unwrap()).unwrap();
    let Some(out) = common::run_python("numpy", "NTR_REQUIRE_PY_NUMPY", "navsim_sim.py", &[&path])
    else {
        return;
    };
    let theirs: Vec<Vec<Vec<f64>>> = serde_json::from_str(&out).unwrap();
    let mut worst = 0.0f64;
    for ((what, t, v, a, ay), want) in cases.iter().zip(&theirs) {
        let ours = simulate(t, &ego(*v, *a, *ay));
        assert_eq!(ours.len(), want.len(), "{what}: states");
        for (k, (s, w)) in ours.iter().zip(want).enumerate() {
            let got = [
                s.pose.x,
                s.pose.y,
                s.pose.heading,
                s.speed,
                s.accel,
                s.steer,
            ];
            for (j, (g, e)) in got.iter().zip(w).enumerate() {
                let d = (*g as f64 - e).abs();
                worst = worst.max(d);
                assert!(
                    d < 1e-4 * e.abs().max(1.0),
                    "{what}: state {k} field {j}: ours {g}, numpy {e}"
                );
            }
        }
    }
    eprintln!("worst difference {worst:.2e}");
}

#[test]
fn a_cruise_is_tracked_exactly_and_a_lane_change_closely() {
    let e = ego(10.0, 0.0, 0.0);
    let s = simulate(&traj(|t| (10.0 * t, 0.0)), &e);
    assert_eq!(s.len(), 51, "5 s at 10 Hz and the start");
    let end = at(&s, 5.0);
    assert!((end.pose.x - 50.0).abs() < 1e-3 && end.pose.y.abs() < 1e-6);
    assert!(s.iter().all(|st| (st.speed - 10.0).abs() < 1e-4));
    assert_eq!(comfort_of_states(&s), 1.0);

    let lane = traj(|t| {
        let u = (t / 5.0).min(1.0);
        (9.0 * t, 3.5 * (3.0 * u * u - 2.0 * u * u * u))
    });
    let s = simulate(&lane, &ego(9.0, 0.0, 0.0));
    for (i, p) in lane.poses.iter().enumerate() {
        let q = at(&s, (i + 1) as f32 * 0.5).pose;
        let d = (p.x - q.x).hypot(p.y - q.y);
        assert!(d < 0.5, "pose {i}: simulated {q:?} is {d} m from {p:?}");
    }
    assert_eq!(
        comfort_of_states(&s),
        1.0,
        "a gentle lane change is comfortable"
    );
}

#[test]
fn the_car_lags_its_commands_and_respects_its_limits() {
    // a proposal that jumps to 20 m/s at once: the car accelerates through the 0.2 s lag
    let s = simulate(&traj(|t| (20.0 * t, 0.0)), &ego(5.0, 0.0, 0.0));
    assert!(at(&s, 0.1).accel < 10.0 && at(&s, 0.1).accel > 0.0);
    assert!(s.windows(2).all(|w| w[1].speed >= w[0].speed - 1e-4));
    assert_eq!(
        comfort_of_states(&s),
        0.0,
        "15 m/s more within 5 s is not comfortable"
    );
    // a hairpin at walking pace: the steering angle stays within +-pi/3
    let s = simulate(
        &traj(|t| (3.0 * t.sin(), 3.0 * (1.0 - t.cos()))),
        &ego(3.0, 0.0, 0.0),
    );
    assert!(s
        .iter()
        .all(|st| st.steer.abs() <= std::f32::consts::FRAC_PI_3 + 1e-6));
    // standing still with a standing reference: the stopping controller holds it
    let s = simulate(&traj(|_| (0.0, 0.0)), &ego(0.0, 0.0, 0.0));
    assert!(s
        .iter()
        .all(|st| st.pose.x.abs() < 1e-6 && st.speed.abs() < 1e-6));
    // the initial steering angle explains the ego's lateral acceleration
    let s = simulate(&traj(|t| (6.0 * t, 0.0)), &ego(6.0, 0.0, 1.8));
    assert!((s[0].steer as f64 - (WHEEL_BASE * 1.8 / 36.0).atan()).abs() < 1e-6);
    assert!((s[0].yaw_rate - 0.3).abs() < 1e-4, "yaw rate a_y / v");
}

#[test]
fn comfort_of_states_catches_each_kind_of_discomfort() {
    let e = ego(10.0, 0.0, 0.0);
    assert_eq!(
        comfort_of_states(&simulate(&traj(|t| (10.0 * t, 0.0)), &e)),
        1.0
    );
    let hard_brake = traj(|t| {
        let t = t.min(10.0 / 6.0);
        (10.0 * t - 3.0 * t * t, 0.0)
    });
    assert_eq!(
        comfort_of_states(&simulate(&hard_brake, &e)),
        0.0,
        "-6 m/s^2"
    );
    // a slalom the car follows: headings +-0.54 rad, yaw rate about 1.6 rad/s
    let slalom = traj(|t| (10.0 * t, 2.0 * (3.0 * t).sin()));
    assert_eq!(comfort_of_states(&simulate(&slalom, &e)), 0.0, "a slalom");
    // positions jumping sideways at a steady heading: the tracker holds the heading and the
    // course stays comfortable (NAVSIM smooths what a car cannot do)
    let mut jumps = traj(|t| (10.0 * t, 0.0));
    for (i, p) in jumps.poses.iter_mut().enumerate() {
        p.y = if i % 2 == 0 { 0.8 } else { -0.8 };
    }
    assert_eq!(comfort_of_states(&simulate(&jumps, &e)), 1.0, "jumps");
    let tight = traj(|t| {
        let a = 10.0 * t / 15.0;
        (15.0 * a.sin(), 15.0 * (1.0 - a.cos()))
    });
    assert_eq!(
        comfort_of_states(&simulate(&tight, &e)),
        0.0,
        "6.7 m/s^2 sideways, 0.67 rad/s"
    );
}

#[test]
fn auc_ranks_positives_above_negatives() {
    let y = [false, false, true, true];
    assert_eq!(auc(&[0.1, 0.2, 0.8, 0.9], &y), Some(1.0));
    assert_eq!(auc(&[0.9, 0.8, 0.2, 0.1], &y), Some(0.0));
    assert_eq!(auc(&[0.5; 4], &y), Some(0.5), "ties count one half");
    assert_eq!(auc(&[0.1, 0.6, 0.5, 0.9], &y), Some(0.75));
    assert_eq!(auc(&[0.1, 0.2], &[true, true]), None, "one class");
}
