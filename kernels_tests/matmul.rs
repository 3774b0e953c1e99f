//! matmul.wgsl: batched matmul (both vec4 and scalar paths, all four transpose layouts, bias,
//! accumulation, batch broadcast) against an f64 reference, and its backward (dA, dB, dbias)
//! against central finite differences and the analytic gradient.
//! Tolerances: forward atol 1e-4 + rtol 1e-4 for K <= 300 with inputs in [-1, 1] (f32 sums
//! of K products); backward atol 2e-4 vs FD (eps 1e-3; the loss is bilinear, so central FD is
//! exact up to f64 rounding).
mod common;
use common::*;
use ntr::kernels::matmul::{bias_backward, matmul, matmul_backward, matmul_spec, MatmulSpec};

/// C = op(A) op(B) in f64, A stored (ta ? K x M : M x K), B stored (tb ? N x K : K x N).
fn mm_ref(a: &[f64], b: &[f64], m: usize, n: usize, k: usize, ta: bool, tb: bool) -> Vec<f64> {
    let mut c = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            let mut s = 0.0;
            for p in 0..k {
                let av = if ta { a[p * m + i] } else { a[i * k + p] };
                let bv = if tb { b[j * k + p] } else { b[p * n + j] };
                s += av * bv;
            }
            c[i * n + j] = s;
        }
    }
    c
}

fn stored(rows: usize, cols: usize, trans: bool) -> [usize; 2] {
    if trans {
        [cols, rows]
    } else {
        [rows, cols]
    }
}

// (m, n, k): vec4-eligible and not, smaller and larger than one tile, edge sizes.
// Shapes whose stored rows are multiples of 64 floats also take the texture-operand path on
// CPU adapters ((64, 128, 64) in every layout; (130, 64, 128) and (40, 64, 256) in some).
// (520, 260, 12) (vec4) and (521, 258, 9) (scalar) have the tiles for the tuning's whole
// workgroup; the others take one row of it (kernels::matmul's MIN_WORKGROUPS).
const SHAPES: [(usize, usize, usize); 13] = [
    (1, 1, 1),
    (1, 4, 4),
    (4, 1, 8),
    (5, 3, 7),
    (8, 16, 4),
    (33, 20, 12),
    (67, 130, 33),
    (40, 64, 256),
    (129, 36, 300),
    (64, 128, 64),
    (130, 64, 128),
    (520, 260, 12),
    (521, 258, 9),
];

#[test]
fn forward_all_layouts_and_shapes() {
    let mut rng = Rng::new(1);
    for &(m, n, k) in &SHAPES {
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            let a = rng.vec(m * k, 1.0);
            let b = rng.vec(k * n, 1.0);
            let ga = upload(&a, &stored(m, k, ta));
            let gb = upload(&b, &stored(k, n, tb));
            let c = matmul(&ga, &gb, ta, tb).unwrap();
            assert_eq!(c.shape(), &[m, n]);
            let want = mm_ref(&a, &b, m, n, k, ta, tb);
            let what = format!("matmul m={m} n={n} k={k} ta={ta} tb={tb}");
            assert_close(&what, &download(&c), &want, 1e-4, 1e-4);
        }
    }
}

#[test]
fn bias_accumulate_and_batch_broadcast() {
    let mut rng = Rng::new(2);
    let (bsz, m, n, k) = (3, 19, 24, 16);
    let a = rng.vec(bsz * m * k, 1.0);
    let w = rng.vec(n * k, 1.0); // (out, in), shared over the batch
    let bias = rng.vec(n, 1.0);
    let c0 = rng.vec(bsz * m * n, 1.0);
    let acc = upload(&c0, &[bsz, m, n]);
    let out = matmul_spec(
        &upload(&a, &[bsz, m, k]),
        &upload(&w, &[n, k]),
        MatmulSpec {
            trans_b: true,
            bias: Some(&upload(&bias, &[n])),
            accumulate: Some(&acc),
            ..Default::default()
        },
    )
    .unwrap();
    assert!(out.same_storage(&acc));
    let mut want = Vec::new();
    for b in 0..bsz {
        let c = mm_ref(&a[b * m * k..(b + 1) * m * k], &w, m, n, k, false, true);
        for i in 0..m {
            for j in 0..n {
                want.push(c[i * n + j] + bias[j] + c0[(b * m + i) * n + j]);
            }
        }
    }
    assert_close(
        "batched matmul + bias + accumulate",
        &download(&out),
        &want,
        1e-4,
        1e-4,
    );

    // batch of B against batch of B (no broadcast), scalar path (k odd)
    let (m, n, k) = (5, 6, 7);
    let a = rng.vec(2 * m * k, 1.0);
    let b = rng.vec(2 * k * n, 1.0);
    let c = matmul(
        &upload(&a, &[2, m, k]),
        &upload(&b, &[2, k, n]),
        false,
        false,
    )
    .unwrap();
    let mut want = mm_ref(&a[..m * k], &b[..k * n], m, n, k, false, false);
    want.extend(mm_ref(&a[m * k..], &b[k * n..], m, n, k, false, false));
    assert_close("batched matmul", &download(&c), &want, 1e-5, 1e-5);
}

