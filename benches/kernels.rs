//! Kernel throughput: `cargo bench --bench kernels [-- FILTER]`.
//! Prints GFLOP/s (or GB/s) per case with the adapter, timing with GPU timestamp queries
//! where the adapter has them, and appends one JSON line per case to
//! target/bench/kernels.jsonl so figures can be compared across commits.
use ntr::device::{gpu, GpuTimer};
use ntr::kernels::{layernorm, matmul};
use ntr::Tensor;
use std::io::Write;
use std::time::Instant;

struct Case {
    name: String,
    shape: String,
    /// Work per iteration: FLOPs, or bytes moved for memory-bound kernels.
    work: f64,
    bytes: bool,
}

struct Bench {
    filter: Option<String>,
    timer: GpuTimer,
    out: std::fs::File,
}

impl Bench {
    fn new() -> Self {
        let filter = std::env::args().skip(1).find(|a| !a.starts_with('-'));
        let g = gpu();
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench");
        std::fs::create_dir_all(&dir).expect("target/bench");
        let out = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(dir.join("kernels.jsonl"))
            .expect("kernels.jsonl");
        let timer = GpuTimer::new(g);
        println!("adapter: {} | timing: {}", g.describe(), timer.method());
        println!(
            "{:<34} {:<22} {:>10} {:>12} {:>10}",
            "case", "shape", "ms/iter", "throughput", "first ms"
        );
        Bench { filter, timer, out }
    }

    fn run(&mut self, case: Case, mut f: impl FnMut()) {
        if let Some(flt) = &self.filter {
            if !case.name.contains(flt.as_str()) {
                return;
            }
        }
        let g = gpu();
        // Cold: the first call compiles pipelines.
        let t0 = Instant::now();
        f();
        g.sync();
        let first_ms = t0.elapsed().as_secs_f64() * 1e3;
        // Size the run to ~0.5 s from one timed iteration.
        self.timer.mark(g);
        f();
        self.timer.mark(g);
        let one = self.timer.intervals_ms(g)[0].max(1e-3);
        let iters = ((500.0 / one) as usize).clamp(3, 200);
        self.timer.mark(g);
        for _ in 0..iters {
            f();
        }
        self.timer.mark(g);
        let ms = self.timer.intervals_ms(g)[0] / iters as f64;
        let rate = case.work / (ms * 1e-3) / 1e9;
        let unit = if case.bytes { "GB/s" } else { "GFLOP/s" };
        println!(
            "{:<34} {:<22} {:>10.3} {:>7.2} {:<7} {:>8.0}",
            case.name, case.shape, ms, rate, unit, first_ms
        );
        let key = if case.bytes { "gbps" } else { "gflops" };
        writeln!(
            self.out,
            "{{\"name\":\"{}\",\"shape\":\"{}\",\"adapter\":\"{}\",\"{key}\":{rate:.3},\"ms\":{ms:.4},\"first_ms\":{first_ms:.1},\"iters\":{iters}}}",
            case.name,
            case.shape,
            g.info.name.replace('"', "'"),
        )
        .expect("write jsonl");
    }
}

fn rand_tensor(shape: &[usize], seed: u32) -> Tensor {
    let n: usize = shape.iter().product();
    let mut s = seed.wrapping_mul(2654435761).max(1);
    let v: Vec<f32> = (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s as f32 / u32::MAX as f32) - 0.5
        })
        .collect();
    Tensor::from_slice(&v, shape).unwrap()
}

fn bench_matmul(b: &mut Bench) {
    // (name, M, K, N, trans_b): the ViT-S shapes are tokens x in -> out with (out, in) weights.
    let cases = [
        ("matmul 512^3", 512, 512, 512, false),
        ("matmul vit qkv (x W^T)", 1024, 384, 1152, true),
        ("matmul vit fc1 (x W^T)", 1024, 384, 1536, true),
        ("matmul vit fc2 (x W^T)", 1024, 1536, 384, true),
        ("matmul vit fc1 (x W, NN)", 1024, 384, 1536, false),
    ];
    for (name, m, k, n, tb) in cases {
        let a = rand_tensor(&[m, k], 1);
        let w = if tb {
            rand_tensor(&[n, k], 2)
        } else {
            rand_tensor(&[k, n], 2)
        };
        b.run(
            Case {
                name: name.into(),
                shape: format!("{m}x{k}x{n}"),
                work: 2.0 * (m * n * k) as f64,
                bytes: false,
            },
            || {
                matmul::matmul(&a, &w, false, tb).unwrap();
            },
        );
    }
    // Backward of x W^T: dW = dY^T X (A transposed), the layout of every weight gradient.
    let (m, k, n) = (1024, 384, 1536);
    let dy = rand_tensor(&[m, n], 3);
    let x = rand_tensor(&[m, k], 4);
    b.run(
        Case {
            name: "matmul vit fc1 dW (dY^T X)".into(),
            shape: format!("{n}x{m}x{k}"),
            work: 2.0 * (m * n * k) as f64,
            bytes: false,
        },
        || {
            matmul::matmul(&dy, &x, true, false).unwrap();
        },
    );
}

fn bench_layernorm(b: &mut Bench) {
    let (rows, d) = (4096, 384);
    let x = rand_tensor(&[rows, d], 5);
    let g = rand_tensor(&[d], 6);
    let be = rand_tensor(&[d], 7);
    b.run(
        Case {
            name: "layernorm forward".into(),
            shape: format!("{rows}x{d}"),
            // read x twice (stats, normalise) and write y once
            work: (3 * rows * d * 4) as f64,
            bytes: true,
        },
        || {
            layernorm::layernorm(&x, &g, &be, 1e-6).unwrap();
        },
    );
}

fn main() {
    let mut b = Bench::new();
    bench_matmul(&mut b);
    bench_layernorm(&mut b);
}
