//! softmax.wgsl: forward against an f64 reference (max-subtracted) on random rows, including
//! 1 x 1, one long row, rank 3, rows past the 65535-workgroup limit and huge logits; backward
//! against central finite differences of the reference and against its analytic gradient.
//! Tolerances: forward atol 1e-6 rtol 1e-5 (probabilities in [0, 1], f32 exp); backward
//! atol 1e-5 rtol 1e-4 vs analytic, atol 1e-4 rtol 1e-3 vs FD (eps 1e-4 in f64).
mod common;
use common::*;
use ntr::kernels::softmax::{softmax, softmax_backward};

fn softmax_ref(x: &[f64], cols: usize) -> Vec<f64> {
    let mut y = vec![0.0; x.len()];
    for (xr, yr) in x.chunks(cols).zip(y.chunks_mut(cols)) {
        let m = xr.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let s: f64 = xr.iter().map(|v| (v - m).exp()).sum();
        for (o, v) in yr.iter_mut().zip(xr) {
            *o = (v - m).exp() / s;
        }
    }
    y
}

fn softmax_grad_ref(y: &[f64], dy: &[f64], cols: usize) -> Vec<f64> {
    let mut dx = vec![0.0; y.len()];
    for ((yr, gr), dr) in y.chunks(cols).zip(dy.chunks(cols)).zip(dx.chunks_mut(cols)) {
        let dot = dot(yr, gr);
        for ((d, &yv), &g) in dr.iter_mut().zip(yr).zip(gr) {
            *d = yv * (g - dot);
        }
    }
    dx
}

#[test]
fn forward_backward_match_reference() {
    let mut rng = Rng::new(11);
    let shapes: [&[usize]; 6] = [
        &[1, 1],
        &[1, 1000],
        &[7, 3],
        &[300, 65],
        &[3, 5, 17],
        &[2, 64],
    ];
    for shape in shapes {
        let n: usize = shape.iter().product();
        let cols = *shape.last().unwrap();
        let x = rng.vec(n, 6.0);
        let g = rng.vec(n, 1.0);
        let tx = upload(&x, shape);
        let ty = softmax(&tx).unwrap();
        assert_eq!(ty.shape(), shape);
        let y = download(&ty);
        let want = softmax_ref(&x, cols);
        assert_close(&format!("softmax {shape:?}"), &y, &want, 1e-6, 1e-5);

        let dx = download(&softmax_backward(&ty, &upload(&g, shape)).unwrap());
        let analytic = softmax_grad_ref(&want, &g, cols);
        assert_close(
            &format!("softmax backward vs analytic {shape:?}"),
            &dx,
            &analytic,
            1e-5,
            1e-4,
        );
        let loss = |x: &[f64]| dot(&softmax_ref(x, cols), &g);
        let coords = sample_coords(&mut rng, n, 40);
        let fd = finite_diff(&loss, &x, 1e-4, Some(&coords));
        assert_close(
            &format!("softmax backward vs FD {shape:?}"),
            &pick(&dx, &coords),
            &pick(&fd, &coords),
            1e-4,
            1e-3,
        );
    }
}

#[test]
fn huge_logits_stay_finite() {
    let x = [1e4, -1e4, 0.0, 3e38, 3e38, -3e38];
    let y = download(&softmax(&upload(&x, &[2, 3])).unwrap());
    assert_close(
        "softmax huge",
        &y,
        &[1.0, 0.0, 0.0, 0.5, 0.5, 0.0],
        1e-7,
        0.0,
    );
}

#[test]
fn many_rows_span_two_dispatch_axes() {
    let rows = 70_000;
    let mut rng = Rng::new(5);
    let x = rng.vec(rows * 2, 3.0);
    let y = download(&softmax(&upload(&x, &[rows, 2])).unwrap());
    assert_close("softmax 70000 rows", &y, &softmax_ref(&x, 2), 1e-6, 1e-5);
}

#[test]
fn deterministic() {
    let mut rng = Rng::new(9);
    let x = upload(&rng.vec(5 * 300, 4.0), &[5, 300]);
    let a = softmax(&x).unwrap().to_vec();
    let b = softmax(&x).unwrap().to_vec();
    assert!(a.iter().zip(&b).all(|(u, v)| u.to_bits() == v.to_bits()));
}

#[test]
fn shape_errors_name_op_and_shapes() {
    let y = upload(&[0.5, 0.5, 0.2, 0.8], &[2, 2]);
    let dy = upload(&[1.0, 2.0], &[1, 2]);
    let e = softmax_backward(&y, &dy).unwrap_err().to_string();
    assert!(
        e.contains("softmax_backward") && e.contains("[1, 2]") && e.contains("[2, 2]"),
        "{e}"
    );
    let u = ntr::Tensor::from_u32(&[1, 2], &[2]).unwrap();
    let e = softmax(&u).unwrap_err().to_string();
    assert!(e.contains("softmax") && e.contains("U32"), "{e}");
}
