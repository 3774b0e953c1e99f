//! `ntr eval` end to end on a tiny untrained checkpoint and one synthetic scene: the expert
//! row scores ADE 0 and RFS 10, the best-proposal rows bound the selected one, the scorer's
//! AUC and the selection histogram cover every proposal and sample, every row is in the
//! table and the JSON, and bad inputs
//! (not a training checkpoint, a config that does not fit the data, an empty split) are
//! errors that name what is wrong.
mod common;
use ntr::data::Sample;
use ntr::eval::{evaluate, render, EvalReport};
use ntr::model::{Arm, Config, Model, ModelConfig};
use ntr::train::{optimizer::Optimizer, state};
use ntr::world::{self, gen, WorldConfig};
use std::path::{Path, PathBuf};

/// 2 cameras, 6 poses at 0.5 s (3 s: RFS at its first horizon only).
fn tiny() -> ModelConfig {
    common::tiny_model(&["front", "left"], 6)
}

fn scene() -> Vec<Sample> {
    let wc = WorldConfig {
        cameras: 2,
        width: 64,
        height: 32,
        horizon: 6,
        dt: 0.5,
        samples_per_scene: 3,
        ..WorldConfig::default()
    };
    world::generate_scene(5, &wc).unwrap()
}

/// A data root with one scene in `test/` and an empty `val/`, and a checkpoint of `model`.
fn fixture(name: &str, model_cfg: ModelConfig) -> (PathBuf, PathBuf) {
    let dir = std::env::temp_dir().join(format!("ntr_eval_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    for split in ["test", "val"] {
        std::fs::create_dir_all(dir.join("data").join(split)).unwrap();
    }
    gen::write_scene(&dir.join("data/test/scene-0.mcap"), &scene()).unwrap();
    let mut cfg = Config::load("small").unwrap();
    cfg.model = model_cfg;
    cfg.validate().unwrap();
    let model = Model::new(&cfg.model, Arm::EmaSemantic, 3).unwrap();
    let opt = Optimizer::new(&cfg.train, &model.trainable()).unwrap();
    let ck = state::save(&dir.join("run"), 0, &cfg, &model, &opt, 1, &[]).unwrap();
    (dir, ck)
}

fn data(dir: &Path) -> PathBuf {
    dir.join("data")
}

#[test]
fn eval_scores_model_baseline_and_expert() {
    ntr::device::gpu();
    let (dir, ck) = fixture("ok", tiny());
    let r: EvalReport = evaluate(&ck, Some(&data(&dir)), "test", true, 2, None).unwrap();
    assert_eq!(r.samples, 3);
    let names: Vec<&str> = r.rows.iter().map(|r| r.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "model",
            "model+qp",
            "min-ADE proposal",
            "max-PDMS proposal",
            "constant-velocity",
            "expert"
        ]
    );
    let e = r.row("expert").unwrap();
    assert_eq!(
        e.ade.iter().map(|a| a.0).collect::<Vec<_>>(),
        [1.0, 2.0, 3.0]
    );
    assert!(e.ade.iter().all(|a| a.1 == 0.0) && e.fde == 0.0, "{e:?}");
    assert_eq!(e.rfs_samples, 3);
    assert!((e.rfs - 10.0).abs() < 1e-4, "expert RFS {}", e.rfs);
    assert_eq!(e.pdm_samples, 3);
    assert!(r.rfs_truncated() && r.rfs_horizons == [3.0]);
    let m = r.row("model").unwrap();
    assert!(m.fde > 0.0 && m.rfs >= 0.0 && m.rfs <= 10.0, "{m:?}");
    // the best proposals bound what a perfect selection would reach
    let (best, top) = (
        r.row("min-ADE proposal").unwrap(),
        r.row("max-PDMS proposal").unwrap(),
    );
    assert!(best.ade_all <= m.ade_all + 1e-9, "{best:?} vs {m:?}");
    assert!(top.pdm.pdms >= m.pdm.pdms - 1e-9, "{top:?} vs {m:?}");
    assert!(
        (r.row("expert").unwrap().pdm.ep - 1.0).abs() < 1e-9,
        "EP of the reference"
    );
    assert_eq!(r.selection.counts.iter().sum::<usize>(), 3);
    assert_eq!(r.selection.counts.len(), 4, "one count per proposal");
    // what selecting by true PDMS can reach, over every scored sample
    let reach = &r.selection.reach;
    assert_eq!(reach.samples, 3);
    assert!(
        (1.0..=4.0).contains(&reach.max_pdms_ties),
        "ties among 4 proposals: {reach:?}"
    );
    assert!((0.0..=1.0).contains(&reach.near_share), "{reach:?}");
    assert!((0.0..=1.0).contains(&reach.zero_share), "{reach:?}");
    // the max-PDMS row takes the nearest of the ties, so it is no further than their mean
    let top_ade = r.row("max-PDMS proposal").unwrap().ade_all;
    assert!(top_ade <= reach.tie_ade + 1e-6, "{top_ade} vs {reach:?}");
    assert!(reach.near_max_pdms <= reach.max_pdms + 1e-9, "{reach:?}");
    if reach.near_share == 0.0 {
        assert_eq!((reach.max_pdms, reach.near_max_pdms), (0.0, 0.0));
    }
    assert_eq!(
        r.scorer.proposals,
        3 * 4,
        "every proposal of every sample scored"
    );
    assert_eq!(r.scorer.auc.len(), 6);
    let c = r.refine.as_ref().unwrap();
    assert_eq!(c.refined + c.infeasible + c.failed, 3);
    assert!(r.samples_per_s > 0.0);

    let table = render(&r);
    for row in &names {
        assert!(table.contains(row), "{row} missing:\n{table}");
    }
    assert!(table.contains("RFS truncated"), "{table}");
    let json: serde_json::Value = serde_json::to_value(&r).unwrap();
    assert!(
        table.contains("scorer AUC")
            && table.contains("selected:")
            && table.contains("reach of PDMS selection"),
        "{table}"
    );
    assert_eq!(json["rows"].as_array().unwrap().len(), 6);
    assert_eq!(json["rows"][5]["fde"].as_f64(), Some(0.0));

    // The command writes the same report as JSON.
    let out = dir.join("report.json");
    let (ck_arg, data_arg, out_arg) = (
        ck.display().to_string(),
        data(&dir).display().to_string(),
        out.display().to_string(),
    );
    common::ntr_binary(&[
        "eval",
        "--checkpoint",
        &ck_arg,
        "--data",
        &data_arg,
        "--split",
        "test",
        "--batch",
        "2",
        "--out",
        &out_arg,
    ]);
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(file["samples"].as_u64(), Some(3));
    assert_eq!(file["rows"][4]["name"].as_str(), Some("expert"));
    assert_eq!(file["rows"][4]["rfs"].as_f64(), Some(10.0));

    // Same checkpoint and data: the same numbers (samples/s aside).
    let again = evaluate(&ck, Some(&data(&dir)), "test", true, 3, None).unwrap();
    assert_eq!(again.rows, r.rows);

    let err = evaluate(&ck, Some(&data(&dir)), "val", false, 2, None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("val") && err.contains("no .mcap files"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// One check for every command that feeds samples to a model (train, eval, diagnose, plan):
/// a data error that names the sample and the config keys that differ.
#[test]
fn samples_that_do_not_fit_the_config_name_the_keys() {
    let s = &scene()[0];
    let fits = tiny();
    fits.check_fits(s, "here").unwrap();
    let other_cameras = ModelConfig {
        cameras: vec!["front".into(), "back".into()],
        ..tiny()
    };
    let e = other_cameras.check_fits(s, "here").unwrap_err().to_string();
    assert!(
        e.starts_with("data: here: sample synth-") && e.contains("model.cameras"),
        "{e}"
    );
    let other_horizon = ModelConfig { poses: 8, ..tiny() };
    let e = other_horizon.check_fits(s, "here").unwrap_err().to_string();
    assert!(e.contains("6 poses") && e.contains("model.poses 8"), "{e}");
}

#[test]
fn eval_errors_name_what_is_wrong() {
    ntr::device::gpu();
    // A checkpoint whose config has other cameras and horizon than the data.
    let (dir, ck) = fixture("misfit", ModelConfig { poses: 8, ..tiny() });
    let err = evaluate(&ck, Some(&data(&dir)), "test", false, 2, None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("scene-0.mcap") && err.contains("shorter than the requested 8 poses"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
    // Cameras the data does not have.
    let cameras = vec!["front".into(), "back".into()];
    let (dir, ck) = fixture("cams", ModelConfig { cameras, ..tiny() });
    let err = evaluate(&ck, Some(&data(&dir)), "test", false, 2, None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("/cam/back/image") && err.contains("missing"),
        "{err}"
    );

    // A safetensors file that is not a training checkpoint.
    let bad = dir.join("plain.safetensors");
    let t = ntr::Tensor::from_slice(&[1.0, 2.0], &[2]).unwrap();
    ntr::checkpoint::save(&bad, &[("w", &t)], &Default::default()).unwrap();
    let err = evaluate(&bad, Some(&data(&dir)), "test", false, 2, None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("plain.safetensors") && err.contains("not an ntr training"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A model with the imitation head: each half of the selection rule gets its row, and the
/// sweep over w_im holds the configured weight's selection (the model row) among its points.
#[test]
fn eval_measures_each_half_of_an_imitation_rule() {
    ntr::device::gpu();
    let cfg = ModelConfig {
        imitation_weight: 1.0,
        ..tiny()
    };
    let (dir, ck) = fixture("imitation", cfg);
    let r: EvalReport = evaluate(&ck, Some(&data(&dir)), "test", false, 2, None).unwrap();
    let names: Vec<&str> = r.rows.iter().map(|r| r.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "model",
            "min-ADE proposal",
            "max-PDMS proposal",
            "sub-scores only",
            "imitation only",
            "constant-velocity",
            "expert"
        ]
    );
    let sweep = &r.selection.imitation_sweep;
    let weights: Vec<f32> = sweep.iter().map(|p| p.weight).collect();
    assert_eq!(weights, ntr::eval::IMITATION_SWEEP);
    let m = r.row("model").unwrap();
    let at = |w: f32| sweep.iter().find(|p| p.weight == w).unwrap();
    assert!((at(1.0).ade - m.ade_all).abs() < 1e-6, "{sweep:?} vs {m:?}");
    assert!(
        (at(1.0).pdms - m.pdm.pdms).abs() < 1e-6,
        "{sweep:?} vs {m:?}"
    );
    let sub = r.row("sub-scores only").unwrap();
    assert!(
        (at(0.0).ade - sub.ade_all).abs() < 1e-6,
        "{sweep:?} vs {sub:?}"
    );
    let best = r.row("min-ADE proposal").unwrap().ade_all;
    assert!(r.row("imitation only").unwrap().ade_all >= best - 1e-9);
    assert!(render(&r).contains("selection by imitation weight"));
    let _ = std::fs::remove_dir_all(&dir);
}
