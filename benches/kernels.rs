//! Kernel throughput: `cargo bench --bench kernels [-- FILTER]`.
//! Prints GFLOP/s (or GB/s) per case with the adapter, timing with GPU timestamp queries
//! where the adapter has them, and appends one JSON line per case to
//! target/bench/kernels.jsonl so figures can be compared across commits. NTR_PROFILE=1 adds
//! a per-kernel GPU time breakdown of one more iteration of each case.
use ntr::autodiff::{Graph, Param};
use ntr::device::{gpu, GpuTimer};
use ntr::kernels::optim::{self, AdamW};
use ntr::kernels::{attention, layernorm, linear, loss, matmul, reduce};
use ntr::nn::vit::{Block, VitConfig};
use ntr::nn::Module;
use ntr::tensor::Packed;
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

impl Case {
    /// A compute-bound case: `flops` per iteration, reported as GFLOP/s.
    fn flops(name: &str, shape: String, flops: f64) -> Case {
        Case {
            name: name.into(),
            shape,
            work: flops,
            bytes: false,
        }
    }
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
            "{:<34} {:<22} {:>10} {:>10} {:>15} {:>10}",
            "case", "shape", "ms/iter", "min ms", "throughput", "first ms"
        );
        Bench { filter, timer, out }
    }

    /// Whether the command line's filter selects case `name`.
    fn selected(&self, name: &str) -> bool {
        self.filter
            .as_ref()
            .is_none_or(|f| name.contains(f.as_str()))
    }

    fn run(&mut self, case: Case, mut f: impl FnMut()) {
        if !self.selected(&case.name) {
            return;
        }
        let g = gpu();
        // Cold: the first call compiles pipelines.
        let t0 = Instant::now();
        f();
        g.sync();
        let first_ms = t0.elapsed().as_secs_f64() * 1e3;
        // One timed iteration sizes the run: samples of k iterations (~50 ms each), at
        // least 5 of them and ~1 s in all; the median sample is reported, since a noisy VM
        // only ever adds time.
        self.timer.mark(g);
        f();
        self.timer.mark(g);
        let one = self.timer.intervals_ms(g)[0].max(1e-3);
        let k = ((50.0 / one).ceil() as usize).clamp(1, 200);
        let samples = ((1000.0 / (k as f64 * one)) as usize).clamp(5, 31);
        self.timer.mark(g);
        for _ in 0..samples {
            for _ in 0..k {
                f();
            }
            self.timer.mark(g);
        }
        let mut per_iter: Vec<f64> = self
            .timer
            .intervals_ms(g)
            .iter()
            .map(|t| t / k as f64)
            .collect();
        per_iter.sort_by(f64::total_cmp);
        let ms = per_iter[per_iter.len() / 2];
        let ms_min = per_iter[0];
        let rate = case.work / (ms * 1e-3) / 1e9;
        let unit = if case.bytes { "GB/s" } else { "GFLOP/s" };
        println!(
            "{:<34} {:<22} {:>10.3} {:>10.3} {:>7.2} {:<7} {:>8.0}",
            case.name, case.shape, ms, ms_min, rate, unit, first_ms
        );
        let key = if case.bytes { "gbps" } else { "gflops" };
        writeln!(
            self.out,
            "{{\"name\":\"{}\",\"shape\":\"{}\",\"adapter\":\"{}\",\"{key}\":{rate:.3},\"ms\":{ms:.4},\"ms_min\":{ms_min:.4},\"first_ms\":{first_ms:.1},\"samples\":{samples},\"iters_per_sample\":{k}}}",
            case.name,
            case.shape,
            g.info.name.replace('"', "'"),
        )
        .expect("write jsonl");
        // NTR_PROFILE=1: one more iteration with a timestamp around every dispatch.
        if std::env::var("NTR_PROFILE").is_ok_and(|v| v != "0") && g.start_profile() {
            f();
            g.take_profile().print_rows();
        }
    }
}

