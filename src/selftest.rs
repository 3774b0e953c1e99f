//! `ntr selftest`: the first command to run on a new machine. It runs each kernel family once
//! at a small size whose dimensions are not multiples of any tile, against a plain f64
//! reference, and one training step of the `small` preset, which builds every pipeline a
//! training run uses on this adapter with its tuning. The kernel tests in `kernels_tests/`
//! cover far more cases; this is the quick proof that this adapter, driver and tuning compute
//! what the tests proved on the CI machine.
use crate::device::gpu;
use crate::kernels::attention::attention_forward;
use crate::kernels::layernorm::layernorm;
use crate::kernels::matmul::{bias_backward, matmul, matmul_backward};
use crate::kernels::reduce::sum;
use crate::kernels::softmax::softmax;
use crate::model::data::synthetic_batch;
use crate::model::{Arm, Config, Model};
use crate::rng::Rng;
use crate::tensor::Tensor;
use crate::train::optimizer::Optimizer;
use crate::train::run::train_step;
use crate::Result;
use serde::Serialize;
use std::time::Instant;

/// One kernel family's result: the worst element's error in units of its tolerance
/// (atol + rtol |want|), so `worst <= 1` passes.
#[derive(Clone, Debug, Serialize)]
pub struct Check {
    pub name: String,
    pub worst: f64,
    pub max_abs_err: f64,
    pub ok: bool,
    pub ms: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct SelftestReport {
    pub adapter: String,
    pub tuning: String,
    pub checks: Vec<Check>,
    /// Pipelines compiled in this process and the host seconds spent compiling them.
    pub pipelines: u64,
    pub compile_s: f64,
}

impl SelftestReport {
    pub fn ok(&self) -> bool {
        self.checks.iter().all(|c| c.ok)
    }

    pub fn render(&self) -> String {
        let mut out = format!("adapter: {}\ntuning: {}\n", self.adapter, self.tuning);
        for c in &self.checks {
            out += &format!(
                "{:<4} {:<44} max |err| {:>9.2e}  ({:>5.2} of tolerance)  {:>8.1} ms\n",
                if c.ok { "ok" } else { "FAIL" },
                c.name,
                c.max_abs_err,
                c.worst,
                c.ms
            );
        }
        let failed = self.checks.iter().filter(|c| !c.ok).count();
        out += &format!(
            "{} of {} checks passed; {} pipelines compiled in {:.1} s\n",
            self.checks.len() - failed,
            self.checks.len(),
            self.pipelines,
            self.compile_s
        );
        out
    }
}

/// `got` against `want` element-wise with |got - want| <= atol + rtol |want|; a NaN, an
/// infinity that `want` does not have (or the reverse) or a length mismatch fails.
pub fn compare(name: &str, got: &[f32], want: &[f64], atol: f64, rtol: f64, ms: f64) -> Check {
    let (mut worst, mut max_abs) = (0.0f64, 0.0f64);
    let mut ok = got.len() == want.len();
    for (&g, &w) in got.iter().zip(want) {
        let (g, err) = (g as f64, (g as f64 - w).abs());
        if g != w && !(g.is_finite() && w.is_finite()) {
            ok = false;
            worst = f64::INFINITY;
            continue;
        }
        if g == w {
            continue;
        }
        max_abs = max_abs.max(err);
        worst = worst.max(err / (atol + rtol * w.abs()));
    }
    Check {
        name: name.to_string(),
        worst,
        max_abs_err: max_abs,
        ok: ok && worst <= 1.0,
        ms,
    }
}

/// Runs `f`, waits for the GPU and returns its value with the wall time in ms.
fn timed<T>(f: impl FnOnce() -> Result<T>) -> Result<(T, f64)> {
    let t0 = Instant::now();
    let v = f()?;
    gpu().sync();
    Ok((v, t0.elapsed().as_secs_f64() * 1e3))
}

/// `n` values uniform in [-scale, scale), rounded to f32 so the GPU and the reference
/// agree on the inputs.
fn random(rng: &mut Rng, n: usize, scale: f64) -> Vec<f64> {
    (0..n)
        .map(|_| (rng.range(-1.0, 1.0) as f64 * scale) as f32 as f64)
        .collect()
}

fn upload(x: &[f64], shape: &[usize]) -> Result<Tensor> {
    let v: Vec<f32> = x.iter().map(|&v| v as f32).collect();
    Tensor::from_slice(&v, shape)
}

/// C = op(A) op(B) in f64; A stored (ta ? K x M : M x K), B stored (tb ? N x K : K x N).
fn mm_ref(a: &[f64], b: &[f64], (m, n, k): (usize, usize, usize), ta: bool, tb: bool) -> Vec<f64> {
    let mut c = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            c[i * n + j] = (0..k)
                .map(|p| {
                    let av = if ta { a[p * m + i] } else { a[i * k + p] };
                    let bv = if tb { b[j * k + p] } else { b[p * n + j] };
                    av * bv
                })
                .sum();
        }
    }
    c
}

