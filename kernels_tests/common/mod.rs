//! Shared test helpers: deterministic random inputs, f64 comparisons with stated tolerances,
//! and central finite differences of plain-Rust f64 references.
#![allow(dead_code)]
use ntr::Tensor;

/// The crate's SplitMix64 (`ntr::rng`) with f64 helpers for test inputs.
pub struct Rng(ntr::rng::Rng);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(ntr::rng::Rng::new(seed))
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }
    /// Uniform in [-1, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
    /// `n` values uniform in [-scale, scale), rounded to f32 so GPU and reference agree on inputs.
    pub fn vec(&mut self, n: usize, scale: f64) -> Vec<f64> {
        (0..n)
            .map(|_| (self.uniform() * scale) as f32 as f64)
            .collect()
    }
}

pub fn to_f32(x: &[f64]) -> Vec<f32> {
    x.iter().map(|&v| v as f32).collect()
}

pub fn upload(x: &[f64], shape: &[usize]) -> Tensor {
    Tensor::from_slice(&to_f32(x), shape).expect("upload")
}

pub fn download(t: &Tensor) -> Vec<f64> {
    t.to_vec().into_iter().map(|v| v as f64).collect()
}

/// Assert |got - want| <= atol + rtol * |want| element-wise; the message names the worst element.
#[track_caller]
pub fn assert_close(what: &str, got: &[f64], want: &[f64], atol: f64, rtol: f64) {
    assert_eq!(
        got.len(),
        want.len(),
        "{what}: length {} vs {}",
        got.len(),
        want.len()
    );
    let mut worst = (0usize, 0.0f64);
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let excess = (g - w).abs() - (atol + rtol * w.abs());
        if !(g.is_finite()) || excess > worst.1 {
            worst = (i, if g.is_finite() { excess } else { f64::INFINITY });
        }
    }
    assert!(
        worst.1 <= 0.0,
        "{what}: element {} is {} but should be {} (atol {atol}, rtol {rtol})",
        worst.0,
        got[worst.0],
        want[worst.0]
    );
}

/// Central finite differences of a scalar function at `x` (step `eps`), at every coordinate
/// or, when `coords` is given, at those coordinates only (others are 0).
pub fn finite_diff(
    f: &dyn Fn(&[f64]) -> f64,
    x: &[f64],
    eps: f64,
    coords: Option<&[usize]>,
) -> Vec<f64> {
    let mut g = vec![0.0; x.len()];
    let mut xp = x.to_vec();
    let all: Vec<usize> = (0..x.len()).collect();
    for &i in coords.unwrap_or(&all) {
        let v = xp[i];
        xp[i] = v + eps;
        let fp = f(&xp);
        xp[i] = v - eps;
        let fm = f(&xp);
        xp[i] = v;
        g[i] = (fp - fm) / (2.0 * eps);
    }
    g
}

/// Up to `k` distinct coordinates of `0..n` (all when n <= k).
pub fn sample_coords(rng: &mut Rng, n: usize, k: usize) -> Vec<usize> {
    if n <= k {
        return (0..n).collect();
    }
    let mut v: Vec<usize> = (0..k).map(|_| rng.below(n)).collect();
    v.sort();
    v.dedup();
    v
}

pub fn pick(v: &[f64], coords: &[usize]) -> Vec<f64> {
    coords.iter().map(|&i| v[i]).collect()
}

pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

// ---- autodiff checks shared by the composed tests ----
use ntr::autodiff::{Graph, Param, Var};

pub fn param(rng: &mut Rng, name: &str, shape: &[usize], scale: f64, trainable: bool) -> Param {
    let n: usize = shape.iter().product();
    Param::new(name, upload(&rng.vec(n, scale), shape), trainable)
}

/// Sum of sigmoid(y) * target: a smooth scalar whose gradients are O(0.1), well above the
/// absolute tolerance (a mean would shrink them towards it and hide missing terms).
pub fn loss_of(g: &Graph, y: &Var, target: &Tensor) -> Var {
    let s = g.sigmoid(y).unwrap();
    let n = s.value.numel();
    // sum(s * t) / n as a matmul of [1, n] x [n, 1]
    let s_row = g.reshape(&s, &[1, n]).unwrap();
    let t = g.input(&target.reshape(&[n, 1]).unwrap());
    let l = g.matmul(&s_row, &t, false, false).unwrap();
    g.reshape(&l, &[1]).unwrap()
}

