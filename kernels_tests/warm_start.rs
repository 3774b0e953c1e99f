//! The warm start (device/pipelines.rs): a process compiles the pipelines its kind used last
//! time on background threads, and records the ones it uses for the next. Its own process,
//! so that the pipeline cache's directory (and with it the list) can be a fresh one.
mod common;
use ntr::device::gpu;
use ntr::kernels::variants::warm_start;
use std::time::{Duration, Instant};

fn every_variant() -> Vec<String> {
    let all = ntr::kernels::variants::every_variant(gpu().tuning);
    all.iter().map(|v| v.name()).collect()
}

/// A list of the elementwise forwards (and two lines no version of ntr compiles) is compiled
/// ahead: the ops then compile nothing. After a readback the list holds what this process
/// used, in order, and every pipeline a training step used is one the variant list names
/// (else the warm start would skip it).
#[test]
fn warm_start_compiles_the_listed_pipelines_and_records_the_used_ones() {
    let dir = std::env::temp_dir().join(format!("ntr-warm-start-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::env::set_var("NTR_PIPELINE_CACHE_DIR", &dir);
    std::env::remove_var("NTR_WARM_START");
    let g = gpu();
    let Some((cache, _)) = g.pipeline_cache_file() else {
        eprintln!(
            "skipped: the adapter has no pipeline cache ({})",
            g.describe()
        );
        return;
    };
    assert!(
        cache.starts_with(&dir),
        "{} is not in {}",
        cache.display(),
        dir.display()
    );
    let list = std::path::PathBuf::from(format!("{}.test.pipelines", cache.display()));
    let forwards: Vec<String> = every_variant()
        .into_iter()
        .filter(|n| {
            ["gelu_forward ", "relu_forward ", "sigmoid_forward "]
                .iter()
                .any(|e| n.starts_with(&format!("elementwise.{e}")))
        })
        .collect();
    assert!(forwards.len() >= 3, "{forwards:?}");
    let mut text = String::from("nonsense.entry X=1;\nmatmul.matmul_vec4 TM=7;\n");
    text += &forwards
        .iter()
        .map(|n| format!("{n}\n"))
        .collect::<String>();
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(&list, text).unwrap();

    warm_start(g, "test");
    let t = Instant::now();
    while g.warm_start_stats().0 < forwards.len() as u64 {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "warm start: {:?}",
            g.warm_start_stats()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let (compiled, _) = g.compile_stats();
    let x = ntr::Tensor::from_slice(&[-1.0, 0.0, 1.0], &[3]).unwrap();
    let ys: Vec<Vec<f32>> = [
        ntr::kernels::elementwise::gelu(&x).unwrap(),
        ntr::kernels::elementwise::relu(&x).unwrap(),
        ntr::kernels::elementwise::sigmoid(&x).unwrap(),
    ]
    .iter()
    .map(|y| y.to_vec())
    .collect();
    assert_eq!(
        g.compile_stats().0,
        compiled,
        "the ops compiled pipelines of their own: {:?}",
        g.used_pipelines()
    );
    assert_eq!(ys[1], vec![0.0, 0.0, 1.0]);
    assert!((ys[0][2] - 0.841_344_7).abs() < 1e-5 && (ys[2][2] - 0.731_058_6).abs() < 1e-6);

    // the readbacks above wrote this process's list over the old one
    let used = g.used_pipelines();
    let written: Vec<String> = std::fs::read_to_string(&list)
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect();
    assert_eq!(written, used);
    assert!(!written.iter().any(|n| n.starts_with("nonsense")));

    let cfg = common::ntr_training_config();
    let model = ntr::model::Model::new(&cfg.model, cfg.train.arm, 0).unwrap();
    let mut opt = ntr::train::optimizer::Optimizer::new(&cfg.train, &model.trainable()).unwrap();
    let hb = ntr::model::data::synthetic_batch(&cfg.model, 2, 1);
    let out = ntr::train::run::train_step(&cfg, &model, &mut opt, &hb, 0, 1e-3).unwrap();
    let _ = out.grad_norm.item();
    let known: std::collections::HashSet<String> = every_variant().into_iter().collect();
    let used = g.used_pipelines();
    let missing: Vec<&String> = used.iter().filter(|n| !known.contains(*n)).collect();
    assert!(
        missing.is_empty(),
        "dispatched but not in kernels::variants: {missing:?}"
    );
    assert!(
        used.len() > 20,
        "a training step used {} pipelines",
        used.len()
    );
    g.stop_warm_start();
    let _ = std::fs::remove_dir_all(&dir);
}
