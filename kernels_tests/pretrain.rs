//! `ntr pretrain` on a tiny config and a tiny generated dataset: the per-patch loss falls,
//! the written file holds exactly the backbone tensors (timm names), `ntr train`'s loading
//! path puts them into a `Model` unchanged, and a model of another width refuses the file.
mod common;
use ntr::checkpoint::Checkpoint;
use ntr::model::pretrained::is_backbone;
use ntr::model::{Arm, Config, Model, ModelConfig, TrainConfig};
use ntr::nn::Module;
use ntr::train::pretrain::{log_path, pretrain};
use ntr::world::gen;
use ntr::world::WorldConfig;
use std::path::PathBuf;

fn tiny() -> ModelConfig {
    common::tiny_model(&["front", "left"], 3)
}

/// 5 scenes x 2 samples of 2 cameras at 32x16 (6 train, 2 val, 2 test samples).
fn dataset(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("ntr-pretrain-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let world = WorldConfig {
        cameras: 2,
        width: 32,
        height: 16,
        horizon: 3,
        samples_per_scene: 2,
        ..WorldConfig::default()
    };
    gen::generate_dataset(&dir, 5, 11, &world, 1, false, &gen::write_scene).unwrap();
    dir
}

fn config() -> Config {
    Config {
        model: tiny(),
        train: TrainConfig {
            batch_size: 2,
            lr: 3e-3,
            seed: 5,
            ..TrainConfig::default()
        },
    }
}

fn logged_losses(path: &std::path::Path) -> Vec<f32> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "train")
        .map(|v| v["loss"].as_f64().unwrap() as f32)
        .collect()
}

#[test]
fn pretraining_lowers_the_loss_and_loads_through_the_backbone_path() {
    ntr::device::gpu();
    let data = dataset("load");
    let out = data.join("backbone.safetensors");
    let cfg = config();
    let s = pretrain(&cfg, &out, 24, Some(&data), false, None).unwrap();
    assert_eq!(s.steps, 24);
    let losses = logged_losses(&log_path(&out));
    assert_eq!(losses.len(), 24);
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    let (early, late) = (mean(&losses[..4]), mean(&losses[20..]));
    assert!(
        late < 0.9 * early,
        "loss should fall: first steps {early}, last steps {late} ({losses:?})"
    );
    let (val, base) = (s.val_loss.unwrap(), s.baseline_val_loss.unwrap());
    assert!(val.is_finite() && base.is_finite() && base > 0.0, "{s:?}");

    // the file: exactly the backbone tensors with timm names, the training grid in metadata
    let ck = Checkpoint::load(&out).unwrap();
    let mut names: Vec<&str> = ck.names();
    names.sort();
    assert!(names.iter().all(|n| is_backbone(n)), "{names:?}");
    assert_eq!(names.len(), s.tensors);
    assert_eq!(s.tensors, 5 + 2 * 14 + 2, "{names:?}");
    assert_eq!(
        ck.metadata.get("pos_embed_grid").map(String::as_str),
        Some("2x4")
    );

    // ntr train's path: model.backbone = the file
    let mut mc = tiny();
    mc.backbone = Some(out.display().to_string());
    let model = Model::new(&mc, Arm::EmaSemantic, 99).unwrap();
    let loaded = ntr::train::backbone::load_configured(&mc, &model).unwrap();
    assert_eq!(loaded, s.tensors);
    for p in model
        .encoder
        .params()
        .iter()
        .filter(|p| is_backbone(&p.name))
    {
        assert_eq!(
            p.value.to_vec(),
            ck.f32_data(&p.name).unwrap(),
            "{}",
            p.name
        );
    }
    // the teacher was re-copied from the loaded encoder
    for (t, o) in model.teacher_pairs() {
        assert_eq!(t.value.to_vec(), o.value.to_vec(), "teacher {}", t.name);
    }

    // a model of another width refuses the file, naming a tensor and both shapes
    let mut wide = tiny();
    wide.dim = 24;
    wide.backbone = mc.backbone.clone();
    let other = Model::new(&wide, Arm::None, 1).unwrap();
    let msg = ntr::train::backbone::load_configured(&wide, &other)
        .expect_err("another width must not load")
        .to_string();
    assert!(
        msg.contains("pos_embed") && msg.contains("24") && msg.contains("16"),
        "{msg}"
    );
    let _ = std::fs::remove_dir_all(&data);
}

#[test]
fn zero_steps_is_an_error() {
    ntr::device::gpu();
    let cfg = config();
    let out = std::env::temp_dir().join("ntr-pretrain-zero.safetensors");
    let msg = pretrain(&cfg, &out, 0, None, false, None)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("--steps"), "{msg}");
}

/// Ctrl-C in `ntr pretrain` finishes the step under way, writes the backbone of the steps
/// done (it used to write nothing) and exits 0.
#[test]
fn ctrl_c_writes_the_backbone_of_the_steps_done() {
    let data = dataset("ctrlc");
    let config = data.join("tiny.toml");
    std::fs::write(&config, config_toml()).unwrap();
    let out = data.join("backbone.safetensors");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_ntr"))
        .args(["pretrain", "--steps", "100000", "--config"])
        .arg(&config)
        .arg("--data")
        .arg(&data)
        .arg("--out")
        .arg(&out)
        .env("NTR_QUIET", "1")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let log = log_path(&out);
    let started = std::time::Instant::now();
    while std::fs::read_to_string(&log).map_or(0, |t| t.lines().count()) < 2 {
        assert!(
            started.elapsed().as_secs() < 300,
            "no pretraining step logged in 300 s"
        );
        assert!(child.try_wait().unwrap().is_none(), "pretrain exited early");
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let sent = std::process::Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(sent.success());
    let done = child.wait_with_output().unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&done.stdout),
        String::from_utf8_lossy(&done.stderr),
    );
    assert!(done.status.success(), "{stdout}{stderr}");
    let steps = logged_losses(&log).len();
    assert!(steps >= 2, "{steps} steps logged");
    assert!(
        stdout.contains(&format!("interrupted after {steps} of 100000 steps")),
        "{stdout}"
    );
    let ck = Checkpoint::load(&out).unwrap();
    assert_eq!(ck.names().len(), 5 + 2 * 14 + 2);
    assert!(ck.names().iter().all(|n| is_backbone(n)));
    let _ = std::fs::remove_dir_all(&data);
}

/// `config()` as a TOML file for the command line (its data is given with `--data`).
fn config_toml() -> String {
    config().to_toml()
}
