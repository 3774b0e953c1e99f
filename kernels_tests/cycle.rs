//! The main job's whole cycle through the `ntr` binary, at tiny sizes on the software
//! adapter: gen-data -> pretrain -> train (with the pretrained backbone) -> eval -> diagnose
//! -> plan. Each step reads what the one before wrote; the planned log opens with the mcap
//! crate and holds the plan topics beside every input topic.
mod common;
use ntr::model::{Config, TrainConfig};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const POSES: usize = 6;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Per topic: the message count of an MCAP file.
fn topic_counts(path: &Path) -> BTreeMap<String, usize> {
    let bytes = std::fs::read(path).unwrap();
    let mut counts = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        *counts.entry(m.unwrap().channel.topic.clone()).or_insert(0) += 1;
    }
    counts
}

fn write_config(path: &Path, backbone: Option<&Path>) {
    let mut model = common::tiny_model(&["front", "left"], POSES);
    model.backbone = backbone.map(|p| s(p).to_string());
    let cfg = Config {
        model,
        train: TrainConfig {
            batch_size: 2,
            steps: 2,
            seed: 7,
            ..TrainConfig::default()
        },
    };
    std::fs::write(path, toml::to_string(&cfg).unwrap()).unwrap();
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn png_size(path: &Path) -> (u32, u32) {
    let img = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    (img.width(), img.height())
}

#[test]
fn pretrain_train_eval_diagnose_plan() {
    let dir: PathBuf = std::env::temp_dir().join(format!("ntr-cycle-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let data = dir.join("data");
    let horizon = POSES.to_string();
    common::ntr_binary(&[
        "gen-data",
        "--out",
        s(&data),
        "--scenes",
        "10",
        "--seed",
        "3",
        "--cameras",
        "2",
        "--width",
        "32",
        "--height",
        "16",
        "--horizon",
        &horizon,
        "--samples-per-scene",
        "2",
    ]);

    let pre_cfg = dir.join("pre.toml");
    write_config(&pre_cfg, None);
    let backbone = dir.join("backbone.safetensors");
    common::ntr_binary(&[
        "pretrain",
        "--config",
        s(&pre_cfg),
        "--data",
        s(&data),
        "--out",
        s(&backbone),
        "--steps",
        "2",
    ]);
    assert!(backbone.is_file());

    let cfg = dir.join("ntr.toml");
    write_config(&cfg, Some(&backbone));
    let run = dir.join("run");
    common::ntr_binary(&[
        "train",
        "--config",
        s(&cfg),
        "--data",
        s(&data),
        "--out",
        s(&run),
        "--steps",
        "2",
    ]);
    let ck = run.join("checkpoints/step-0000002.safetensors");
    assert!(ck.is_file(), "no final checkpoint in {}", run.display());

    let eval_json = dir.join("eval.json");
    let table = common::ntr_binary(&[
        "eval",
        "--checkpoint",
        s(&ck),
        "--data",
        s(&data),
        "--out",
        s(&eval_json),
    ]);
    assert!(
        table.contains("constant-velocity") && table.contains("expert"),
        "{table}"
    );
    let report = json(&eval_json);
    let rows = report["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 5, "{report}");
    assert!(
        table.contains("min-ADE proposal") && table.contains("scorer AUC"),
        "{table}"
    );
    assert!(report["samples"].as_u64().unwrap() > 0);
    for row in rows {
        let pdms = row["pdm"]["pdms"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&pdms), "{row}");
    }

    let diag = dir.join("diagnose");
    common::ntr_binary(&[
        "diagnose",
        "--checkpoint",
        s(&ck),
        "--data",
        s(&data),
        "--out",
        s(&diag),
        "--samples",
        "1",
    ]);
    let d = json(&diag.join("diagnose.json"));
    let rank = d["tokens"]["mean"]["effective_rank"].as_f64().unwrap();
    assert!((1.0..=4.0 + 1e-9).contains(&rank), "{d}");
    let pngs: Vec<PathBuf> = std::fs::read_dir(&diag)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "png"))
        .collect();
    assert!(pngs.len() >= 2, "pictures: {pngs:?}");
    for p in &pngs {
        let (w, h) = png_size(p);
        assert!(w > 0 && h > 0);
    }

    let log = std::fs::read_dir(data.join("test"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "mcap"))
        .expect("a test log");
    let planned = dir.join("planned.mcap");
    common::ntr_binary(&[
        "plan",
        "--checkpoint",
        s(&ck),
        "--mcap",
        s(&log),
        "--out",
        s(&planned),
    ]);
    let before = topic_counts(&log);
    let after = topic_counts(&planned);
    for (topic, n) in &before {
        assert_eq!(after.get(topic), Some(n), "input topic {topic}");
    }
    let samples = before["/ego/state"];
    for topic in [
        "/ntr/plan/selected",
        "/ntr/plan/proposals",
        "/ntr/plan/scores",
    ] {
        assert_eq!(after.get(topic), Some(&samples), "{topic} in {after:?}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