#[test]
fn backward_matches_finite_differences() {
    let mut rng = Rng::new(3);
    for &(m, n, k) in &[(3, 5, 4), (6, 8, 12), (7, 9, 5)] {
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            let a = rng.vec(m * k, 1.0);
            let b = rng.vec(k * n, 1.0);
            let g = rng.vec(m * n, 1.0);
            let (da, db) = matmul_backward(
                &upload(&a, &stored(m, k, ta)),
                &upload(&b, &stored(k, n, tb)),
                ta,
                tb,
                &upload(&g, &[m, n]),
            )
            .unwrap();
            let what = format!("m={m} n={n} k={k} ta={ta} tb={tb}");
            let la = |x: &[f64]| dot(&mm_ref(x, &b, m, n, k, ta, tb), &g);
            let lb = |x: &[f64]| dot(&mm_ref(&a, x, m, n, k, ta, tb), &g);
            let fa = finite_diff(&la, &a, 1e-3, None);
            let fb = finite_diff(&lb, &b, 1e-3, None);
            assert_close(&format!("dA vs FD {what}"), &download(&da), &fa, 2e-4, 1e-4);
            assert_close(&format!("dB vs FD {what}"), &download(&db), &fb, 2e-4, 1e-4);
            // analytic: dA = G op(B)^T (in A's stored layout)
            let mut want = vec![0.0; m * k];
            for i in 0..m {
                for p in 0..k {
                    let s: f64 = (0..n)
                        .map(|j| g[i * n + j] * if tb { b[j * k + p] } else { b[p * n + j] })
                        .sum();
                    want[if ta { p * m + i } else { i * k + p }] = s;
                }
            }
            assert_close(
                &format!("dA analytic {what}"),
                &download(&da),
                &want,
                1e-5,
                1e-5,
            );
        }
    }
}

#[test]
fn bias_gradient_is_column_sum() {
    let mut rng = Rng::new(4);
    // past 256 rows the GPU tuning (NTR_TUNING=gpu, as CI reruns this file) takes the
    // two-pass column sum
    // cols % 4 == 0: the quads kernel, (130, 72) over two workgroups of quads
    for &(rows, cols) in &[(1, 1), (7, 3), (130, 65), (1000, 37), (130, 72), (5, 4)] {
        let g = rng.vec(rows * cols, 1.0);
        let db = bias_backward(&upload(&g, &[rows, cols]), None).unwrap();
        let want: Vec<f64> = (0..cols)
            .map(|j| (0..rows).map(|i| g[i * cols + j]).sum())
            .collect();
        // FD of sum_ij g_ij * (x_ij + b_j) w.r.t. b equals the same column sum
        let fd = finite_diff(
            &|b: &[f64]| (0..rows * cols).map(|i| g[i] * b[i % cols]).sum(),
            &vec![0.0; cols],
            1e-3,
            None,
        );
        assert_close("db analytic", &download(&db), &want, 1e-5, 1e-5);
        assert_close("db FD", &download(&db), &fd, 1e-4, 1e-5);
        // accumulated into an existing gradient
        let a = rng.vec(cols, 1.0);
        let acc = upload(&a, &[cols]);
        let db = bias_backward(&upload(&g, &[rows, cols]), Some(&acc)).unwrap();
        let want_acc: Vec<f64> = want.iter().zip(&a).map(|(w, a)| w + a).collect();
        assert_close("db accumulated", &download(&db), &want_acc, 1e-5, 1e-5);
        assert_close(
            "db accumulated in place",
            &download(&acc),
            &want_acc,
            1e-5,
            1e-5,
        );
    }
}