/// Check d loss / d p for every trainable param by central differences of `forward`.
pub fn check_params(params: &[&Param], forward: &dyn Fn() -> (Graph, Var)) {
    let (g, loss) = forward();
    let grads = g.backward(&loss).unwrap();
    let mut rng = Rng::new(99);
    for p in params {
        let got = grads.param(p).map(download);
        if !p.trainable {
            assert!(got.is_none(), "{}: frozen parameter got a gradient", p.name);
            continue;
        }
        let got = got.unwrap_or_else(|| panic!("{}: no gradient", p.name));
        let base = download(&p.value);
        let coords = sample_coords(&mut rng, base.len(), 12);
        let mut fd = Vec::new();
        for &i in &coords {
            let mut v = base.clone();
            let eps = 1e-2;
            v[i] = base[i] + eps;
            p.value.write(&to_f32(&v)).unwrap();
            let lp = forward().1.value.item() as f64;
            v[i] = base[i] - eps;
            p.value.write(&to_f32(&v)).unwrap();
            let lm = forward().1.value.item() as f64;
            fd.push((lp - lm) / (2.0 * eps));
        }
        p.value.write(&to_f32(&base)).unwrap();
        assert_close(
            &format!("d loss / d {}", p.name),
            &pick(&got, &coords),
            &fd,
            1e-3,
            1e-2,
        );
    }
}

// ---- other tools reading our files ----

/// Run `kernels_tests/data/<script>` with python3 on `args` and return its stdout, when
/// python3 can `import <modules>`. Without them the test skips (`None`), unless the
/// environment variable `require` is 1 (CI installs the packages and sets it): then it fails.
pub fn run_python(
    modules: &str,
    require: &str,
    script: &str,
    args: &[&std::path::Path],
) -> Option<String> {
    let required = std::env::var(require).is_ok_and(|v| v == "1");
    let probe = std::process::Command::new("python3")
        .args(["-c", &format!("import {modules}")])
        .output();
    if !probe.as_ref().is_ok_and(|o| o.status.success()) {
        assert!(!required, "{require}=1 but python3 cannot import {modules}");
        eprintln!("skipped: python3 cannot import {modules}");
        return None;
    }
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("kernels_tests/data")
        .join(script);
    let out = std::process::Command::new("python3")
        .arg(&path)
        .args(args)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{script} failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    Some(stdout)
}

/// A model config small enough that a whole forward and backward take milliseconds on
/// lavapipe: `cameras` at 32x16 in 8-pixel patches (a 2x4 grid), D 16 in 2 blocks, a 2-head
/// planner of width 16 with 4 proposals of `poses` poses, and LayerScale 0.5 so the backbone
/// carries signal.
pub fn tiny_model(cameras: &[&str], poses: usize) -> ntr::model::ModelConfig {
    ntr::model::ModelConfig {
        cameras: cameras.iter().map(|c| c.to_string()).collect(),
        image_width: 32,
        image_height: 16,
        patch: 8,
        dim: 16,
        depth: 2,
        heads: 2,
        mlp_hidden: 32,
        registers: 4,
        scene_tokens: 4,
        lora_rank: 2,
        layerscale_init: 0.5,
        planner_dim: 16,
        planner_heads: 2,
        planner_mlp: 24,
        head_hidden: 16,
        proposals: 4,
        poses,
        pose_dt: 0.5,
        dec_layers: 2,
        scorer_layers: 1,
        rec_layers: 2,
        rec_heads: 2,
        rec_mlp: 24,
        ..ntr::model::ModelConfig::default()
    }
}

/// `n` poses at 0.5 s from position function `f(t) -> (x, y)`, headings from the motion
/// (a forward difference over 0.05 s; 0 where the car stands).
pub fn drawn_trajectory(n: usize, f: impl Fn(f32) -> (f32, f32)) -> ntr::data::Trajectory {
    let poses = (1..=n)
        .map(|i| {
            let t = i as f32 * 0.5;
            let (x, y) = f(t);
            let (x2, y2) = f(t + 0.05);
            let heading = if (x2 - x).hypot(y2 - y) > 1e-4 {
                (y2 - y).atan2(x2 - x)
            } else {
                0.0
            };
            ntr::data::Pose2 { x, y, heading }
        })
        .collect();
    ntr::data::Trajectory { dt: 0.5, poses }
}

/// Run `ntr ARGS` and return its stdout; a failure shows the command and its stderr.
pub fn ntr_binary(args: &[&str]) -> String {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_ntr"))
        .args(args)
        .env("NTR_QUIET", "1")
        .output()
        .expect("spawn ntr");
    assert!(
        out.status.success(),
        "ntr {args:?} exited {:?}\nstdout:\n{}\nstderr:\n{}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A tiny two-view model on the NTR arm (teacher, semantic masks, EMA) at batch 2.
pub fn ntr_training_config() -> ntr::model::Config {
    use ntr::model::{Arm, Config, TrainConfig};
    Config {
        model: tiny_model(&["front", "back"], 3),
        train: TrainConfig {
            arm: Arm::EmaSemantic,
            batch_size: 2,
            ..TrainConfig::default()
        },
    }
}