fn matmul_checks(rng: &mut Rng, out: &mut Vec<Check>) -> Result<()> {
    let (m, n, k) = (37, 29, 45);
    for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
        let a = random(rng, m * k, 1.0);
        let b = random(rng, k * n, 1.0);
        let ga = upload(&a, &if ta { [k, m] } else { [m, k] })?;
        let gb = upload(&b, &if tb { [n, k] } else { [k, n] })?;
        let (c, ms) = timed(|| matmul(&ga, &gb, ta, tb))?;
        let name = format!("matmul {m}x{n}x{k} ta={ta} tb={tb}");
        let want = mm_ref(&a, &b, (m, n, k), ta, tb);
        out.push(compare(&name, &c.to_vec(), &want, 1e-4, 1e-4, ms));
    }
    // the gradients of C = A B: dA = dC B^T, dB = A^T dC; and the bias gradient (column sums)
    let (a, b, dc) = (
        random(rng, m * k, 1.0),
        random(rng, k * n, 1.0),
        random(rng, m * n, 1.0),
    );
    let (ga, gb, gdc) = (
        upload(&a, &[m, k])?,
        upload(&b, &[k, n])?,
        upload(&dc, &[m, n])?,
    );
    let ((da, db), ms) = timed(|| matmul_backward(&ga, &gb, false, false, &gdc))?;
    let want_da = mm_ref(&dc, &b, (m, k, n), false, true);
    let want_db = mm_ref(&a, &dc, (k, n, m), true, false);
    out.push(compare(
        "matmul backward dA",
        &da.to_vec(),
        &want_da,
        2e-4,
        1e-4,
        ms,
    ));
    out.push(compare(
        "matmul backward dB",
        &db.to_vec(),
        &want_db,
        2e-4,
        1e-4,
        ms,
    ));
    let (dbias, ms) = timed(|| bias_backward(&gdc, None))?;
    let want: Vec<f64> = (0..n)
        .map(|j| (0..m).map(|i| dc[i * n + j]).sum())
        .collect();
    out.push(compare(
        &format!("bias_backward {m}x{n}"),
        &dbias.to_vec(),
        &want,
        1e-4,
        1e-4,
        ms,
    ));
    Ok(())
}

fn row_checks(rng: &mut Rng, out: &mut Vec<Check>) -> Result<()> {
    let (rows, d, eps) = (13, 37, 1e-5);
    let (x, g, b) = (
        random(rng, rows * d, 2.0),
        random(rng, d, 1.0),
        random(rng, d, 1.0),
    );
    let (gx, gg, gb) = (
        upload(&x, &[rows, d])?,
        upload(&g, &[d])?,
        upload(&b, &[d])?,
    );
    let ((y, _), ms) = timed(|| layernorm(&gx, &gg, &gb, eps as f32))?;
    let mut want = vec![0.0; rows * d];
    for r in 0..rows {
        let row = &x[r * d..(r + 1) * d];
        let mean = row.iter().sum::<f64>() / d as f64;
        let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d as f64;
        for j in 0..d {
            want[r * d + j] = (row[j] - mean) / (var + eps).sqrt() * g[j] + b[j];
        }
    }
    out.push(compare(
        &format!("layernorm {rows}x{d}"),
        &y.to_vec(),
        &want,
        1e-4,
        1e-4,
        ms,
    ));

    let (rows, cols) = (7, 45);
    let x = random(rng, rows * cols, 4.0);
    let (y, ms) = timed(|| softmax(&upload(&x, &[rows, cols])?))?;
    let mut want = vec![0.0; rows * cols];
    for r in 0..rows {
        let row = &x[r * cols..(r + 1) * cols];
        let mx = row.iter().cloned().fold(f64::MIN, f64::max);
        let z: f64 = row.iter().map(|v| (v - mx).exp()).sum();
        for j in 0..cols {
            want[r * cols + j] = (row[j] - mx).exp() / z;
        }
    }
    out.push(compare(
        &format!("softmax {rows}x{cols}"),
        &y.to_vec(),
        &want,
        1e-6,
        1e-4,
        ms,
    ));

    let x = random(rng, 4099, 1.0);
    let (s, ms) = timed(|| sum(&upload(&x, &[x.len()])?))?;
    let want = [x.iter().sum::<f64>()];
    out.push(compare("sum 4099", &s.to_vec(), &want, 1e-4, 1e-5, ms));
    Ok(())
}

