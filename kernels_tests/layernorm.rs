//! layernorm.wgsl: forward (y, mean, rstd) against an f64 reference; backward (dx, dgamma,
//! dbeta) against central finite differences and the analytic gradient.
//! Tolerances: forward atol 1e-4 (normalised values are O(1..3), f32 two-pass statistics);
//! backward atol 1e-3 / rtol 1e-3 vs FD with eps 1e-3 (rstd amplifies f32 rounding by ~1/std),
//! atol 1e-4 vs the analytic gradient.
mod common;
use common::*;
use ntr::kernels::layernorm::*;

const EPS: f64 = 1e-6;

fn ln_ref(x: &[f64], g: &[f64], b: &[f64], d: usize) -> Vec<f64> {
    let mut y = vec![0.0; x.len()];
    for (r, row) in x.chunks(d).enumerate() {
        let mean = row.iter().sum::<f64>() / d as f64;
        let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d as f64;
        let rstd = 1.0 / (var + EPS).sqrt();
        for i in 0..d {
            y[r * d + i] = (row[i] - mean) * rstd * g[i] + b[i];
        }
    }
    y
}

/// Analytic dx, dgamma, dbeta of sum(dy * LN(x)).
fn ln_grad_ref(x: &[f64], g: &[f64], dy: &[f64], d: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (mut dx, mut dg, mut db) = (vec![0.0; x.len()], vec![0.0; d], vec![0.0; d]);
    for (r, row) in x.chunks(d).enumerate() {
        let mean = row.iter().sum::<f64>() / d as f64;
        let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d as f64;
        let rstd = 1.0 / (var + EPS).sqrt();
        let xhat: Vec<f64> = row.iter().map(|v| (v - mean) * rstd).collect();
        let gy: Vec<f64> = (0..d).map(|i| dy[r * d + i] * g[i]).collect();
        let m1 = gy.iter().sum::<f64>() / d as f64;
        let m2 = gy.iter().zip(&xhat).map(|(a, b)| a * b).sum::<f64>() / d as f64;
        for i in 0..d {
            dx[r * d + i] = rstd * (gy[i] - m1 - xhat[i] * m2);
            dg[i] += dy[r * d + i] * xhat[i];
            db[i] += dy[r * d + i];
        }
    }
    (dx, dg, db)
}

#[test]
fn forward_matches_reference() {
    let mut rng = Rng::new(10);
    // d past 64 quads (or elements) gives each lane of a row's workgroup several
    for &(rows, d) in &[
        (1, 1),
        (1, 7),
        (3, 384),
        (65, 33),
        (600, 8),
        (2, 600),
        (3, 301),
    ] {
        let x: Vec<f64> = rng.vec(rows * d, 2.0).iter().map(|v| v + 0.5).collect();
        let g = rng.vec(d, 1.0);
        let b = rng.vec(d, 1.0);
        let (y, saved) = layernorm(
            &upload(&x, &[rows, d]),
            &upload(&g, &[d]),
            &upload(&b, &[d]),
            EPS as f32,
        )
        .unwrap();
        let what = format!("layernorm rows={rows} d={d}");
        assert_close(&what, &download(&y), &ln_ref(&x, &g, &b, d), 1e-4, 1e-4);
        let means: Vec<f64> = x
            .chunks(d)
            .map(|r| r.iter().sum::<f64>() / d as f64)
            .collect();
        assert_close("saved mean", &download(&saved.mean), &means, 1e-5, 1e-5);
    }
}

#[test]
fn backward_matches_fd_and_analytic() {
    let mut rng = Rng::new(11);
    // rows > 256 exercises more than one chunk of the parameter-gradient reduction
    // (and d past 64 quads or elements, for the GPU tuning's workgroup per row)
    // (300, 68): the quads kernel over two chunks and two workgroups of quads
    for &(rows, d) in &[
        (1, 5),
        (4, 16),
        (3, 40),
        (300, 3),
        (300, 68),
        (2, 520),
        (2, 131),
    ] {
        let x = rng.vec(rows * d, 2.0);
        let g = rng.vec(d, 1.0);
        let b = rng.vec(d, 1.0);
        let dy = rng.vec(rows * d, 1.0);
        let (tx, tg, tdy) = (
            upload(&x, &[rows, d]),
            upload(&g, &[d]),
            upload(&dy, &[rows, d]),
        );
        let (_, saved) = layernorm(&tx, &tg, &upload(&b, &[d]), EPS as f32).unwrap();
        let dx = download(&layernorm_backward_input(&tx, &tg, &saved, &tdy).unwrap());
        let (dg, db) = layernorm_backward_params(&tx, &saved, &tdy, None).unwrap();
        let (dg, db) = (download(&dg), download(&db));
        let (ax, ag, ab) = ln_grad_ref(&x, &g, &dy, d);
        let what = format!("rows={rows} d={d}");
        assert_close(&format!("dx analytic {what}"), &dx, &ax, 1e-4, 1e-3);
        assert_close(&format!("dgamma analytic {what}"), &dg, &ag, 1e-4, 1e-4);
        assert_close(&format!("dbeta analytic {what}"), &db, &ab, 1e-4, 1e-4);
        let coords = sample_coords(&mut rng, x.len(), 40);
        let fx = finite_diff(
            &|v: &[f64]| dot(&ln_ref(v, &g, &b, d), &dy),
            &x,
            1e-3,
            Some(&coords),
        );
        assert_close(
            &format!("dx FD {what}"),
            &pick(&dx, &coords),
            &pick(&fx, &coords),
            1e-3,
            1e-3,
        );
        let fg = finite_diff(&|v: &[f64]| dot(&ln_ref(&x, v, &b, d), &dy), &g, 1e-3, None);
        let fb = finite_diff(&|v: &[f64]| dot(&ln_ref(&x, &g, v, d), &dy), &b, 1e-3, None);
        assert_close(&format!("dgamma FD {what}"), &dg, &fg, 1e-3, 1e-3);
        assert_close(&format!("dbeta FD {what}"), &db, &fb, 1e-3, 1e-3);
    }
}

#[test]
fn parameter_gradients_accumulate() {
    let (rows, d) = (5, 4);
    let mut rng = Rng::new(12);
    let x = rng.vec(rows * d, 1.0);
    let dy = rng.vec(rows * d, 1.0);
    let (tx, tdy) = (upload(&x, &[rows, d]), upload(&dy, &[rows, d]));
    let (_, saved) = layernorm(
        &tx,
        &upload(&[1.0; 4], &[d]),
        &upload(&[0.0; 4], &[d]),
        1e-6,
    )
    .unwrap();
    let (g1, b1) = layernorm_backward_params(&tx, &saved, &tdy, None).unwrap();
    let (once_g, once_b) = (download(&g1), download(&b1));
    layernorm_backward_params(&tx, &saved, &tdy, Some((&g1, &b1))).unwrap();
    let twice: Vec<f64> = once_g.iter().map(|v| 2.0 * v).collect();
    assert_close("dgamma accumulated", &download(&g1), &twice, 1e-6, 1e-6);
    let twice: Vec<f64> = once_b.iter().map(|v| 2.0 * v).collect();
    assert_close("dbeta accumulated", &download(&b1), &twice, 1e-6, 1e-6);
}

#[test]
fn shape_errors_name_op_and_shapes() {
    let x = upload(&[0.0; 6], &[2, 3]);
    let e = layernorm(&x, &upload(&[0.0; 2], &[2]), &upload(&[0.0; 3], &[3]), 1e-6)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("layernorm") && e.contains("gamma") && e.contains("[2]") && e.contains("[3]"),
        "{e}"
    );
}
