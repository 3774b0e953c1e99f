//! The PNG pictures and plots: each file is a valid PNG of the expected size, and the drawn
//! content is where it should be (series and bar colours present, the attention blend
//! exact per patch, the expert, selected trajectory, agents and road at their pixels).
use glam::Vec2;
use ntr::data::{AgentKind, AgentTrack, Pose2, SceneGeometry, Trajectory};
use ntr::report::{self, pictures, plots};
use std::path::{Path, PathBuf};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("ntr-report-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn load(path: &Path) -> image::RgbImage {
    image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8()
}

fn count(img: &image::RgbImage, c: plotters::style::RGBColor) -> usize {
    img.pixels().filter(|p| p.0 == [c.0, c.1, c.2]).count()
}

#[test]
fn loss_curves_draw_each_run() {
    let dir = scratch("loss");
    let (a, b) = (dir.join("a.jsonl"), dir.join("b.jsonl"));
    let log = |scale: f64| {
        (0..50)
            .map(|s| {
                format!(
                    "{{\"step\": {s}, \"loss\": {}, \"lr\": 0.001}}\n",
                    scale / (1.0 + s as f64)
                )
            })
            .collect::<String>()
    };
    std::fs::write(&a, log(2.0)).unwrap();
    std::fs::write(&b, log(1.0) + "\n").unwrap();
    let out = dir.join("loss.png");
    report::loss_curves(&[("ntr", &a), ("baseline", &b)], &["loss"], &out).unwrap();
    let img = load(&out);
    assert_eq!(img.dimensions(), plots::PLOT_SIZE);
    for (i, c) in plots::PALETTE[..2].iter().enumerate() {
        assert!(
            count(&img, *c) > 200,
            "series {i} colour drawn {} px",
            count(&img, *c)
        );
    }
    assert_eq!(count(&img, plots::PALETTE[2]), 0);
    // Bad input names the file and line; missing keys name the files.
    std::fs::write(&b, "{\"step\": 0, \"loss\": 1}\nnot json\n").unwrap();
    let err = report::loss_curves(&[("b", &b)], &["loss"], &out).unwrap_err();
    assert!(err.to_string().contains("b.jsonl line 2"), "{err}");
    let err = report::loss_curves(&[("a", &a)], &["nope"], &out).unwrap_err();
    assert!(
        err.to_string().contains("nope") && err.to_string().contains("a.jsonl"),
        "{err}"
    );
}

#[test]
fn metric_bars_one_colour_per_arm() {
    let dir = scratch("bars");
    let out = dir.join("bars.png");
    let values = vec![vec![7.5, 1.2, 0.8], vec![6.0, 1.6, f64::NAN]];
    report::metric_bars(&["ntr", "baseline"], &["RFS", "ADE", "PDMS"], &values, &out).unwrap();
    let img = load(&out);
    assert_eq!(img.dimensions(), plots::PLOT_SIZE);
    let (a, b) = (
        count(&img, plots::PALETTE[0]),
        count(&img, plots::PALETTE[1]),
    );
    assert!(a > 1000 && b > 1000, "bar pixels {a} / {b}");
    let err = report::metric_bars(&["a"], &["x", "y"], &[vec![1.0]], &out).unwrap_err();
    assert!(err.to_string().contains("1 arms x 2 metrics"), "{err}");
}

#[test]
fn attention_overlay_blends_per_patch() {
    let dir = scratch("attn");
    let (w, h) = (28u32, 14u32);
    let rgb: Vec<u8> = (0..w * h).flat_map(|_| [100u8, 120, 140]).collect();
    // 2 x 2 patches (row-major): bottom-right most attended, top-right half-way.
    let out = dir.join("attn.png");
    report::attention_overlay(&rgb, w, h, &[0.1, 0.5, 0.1, 0.9], 2, 2, &out).unwrap();
    let img = load(&out);
    assert_eq!(img.dimensions(), (w, h));
    assert_eq!(pictures::heat_colour(1.0), [255, 0, 0]);
    let blend = |u: f32| -> Vec<u8> {
        let a = pictures::OVERLAY_ALPHA * u;
        [100.0, 120.0, 140.0]
            .iter()
            .zip(pictures::heat_colour(u))
            .map(|(&c, hc)| ((1.0 - a) * c + a * hc as f32).round() as u8)
            .collect()
    };
    let px = |x: u32, y: u32| img.get_pixel(x, y).0.to_vec();
    for (x, y) in [(14, 7), (27, 13), (20, 10)] {
        assert_eq!(px(x, y), blend(1.0), "attended pixel ({x}, {y})");
    }
    for (x, y) in [(14, 0), (27, 6)] {
        assert_eq!(px(x, y), blend(0.5), "half-attended pixel ({x}, {y})");
    }
    for (x, y) in [(0, 0), (13, 13), (13, 6), (0, 7)] {
        assert_eq!(px(x, y), vec![100, 120, 140], "unattended pixel ({x}, {y})");
    }
    let err = report::attention_overlay(&rgb, w, h, &[0.0; 3], 2, 2, &out).unwrap_err();
    assert!(err.to_string().contains("2 x 2"), "{err}");
}

fn line(dt: f32, n: usize, f: impl Fn(f32) -> (f32, f32)) -> Trajectory {
    Trajectory {
        dt,
        poses: (1..=n)
            .map(|i| {
                let (x, y) = f(i as f32 * dt);
                Pose2 { x, y, heading: 0.0 }
            })
            .collect(),
    }
}