/// Multi-head attention with a key mask that leaves the second batch entry no key: its rows
/// must come out O = 0 and LSE = -inf.
fn attention_check(rng: &mut Rng, out: &mut Vec<Check>) -> Result<()> {
    let (b, tq, tk, h, dh) = (2, 5, 11, 2, 8);
    let w = h * dh;
    let (q, k, v) = (
        random(rng, b * tq * w, 1.0),
        random(rng, b * tk * w, 1.0),
        random(rng, b * tk * w, 1.0),
    );
    let mask: Vec<u32> = (0..b * tk)
        .map(|i| u32::from(i < tk && i % 3 != 1))
        .collect();
    let scale = 1.0 / (dh as f64).sqrt();
    let (gq, gk, gv) = (
        upload(&q, &[b, tq, w])?,
        upload(&k, &[b, tk, w])?,
        upload(&v, &[b, tk, w])?,
    );
    let gm = Tensor::from_u32(&mask, &[b, tk])?;
    let ((o, lse), ms) = timed(|| attention_forward(&gq, &gk, &gv, h, Some(&gm), None))?;
    let (mut want_o, mut want_lse) = (vec![0.0; b * tq * w], vec![f64::NEG_INFINITY; b * h * tq]);
    for bi in 0..b {
        for hi in 0..h {
            for i in 0..tq {
                let keys: Vec<usize> = (0..tk).filter(|&j| mask[bi * tk + j] != 0).collect();
                let s: Vec<f64> = keys
                    .iter()
                    .map(|&j| {
                        (0..dh)
                            .map(|d| {
                                q[(bi * tq + i) * w + hi * dh + d]
                                    * k[(bi * tk + j) * w + hi * dh + d]
                            })
                            .sum::<f64>()
                            * scale
                    })
                    .collect();
                if keys.is_empty() {
                    continue;
                }
                let mx = s.iter().cloned().fold(f64::MIN, f64::max);
                let z: f64 = s.iter().map(|v| (v - mx).exp()).sum();
                want_lse[(bi * h + hi) * tq + i] = mx + z.ln();
                for d in 0..dh {
                    want_o[(bi * tq + i) * w + hi * dh + d] = keys
                        .iter()
                        .zip(&s)
                        .map(|(&j, sv)| (sv - mx).exp() / z * v[(bi * tk + j) * w + hi * dh + d])
                        .sum();
                }
            }
        }
    }
    let name = format!("attention b{b} tq{tq} tk{tk} h{h} dh{dh}, masked");
    out.push(compare(
        &format!("{name}: O"),
        &o.to_vec(),
        &want_o,
        1e-4,
        1e-4,
        ms,
    ));
    out.push(compare(
        &format!("{name}: LSE"),
        &lse.to_vec(),
        &want_lse,
        1e-4,
        1e-4,
        ms,
    ));
    Ok(())
}

/// One training step of the `small` preset at batch 1 (NTR arm): every pipeline of a
/// training run compiled and run; the loss terms and gradient norm must be finite.
fn training_step_check(out: &mut Vec<Check>) -> Result<()> {
    let cfg = Config::load("small")?;
    let model = Model::new(&cfg.model, Arm::EmaSemantic, cfg.train.seed)?;
    let mut opt = Optimizer::new(&cfg.train, &model.trainable())?;
    let hb = synthetic_batch(&cfg.model, 1, 1);
    let (step, ms) = timed(|| train_step(&cfg, &model, &mut opt, &hb, 0, 1e-4))?;
    let mut vals: Vec<f32> = step.terms.iter().flat_map(|(_, t)| t.to_vec()).collect();
    vals.extend(step.grad_norm.to_vec());
    let finite = vals.iter().all(|v| v.is_finite());
    out.push(Check {
        name: "training step, small preset b1 (finite)".into(),
        worst: if finite { 0.0 } else { f64::INFINITY },
        max_abs_err: 0.0,
        ok: finite,
        ms,
    });
    Ok(())
}

/// Every check on the process's device.
pub fn run() -> Result<SelftestReport> {
    let g = gpu();
    let mut rng = Rng::new(7);
    let mut checks = Vec::new();
    matmul_checks(&mut rng, &mut checks)?;
    row_checks(&mut rng, &mut checks)?;
    attention_check(&mut rng, &mut checks)?;
    training_step_check(&mut checks)?;
    let (pipelines, compile_s) = g.compile_stats();
    Ok(SelftestReport {
        adapter: g.describe(),
        tuning: format!("{:?}", g.tuning),
        checks,
        pipelines,
        compile_s,
    })
}