#[test]
fn shape_errors_name_op_and_shapes() {
    let a = upload(&[0.0; 6], &[2, 3]);
    let b = upload(&[0.0; 8], &[4, 2]);
    let e = matmul(&a, &b, false, false).unwrap_err().to_string();
    assert!(
        e.contains("matmul") && e.contains("[2, 3]") && e.contains("[4, 2]"),
        "{e}"
    );
    let e = matmul_spec(
        &a,
        &upload(&[0.0; 6], &[3, 2]),
        MatmulSpec {
            bias: Some(&upload(&[0.0; 3], &[3])),
            ..Default::default()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("bias") && e.contains("[3]"), "{e}");
}

#[test]
fn texture_and_storage_paths_agree_with_batches_and_column_ranges() {
    // batched A against a shared weight, and a column range of a 128-wide accumulator
    let mut rng = Rng::new(6);
    let (bsz, m, k, n) = (2, 33, 64, 64);
    let a = rng.vec(bsz * m * k, 1.0);
    let w = rng.vec(n * k, 1.0);
    let c0 = rng.vec(bsz * m * 128, 1.0);
    let acc = upload(&c0, &[bsz, m, 128]);
    matmul_spec(
        &upload(&a, &[bsz, m, k]),
        &upload(&w, &[n, k]),
        MatmulSpec {
            trans_b: true,
            accumulate: Some(&acc),
            c_cols: Some((64, 64)),
            ..Default::default()
        },
    )
    .unwrap();
    let mut want = c0.clone();
    for b in 0..bsz {
        let c = mm_ref(&a[b * m * k..(b + 1) * m * k], &w, m, n, k, false, true);
        for i in 0..m {
            for j in 0..n {
                want[(b * m + i) * 128 + 64 + j] += c[i * n + j];
            }
        }
    }
    assert_close(
        "batched texture-path matmul into columns 64..128",
        &download(&acc),
        &want,
        1e-4,
        1e-4,
    );
}

#[test]
fn column_ranges_read_and_write_slices() {
    // C[:, 8..16] of a [rows, 24] tensor += X[:, 4..12] (8 cols) * W^T, W [8, 8]
    let mut rng = Rng::new(5);
    for &(rows, lead) in &[(6usize, 4usize), (5, 1)] {
        // lead = 1 makes the offset and stride odd, forcing the scalar path
        let xw = 12 + lead;
        let x = rng.vec(rows * xw, 1.0);
        let w = rng.vec(64, 1.0);
        let c0 = rng.vec(rows * 24, 1.0);
        let acc = upload(&c0, &[rows, 24]);
        matmul_spec(
            &upload(&x, &[rows, xw]),
            &upload(&w, &[8, 8]),
            MatmulSpec {
                trans_b: true,
                accumulate: Some(&acc),
                a_cols: Some((lead, 8)),
                c_cols: Some((8, 8)),
                ..Default::default()
            },
        )
        .unwrap();
        let mut want = c0.clone();
        for r in 0..rows {
            for j in 0..8 {
                let s: f64 = (0..8).map(|p| x[r * xw + lead + p] * w[j * 8 + p]).sum();
                want[r * 24 + 8 + j] += s;
            }
        }
        assert_close(
            &format!("column-range matmul lead={lead}"),
            &download(&acc),
            &want,
            1e-5,
            1e-5,
        );
    }
}

fn gelu_ref(x: f64) -> f64 {
    0.5 * x * (1.0 + erf_ref(x / std::f64::consts::SQRT_2))
}

fn gelu_grad_ref(x: f64) -> f64 {
    let pdf = (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
    0.5 * (1.0 + erf_ref(x / std::f64::consts::SQRT_2)) + x * pdf
}

/// erf in f64 (Abramowitz-Stegun 7.1.26 has |error| <= 1.5e-7; this series/continued
/// fraction is exact to ~1e-15, so the kernels' erf error is inside the tolerance).
fn erf_ref(x: f64) -> f64 {
    // erf(x) = 2/sqrt(pi) sum_n (-1)^n x^(2n+1) / (n! (2n+1)), enough terms for |x| <= 6
    if x.abs() > 6.0 {
        return x.signum();
    }
    let (mut term, mut sum, mut n) = (x, x, 0.0);
    while term.abs() > 1e-17 * sum.abs().max(1e-300) {
        n += 1.0;
        term *= -x * x / n;
        sum += term / (2.0 * n + 1.0);
        if n > 400.0 {
            break;
        }
    }
    sum * 2.0 / std::f64::consts::PI.sqrt()
}

/// The fused linear epilogues (ntr::kernels::linear::{linear_gelu, linear_scale_residual,
/// linear_input_grad}) against f64: shapes the vec4 kernel fuses (rows not a multiple of the
/// 32-row tile, widths multiples of 4; with texture operands and not) and shapes that fall back
/// to the separate kernels (an output width of 6, an input width of 7). Tolerances as the
/// matmul's (atol 1e-4 + rtol 1e-4), GELU adding its erf's 1.5e-7.
#[test]
fn fused_epilogues_match_f64() {
    use ntr::kernels::linear::{linear_gelu, linear_input_grad, linear_scale_residual};
    let mut rng = Rng::new(21);
    for (rows, inp, out) in [
        (37, 20, 44),
        (64, 128, 64),
        (130, 64, 128),
        (9, 12, 6),
        (5, 7, 8),
    ] {
        let x = rng.vec(rows * inp, 1.0);
        let w = rng.vec(out * inp, 0.5);
        let b = rng.vec(out, 0.5);
        let gamma = rng.vec(out, 1.0);
        let r = rng.vec(rows * out, 1.0);
        let (gx, gw, gbias, gg, gr) = (
            upload(&x, &[rows, inp]),
            upload(&w, &[out, inp]),
            upload(&b, &[out]),
            upload(&gamma, &[out]),
            upload(&r, &[rows, out]),
        );
        let mut lin = mm_ref(&x, &w, rows, out, inp, false, true);
        for (i, v) in lin.iter_mut().enumerate() {
            *v += b[i % out];
        }
        let tag = format!("rows={rows} in={inp} out={out}");
        // GELU with and without the kept pre-activation
        for keep in [false, true] {
            let (y, pre) = linear_gelu(&gx, &gw, Some(&gbias), keep).unwrap();
            let want: Vec<f64> = lin.iter().map(|&v| gelu_ref(v)).collect();
            assert_close(
                &format!("linear_gelu {tag}"),
                &download(&y),
                &want,
                1e-4,
                1e-4,
            );
            assert_eq!(pre.is_some(), keep);
            if let Some(pre) = pre {
                assert_close(
                    &format!("linear_gelu pre {tag}"),
                    &download(&pre),
                    &lin,
                    1e-4,
                    1e-4,
                );
            }
        }
        // LayerScale + residual
        let y = linear_scale_residual(&gx, &gw, Some(&gbias), &gg, &gr).unwrap();
        let want: Vec<f64> = (0..rows * out)
            .map(|i| r[i] + gamma[i % out] * lin[i])
            .collect();
        assert_close(
            &format!("linear_scale_residual {tag}"),
            &download(&y),
            &want,
            1e-4,
            1e-4,
        );
        // the input gradient (dY diag(gamma)) W, with and without gelu'(u)
        let dy = rng.vec(rows * out, 1.0);
        let u = rng.vec(rows * inp, 2.0);
        let (gdy, gu) = (upload(&dy, &[rows, out]), upload(&u, &[rows, inp]));
        let scaled: Vec<f64> = (0..rows * out).map(|i| dy[i] * gamma[i % out]).collect();
        let dx = mm_ref(&scaled, &w, rows, inp, out, false, false);
        for (ks, gelu) in [(true, false), (true, true), (false, true), (false, false)] {
            let got = linear_input_grad(&gdy, &gw, ks.then_some(&gg), gelu.then_some(&gu)).unwrap();
            let base = if ks {
                dx.clone()
            } else {
                mm_ref(&dy, &w, rows, inp, out, false, false)
            };
            let want: Vec<f64> = base
                .iter()
                .enumerate()
                .map(|(i, &v)| if gelu { v * gelu_grad_ref(u[i]) } else { v })
                .collect();
            assert_close(
                &format!("linear_input_grad kscale={ks} gelu={gelu} {tag}"),
                &download(&got),
                &want,
                1e-4,
                1e-4,
            );
        }
    }
}

/// Fused epilogues give the separate kernels' numbers: GELU and its gradient bit for bit (the
/// same f32 operations), LayerScale + residual within one f32 rounding (the compiler may
/// contract the multiply-add).
#[test]
fn fused_epilogues_match_separate_kernels() {
    use ntr::kernels::linear::{linear_gelu, linear_input_grad, linear_scale_residual};
    use ntr::kernels::{elementwise as ew, tokens};
    let mut rng = Rng::new(22);
    let (rows, inp, out) = (70, 32, 48);
    let t = |rng: &mut Rng, s: &[usize], scale: f64| upload(&rng.vec(s.iter().product(), scale), s);
    let (x, w, b, g, r) = (
        t(&mut rng, &[rows, inp], 1.0),
        t(&mut rng, &[out, inp], 0.5),
        t(&mut rng, &[out], 0.5),
        t(&mut rng, &[out], 1.0),
        t(&mut rng, &[rows, out], 1.0),
    );
    let spec = MatmulSpec {
        trans_b: true,
        bias: Some(&b),
        ..Default::default()
    };
    let lin = matmul_spec(&x, &w, spec).unwrap();
    let bits = |t: &ntr::Tensor| t.to_vec().iter().map(|v| v.to_bits()).collect::<Vec<u32>>();
    let (y, pre) = linear_gelu(&x, &w, Some(&b), true).unwrap();
    assert_eq!(bits(&pre.unwrap()), bits(&lin), "pre-activation");
    assert_eq!(bits(&y), bits(&ew::gelu(&lin).unwrap()), "gelu");
    let y = linear_scale_residual(&x, &w, Some(&b), &g, &r).unwrap();
    let sep = ew::add(&r, &tokens::layer_scale(&lin, &g).unwrap()).unwrap();
    assert_close("scale+residual", &download(&y), &download(&sep), 1e-6, 1e-6);
    let dy = t(&mut rng, &[rows, out], 1.0);
    let u = t(&mut rng, &[rows, inp], 2.0);
    let dx = linear_input_grad(&dy, &w, None, Some(&u)).unwrap();
    let sep = ew::gelu_backward(&u, &matmul(&dy, &w, false, false).unwrap()).unwrap();
    assert_eq!(bits(&dx), bits(&sep), "gelu gradient");
    let dx = linear_input_grad(&dy, &w, Some(&g), None).unwrap();
    let sep = matmul(&tokens::layer_scale(&dy, &g).unwrap(), &w, false, false).unwrap();
    assert_close("k-scaled", &download(&dx), &download(&sep), 1e-6, 1e-6);
}

/// `accumulate_rows` (LoRA merged into a weight's output rows): C[r0..r0+M] += A B, the other
/// rows untouched, vec4 and scalar shapes.
#[test]
fn accumulate_rows_updates_a_row_range() {
    use ntr::kernels::matmul::accumulate_rows;
    let mut rng = Rng::new(23);
    for (rows, n, m, r, row0) in [
        (384, 128, 128, 16, 256),
        (10, 6, 3, 5, 7),
        (40, 36, 9, 4, 0),
    ] {
        let c0 = rng.vec(rows * n, 1.0);
        let a = rng.vec(m * r, 1.0);
        let b = rng.vec(r * n, 1.0);
        let c = upload(&c0, &[rows, n]);
        accumulate_rows(&c, row0, &upload(&a, &[m, r]), &upload(&b, &[r, n])).unwrap();
        let ab = mm_ref(&a, &b, m, n, r, false, false);
        let mut want = c0.clone();
        for (i, v) in ab.iter().enumerate() {
            want[row0 * n + i] += v;
        }
        let what = format!("accumulate_rows {rows}x{n} rows {row0}..{}", row0 + m);
        assert_close(&what, &download(&c), &want, 1e-4, 1e-4);
    }
}