/// Cases timed against each other in one run: rounds that time each case in turn (k
/// iterations, ~30 ms), so that a noisy machine's slow phases hit them all; prints each
/// case's median and its median per-round ratio to the first case. Runs when the filter
/// selects any of them.
type Timed<'a> = (Case, Box<dyn FnMut() + 'a>);

impl Bench {
    fn compare(&mut self, mut cases: Vec<Timed>) {
        if !cases.iter().any(|(c, _)| self.selected(&c.name)) {
            return;
        }
        let g = gpu();
        let mut ks = Vec::new();
        for (_, f) in cases.iter_mut() {
            f();
            g.sync();
            self.timer.mark(g);
            f();
            self.timer.mark(g);
            let one = self.timer.intervals_ms(g)[0].max(1e-3);
            ks.push(((30.0 / one).ceil() as usize).clamp(1, 50));
        }
        let rounds = 15;
        let mut per: Vec<Vec<f64>> = vec![Vec::new(); cases.len()];
        for _ in 0..rounds {
            self.timer.mark(g);
            for ((_, f), &k) in cases.iter_mut().zip(&ks) {
                for _ in 0..k {
                    f();
                }
                self.timer.mark(g);
            }
            for (i, t) in self.timer.intervals_ms(g).iter().enumerate() {
                per[i].push(t / ks[i] as f64);
            }
        }
        let med = |v: &[f64]| {
            let mut v = v.to_vec();
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        println!("  side by side, {rounds} alternating rounds:");
        for (i, (c, _)) in cases.iter().enumerate() {
            let ratios: Vec<f64> = per[i].iter().zip(&per[0]).map(|(a, b)| a / b).collect();
            let ms = med(&per[i]);
            let unit = if c.bytes { "GB/s" } else { "GFLOP/s" };
            println!(
                "  {:<40} {:<18} {:>9.3} ms {:>8.2} {unit:<7} x{:.3} of the first",
                c.name,
                c.shape,
                ms,
                c.work / (ms * 1e-3) / 1e9,
                med(&ratios)
            );
        }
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
        // the small preset's encoder: 32 sequences of 136 tokens, D 128, MLP 512
        ("matmul small fc1 (x W^T)", 4352, 128, 512, true),
        ("matmul small fc1 (x W, NN)", 4352, 128, 512, false),
        ("matmul small fc2 (x W^T)", 4352, 512, 128, true),
        ("matmul small fc2 (x W, NN)", 4352, 512, 128, false),
        ("matmul small qkv (x W^T)", 4352, 128, 384, true),
    ];
    // GPU-sized: NTR_BENCH_LARGE=1 (benches/gpu.sh); minutes per iteration on a CPU adapter
    let large = [("matmul 4096^3", 4096, 4096, 4096, false)];
    let cases = cases
        .iter()
        .chain(if bench_large() { &large[..] } else { &[] });
    for &(name, m, k, n, tb) in cases {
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
    // The small preset's fused forms: fc2 into the residual stream through its LayerScale,
    // and the input gradient of fc2 with the LayerScale and fc1's GELU' folded in (the
    // epilogue and k-scale operands read through textures like A and B)
    let (rows, d, hidden) = (4352, 128, 512);
    let h = rand_tensor(&[rows, hidden], 11);
    let w2 = rand_tensor(&[d, hidden], 12);
    let gamma = rand_tensor(&[d], 13);
    let resid = rand_tensor(&[rows, d], 14);
    let dy = rand_tensor(&[rows, d], 15);
    let u = rand_tensor(&[rows, hidden], 16);
    let flops = 2.0 * (rows * hidden * d) as f64;
    b.run(
        Case::flops(
            "matmul small fc2 + LayerScale + residual",
            format!("{rows}x{hidden}x{d}"),
            flops,
        ),
        || {
            linear::linear_scale_residual(&h, &w2, None, &gamma, &resid).unwrap();
        },
    );
    b.run(
        Case::flops(
            "matmul small fc2 dX (LayerScale, GELU')",
            format!("{rows}x{d}x{hidden}"),
            flops,
        ),
        || {
            linear::linear_input_grad(&dy, &w2, Some(&gamma), Some(&u)).unwrap();
        },
    );
    // the fc2 input gradient's parts against the forward product of its shape
    let x = rand_tensor(&[rows, d], 17);
    let w1 = rand_tensor(&[hidden, d], 18);
    let shape = || format!("{rows}x{d}x{hidden}");
    b.compare(vec![
        (
            Case::flops("fc1 forward (GELU, x W^T)", shape(), flops),
            Box::new(|| {
                linear::linear_gelu(&x, &w1, None, false).unwrap();
            }),
        ),
        (
            Case::flops("fc2 dX plain (dY W)", shape(), flops),
            Box::new(|| {
                linear::linear_input_grad(&dy, &w2, None, None).unwrap();
            }),
        ),
        (
            Case::flops("fc2 dX + LayerScale (k-scale)", shape(), flops),
            Box::new(|| {
                linear::linear_input_grad(&dy, &w2, Some(&gamma), None).unwrap();
            }),
        ),
        (
            Case::flops("fc2 dX + GELU'", shape(), flops),
            Box::new(|| {
                linear::linear_input_grad(&dy, &w2, None, Some(&u)).unwrap();
            }),
        ),
        (
            Case::flops("fc2 dX + LayerScale + GELU'", shape(), flops),
            Box::new(|| {
                linear::linear_input_grad(&dy, &w2, Some(&gamma), Some(&u)).unwrap();
            }),
        ),
    ]);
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

/// NTR_BENCH_LARGE=1 adds the GPU-sized cases (matmul 4096^3, attention over 4096 tokens).
fn bench_large() -> bool {
    std::env::var("NTR_BENCH_LARGE").is_ok_and(|v| v == "1")
}

fn bench_attention(b: &mut Bench) {
    for t in [1024].into_iter().chain(bench_large().then_some(4096)) {
        bench_attention_at(b, t);
    }
}

fn bench_attention_at(b: &mut Bench, t: usize) {
    let (h, dh) = (6, 64);
    let d = h * dh;
    let qkv = rand_tensor(&[1, t, 3 * d], 8);
    // QK^T and PV: 2 * 2 * T^2 * D
    let flops = 4.0 * (t * t * d) as f64;
    b.run(
        Case {
            name: "attention forward (packed qkv)".into(),
            shape: format!("{t} tok, {h}x{dh}"),
            work: flops,
            bytes: false,
        },
        || {
            attention::attention_packed_forward(&qkv, h, None, None).unwrap();
        },
    );
    let (o, lse) = attention::attention_packed_forward(&qkv, h, None, None).unwrap();
    let d_o = rand_tensor(&[1, t, d], 9);
    b.run(
        Case {
            name: "attention backward (packed qkv)".into(),
            shape: format!("{t} tok, {h}x{dh}"),
            // recompute QK^T, then dV, dP, dQ, dK: 5 matmul-sized products
            work: 2.5 * flops,
            bytes: false,
        },
        || {
            attention::attention_packed_backward(&qkv, &o, &lse, &d_o, h, None, None).unwrap();
        },
    );
}

/// The `vit-s14` preset's block (assets/configs/vit-s14.toml) on a 32x32 grid, one camera.
fn vit_s14_block() -> VitConfig {
    let mc = ntr::model::Config::load("vit-s14")
        .expect("vit-s14 preset")
        .model;
    VitConfig {
        grid: (32, 32),
        views: 1,
        ..ntr::model::encoder::vit_config(&mc)
    }
}

/// One pre-norm ViT-S block (D 384, 6 heads, MLP 1536) on 1024 tokens, batch 1, with the NTR
/// training setup: frozen base weights, LoRA rank 32 on q and v, input gradient needed.
fn bench_block(b: &mut Bench) {
    let cfg = vit_s14_block();
    let rng = ntr::rng::Rng::new(1);
    let block = Block::new("blocks.0", &cfg, &rng);
    let t = 1024;
    let x = Param::new("x", rand_tensor(&[1, t, cfg.dim], 10), true);
    // 2 flops per MAC: qkv + proj + fc1 + fc2, plus attention
    let d = cfg.dim;
    let fwd = 2.0 * (t * d * (3 * d + d + 2 * cfg.mlp_hidden)) as f64 + 4.0 * (t * t * d) as f64;
    let shape = format!("{t} tok, D {d}");
    b.run(
        Case {
            name: "vit-s block forward".into(),
            shape: shape.clone(),
            work: fwd,
            bytes: false,
        },
        || {
            let g = Graph::new();
            block.forward(&g, &g.param(&x), None).unwrap();
        },
    );
    b.run(
        Case {
            name: "vit-s block forward+backward".into(),
            shape,
            // backward of frozen layers is the input gradient only (1x), attention 2.5x
            work: 2.0 * fwd + 1.5 * 4.0 * (t * t * d) as f64,
            bytes: false,
        },
        || {
            let g = Graph::new();
            let y = block.forward(&g, &g.param(&x), None).unwrap();
            g.backward(&mean_loss(&g, &y, d)).unwrap();
        },
    );
}

/// The `small` preset's block (D 128, 2 heads, MLP 512) on the main job's batch: 32 camera
/// sequences of 136 tokens, frozen base weights with LoRA, input gradient needed. With
/// NTR_PROFILE=1 its products can be set beside the standalone `matmul small` cases.
fn bench_small_block(b: &mut Bench) {
    let mc = ntr::model::Config::load("small")
        .expect("small preset")
        .model;
    let cfg = ntr::model::encoder::vit_config(&mc);
    let block = Block::new("blocks.0", &cfg, &ntr::rng::Rng::new(3));
    let (n, t, d) = (32, 136, cfg.dim);
    let x = Param::new("x", rand_tensor(&[n, t, d], 12), true);
    let rows = n * t;
    let fwd =
        2.0 * (rows * d * (3 * d + d + 2 * cfg.mlp_hidden)) as f64 + 4.0 * (n * t * t * d) as f64;
    let shape = format!("{n}x{t} tok, D {d}");
    b.run(
        Case::flops("small block forward", shape.clone(), fwd),
        || {
            let g = Graph::new();
            block.forward(&g, &g.param(&x), None).unwrap();
        },
    );
    let work = 2.0 * fwd + 1.5 * 4.0 * (n * t * t * d) as f64;
    b.run(
        Case::flops("small block forward+backward", shape, work),
        || {
            let g = Graph::new();
            let y = block.forward(&g, &g.param(&x), None).unwrap();
            g.backward(&mean_loss(&g, &y, d)).unwrap();
        },
    );
}

/// mean(y) for a [.., d] value, through products with constant matrices, 4 wide so that the
/// big ones take the vec4 matmul: cheap next to a block.
fn mean_loss(g: &Graph, y: &ntr::autodiff::Var, d: usize) -> ntr::autodiff::Var {
    let (rows, cols) = (y.value.numel() / d, d);
    let y2 = g.reshape(y, &[rows, cols]).unwrap();
    let full =
        |r: usize, c: usize, v: f32| g.input(&ntr::kernels::elementwise::full(&[r, c], v).unwrap());
    let z = g.matmul(
        &y2,
        &full(cols, 4, 0.25 / (rows * cols) as f32),
        false,
        false,
    );
    let w = g
        .matmul(&z.unwrap(), &full(rows, 4, 1.0), true, false)
        .unwrap();
    let w = g.reshape(&w, &[1, 16]).unwrap();
    let l = g.matmul(&w, &full(16, 4, 0.25), false, false).unwrap();
    let l = g.reshape(&l, &[1, 4, 1]).unwrap();
    let l = g.slice_tokens(&l, 0, 1).unwrap();
    g.reshape(&l, &[1]).unwrap()
}

/// Four ViT-S blocks (as bench_block) forward + backward, op by op and with gradient
/// checkpointing per block (`Graph::checkpoint`): the time checkpointing costs (one more
/// forward of each block) and the peak tensor memory it saves.
fn bench_checkpoint(b: &mut Bench) {
    let cfg = vit_s14_block();
    let rng = ntr::rng::Rng::new(2);
    let blocks: Vec<Block> = (0..4)
        .map(|i| Block::new(&format!("blocks.{i}"), &cfg, &rng))
        .collect();
    let (t, d) = (1024, cfg.dim);
    let x = Param::new("x", rand_tensor(&[1, t, d], 11), true);
    let fwd = 2.0 * (t * d * (3 * d + d + 2 * cfg.mlp_hidden)) as f64 + 4.0 * (t * t * d) as f64;
    for checkpointed in [false, true] {
        let g = gpu();
        g.sync();
        g.reset_peak_memory();
        let base = g.tensor_memory().0;
        let name = if checkpointed {
            "4 blocks fwd+bwd, checkpointed"
        } else {
            "4 blocks fwd+bwd"
        };
        if !b.selected(name) {
            continue;
        }
        b.run(
            Case {
                name: name.into(),
                shape: format!("{t} tok, D {d}"),
                // the block case's work (the re-run forward is not counted)
                work: 4.0 * (2.0 * fwd + 1.5 * 4.0 * (t * t * d) as f64),
                bytes: false,
            },
            || {
                let g = Graph::new();
                let mut h = g.param(&x);
                for blk in &blocks {
                    h = if checkpointed {
                        let blk2 = blk.clone();
                        g.checkpoint(&[&h], &blk.params(), move |g, xs| {
                            blk2.forward(g, &xs[0], None)
                        })
                        .unwrap()
                    } else {
                        blk.forward(&g, &h, None).unwrap()
                    };
                }
                g.backward(&mean_loss(&g, &h, d)).unwrap();
            },
        );
        let peak = g.tensor_memory().1 - base;
        println!(
            "    peak tensor memory {:.0} MiB",
            peak as f64 / (1 << 20) as f64
        );
    }
}

/// The per-step training ops at 1M elements: reductions, optimizer, EMA, losses (GB/s of
/// the tensors each call reads and writes).
fn bench_training_ops(b: &mut Bench) {
    let n = 1 << 20;
    let mb = |tensors: usize| (tensors * n * 4) as f64;
    let case = |name: &str, shape: &str, tensors: usize| Case {
        name: name.into(),
        shape: shape.into(),
        work: mb(tensors),
        bytes: true,
    };
    let x = rand_tensor(&[n], 10);
    let y = rand_tensor(&[n], 11);
    let xm = x.reshape(&[1024, 1024]).unwrap();
    b.run(case("sum", "1M", 1), || {
        reduce::sum(&x).unwrap();
    });
    b.run(case("sum_rows", "1024x1024", 1), || {
        reduce::sum_rows(&xm).unwrap();
    });
    b.run(case("sum_cols", "1024x1024", 1), || {
        reduce::sum_cols(&xm).unwrap();
    });
    let [p, g, m, v] = [12, 13, 14, 15].map(|s| rand_tensor(&[n], s));
    // reads p, g, m, v; writes p, m, v
    b.run(case("AdamW step", "1M params", 7), || {
        AdamW::default().step(3, &[(&p, &g, &m, &v)], None).unwrap();
    });
    // reads teacher and online, writes teacher
    b.run(case("EMA update", "1M params", 3), || {
        optim::ema_update(&[&p], &[&g], 0.999).unwrap();
    });
    let pieces: Vec<Tensor> = (0..64).map(|s| rand_tensor(&[n / 64], 20 + s)).collect();
    let refs: Vec<&Tensor> = pieces.iter().collect();
    b.run(case("grad norm", "64 tensors x 16K", 1), || {
        optim::grad_norm(&refs, 1e9).unwrap();
    });
    let one = ntr::kernels::elementwise::full(&[1], 1.0).unwrap();
    b.run(case("L1 loss forward + backward", "1M", 5), || {
        loss::l1_loss(&x, &y, None).unwrap();
        loss::l1_loss_backward(&x, &y, None, &one).unwrap();
    });
    b.run(case("BCE with logits forward + backward", "1M", 5), || {
        loss::bce_with_logits(&x, &y, None).unwrap();
        loss::bce_with_logits_backward(&x, &y, None, &one).unwrap();
    });
}

/// A whole optimizer step (gradient norm, AdamW with the clip factor, EMA teacher) over a
/// model-like set of 192 tensors (biases, LoRA factors, matrices; 3M parameters): one
/// dispatch per tensor and op, against the same tensors packed into one buffer (`Packed`,
/// gradients gathered into it by buffer copies) where each op is one dispatch.
fn bench_optimizer_step(b: &mut Bench) {
    let shapes: Vec<Vec<usize>> = (0..192)
        .map(|i| match i % 4 {
            0 => vec![384],
            1 => vec![32, 384],
            2 => vec![384, 32],
            _ => vec![96, 384],
        })
        .collect();
    let params: usize = shapes.iter().map(|s| s.iter().product::<usize>()).sum();
    // norm reads g; AdamW reads p, g, m, v and writes p, m, v; EMA reads two, writes one
    let case = |name: &str| Case {
        name: name.into(),
        shape: format!("192 tensors, {:.1}M params", params as f64 / 1e6),
        work: (11 * params * 4) as f64,
        bytes: true,
    };
    let make = |seed: u32| -> Vec<Tensor> {
        shapes
            .iter()
            .enumerate()
            .map(|(i, s)| rand_tensor(s, seed + i as u32))
            .collect()
    };
    let (p, g, m, v, t) = (make(100), make(400), make(700), make(1000), make(1300));
    let opt = AdamW::default();
    b.run(case("optimizer step, per tensor"), || {
        let grads: Vec<&Tensor> = g.iter().collect();
        let gn = optim::grad_norm(&grads, 1.0).unwrap();
        let list: Vec<_> = (0..p.len()).map(|i| (&p[i], &g[i], &m[i], &v[i])).collect();
        opt.step(3, &list, Some(&gn.scale)).unwrap();
        let (tr, pr): (Vec<&Tensor>, Vec<&Tensor>) = t.iter().zip(&p).unzip();
        optim::ema_update(&tr, &pr, 0.999).unwrap();
    });
    let refs: Vec<&[usize]> = shapes.iter().map(|s| s.as_slice()).collect();
    let pp = Packed::zeros(&refs).unwrap();
    let (gp, mp, vp, tp) = (
        pp.zeros_like().unwrap(),
        pp.zeros_like().unwrap(),
        pp.zeros_like().unwrap(),
        pp.zeros_like().unwrap(),
    );
    let sources: Vec<Option<&Tensor>> = g.iter().map(Some).collect();
    b.run(case("optimizer step, packed"), || {
        gp.gather(&sources).unwrap();
        let gn = optim::grad_norm(&[&gp.whole], 1.0).unwrap();
        let list = [(&pp.whole, &gp.whole, &mp.whole, &vp.whole)];
        opt.step(3, &list, Some(&gn.scale)).unwrap();
        optim::ema_update(&[&tp.whole], &[&pp.whole], 0.999).unwrap();
    });
}

fn main() {
    let mut b = Bench::new();
    // The block first, so its first iteration is the cold start (shader compilation; Mesa
    // caches compiled shaders on disk, set MESA_SHADER_CACHE_DISABLE=true for a true cold run).
    bench_block(&mut b);
    bench_small_block(&mut b);
    bench_attention(&mut b);
    bench_matmul(&mut b);
    bench_layernorm(&mut b);
    bench_training_ops(&mut b);
    bench_optimizer_step(&mut b);
    bench_checkpoint(&mut b);
}