#[test]
fn topdown_draws_scene_and_trajectories_in_place() {
    let dir = scratch("topdown");
    let geom = SceneGeometry {
        dt: 0.5,
        agents: vec![AgentTrack {
            kind: AgentKind::Vehicle,
            length: 4.0,
            width: 2.0,
            poses: vec![Pose2 {
                x: 30.0,
                y: 6.0,
                heading: 0.0,
            }],
        }],
        drivable_area: vec![vec![
            Vec2::new(-20.0, -8.0),
            Vec2::new(100.0, -8.0),
            Vec2::new(100.0, 8.0),
            Vec2::new(-20.0, 8.0),
        ]],
        route: vec![Vec2::new(-10.0, 3.0), Vec2::new(90.0, 3.0)],
        traffic_lights: vec![],
        ego_size: [4.6, 2.0],
    };
    let expert = line(0.5, 8, |t| (10.0 * t, 0.0));
    let selected = line(0.5, 8, |t| (10.0 * t, -0.1 * 10.0 * t));
    let proposals: Vec<Trajectory> = (0..5)
        .map(|i| line(0.5, 8, move |t| (8.0 * t, -4.0 - i as f32)))
        .collect();
    let view = pictures::TopdownView::default();
    let out = dir.join("topdown.png");
    report::topdown(&geom, &proposals, Some(&selected), &expert, &view, &out).unwrap();
    let img = load(&out);
    assert_eq!(img.dimensions(), (view.width, view.height));
    let at = |x: f32, y: f32| {
        let (c, r) = view.to_px(Vec2::new(x, y));
        img.get_pixel(c as u32, r as u32).0
    };
    let rgb = |c: plotters::style::RGBColor| [c.0, c.1, c.2];
    assert_eq!(at(25.0, 0.0), rgb(pictures::EXPERT), "expert");
    assert_eq!(at(25.0, -2.5), rgb(pictures::SELECTED), "selected");
    assert_eq!(at(20.0, -6.0), rgb(pictures::PROPOSAL), "proposal");
    assert_eq!(
        at(30.0, 6.0),
        rgb(pictures::agent_colour(AgentKind::Vehicle)),
        "agent"
    );
    assert_eq!(at(-1.5, 0.0), rgb(pictures::EGO), "ego box");
    assert_eq!(at(50.0, 3.0), rgb(pictures::ROUTE), "route");
    assert_eq!(at(50.0, -7.0), rgb(pictures::DRIVABLE), "drivable area");
    assert_eq!(at(50.0, 15.0), rgb(pictures::BACKGROUND), "off road");
    // x forward is up the image, y left is left.
    let (c0, r0) = view.to_px(Vec2::ZERO);
    let (c1, r1) = view.to_px(Vec2::new(10.0, 5.0));
    assert!(r1 < r0 && c1 < c0);
}

/// A synthetic-world sample drawn with its raters as proposals: the expert's pixels carry
/// its colour and the picture has road, agents and the ego.
#[test]
fn topdown_of_a_world_sample() {
    use ntr::world::{generate_scene, WorldConfig};
    let cfg = WorldConfig {
        cameras: 1,
        width: 32,
        height: 16,
        samples_per_scene: 1,
        ..Default::default()
    };
    let s = generate_scene(3, &cfg).unwrap().remove(0);
    let geom = s.geometry.as_ref().expect("world samples have geometry");
    let raters: Vec<Trajectory> = s.raters.iter().map(|r| r.trajectory.clone()).collect();
    let view = pictures::TopdownView::default();
    let out = scratch("world").join("world.png");
    report::topdown(geom, &raters, None, &s.expert, &view, &out).unwrap();
    let img = load(&out);
    let last = s.expert.poses.last().unwrap();
    let (c, r) = view.to_px(Vec2::new(last.x, last.y));
    let rgb = |c: plotters::style::RGBColor| [c.0, c.1, c.2];
    assert_eq!(img.get_pixel(c as u32, r as u32).0, rgb(pictures::EXPERT));
    assert!(count(&img, pictures::DRIVABLE) > 10_000);
    assert!(count(&img, pictures::EGO) > 100);
}

/// Scored proposals take the heat ramp of their min-max normalised score (blue lowest, red
/// highest); a score count that does not match the proposals is an error naming the picture.
#[test]
fn topdown_scored_colours_proposals_by_score() {
    let dir = scratch("scored");
    let geom = SceneGeometry {
        dt: 0.5,
        agents: vec![],
        drivable_area: vec![],
        route: vec![],
        traffic_lights: vec![],
        ego_size: [4.6, 2.0],
    };
    let expert = line(0.5, 8, |t| (10.0 * t, 0.0));
    let proposals: Vec<Trajectory> = (0..5)
        .map(|i| line(0.5, 8, move |t| (8.0 * t, -4.0 - i as f32)))
        .collect();
    let scores = [-3.0, -1.0, 1.0, 3.0, 5.0];
    let view = pictures::TopdownView::default();
    let out = dir.join("scored.png");
    report::topdown_scored(&geom, &proposals, &scores, None, &expert, &view, &out).unwrap();
    let img = load(&out);
    let at = |x: f32, y: f32| {
        let (c, r) = view.to_px(Vec2::new(x, y));
        img.get_pixel(c as u32, r as u32).0
    };
    assert_eq!(at(20.0, -4.0), pictures::heat_colour(0.0), "lowest score");
    assert_eq!(at(20.0, -6.0), pictures::heat_colour(0.5), "middle score");
    assert_eq!(at(20.0, -8.0), pictures::heat_colour(1.0), "highest score");
    let err = report::topdown_scored(&geom, &proposals, &scores[..2], None, &expert, &view, &out)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("scored.png") && err.contains("2 scores for 5"),
        "{err}"
    );
}
