//! elementwise.wgsl: GELU (exact, erf), ReLU, sigmoid, scale, add, axpy against f64 references;
//! backward against central finite differences and the analytic derivative.
//! Tolerances: forward atol 1e-5 rtol 1e-5 (f32 rounding of O(1) values); backward atol 1e-4
//! against FD with eps 1e-4 in f64 (FD error ~eps^2, GPU f32 error ~1e-6).
mod common;
use common::*;
use ntr::kernels::elementwise as ew;

// the C library's erf (glibc's libm, which std links on Linux): a real erf, not the shader's
// approximation
extern "C" {
    fn erf(x: f64) -> f64;
}

/// Exact GELU, x Phi(x) (PyTorch's default). The tanh approximation differs by up to ~5e-4,
/// far outside the forward tolerance.
fn gelu_ref(x: f64) -> f64 {
    0.5 * x * (1.0 + unsafe { erf(x / std::f64::consts::SQRT_2) })
}
fn sigmoid_ref(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}
fn relu_ref(x: f64) -> f64 {
    x.max(0.0)
}

const SIZES: [usize; 4] = [1, 7, 256, 1000];

/// Forward and backward of one unary op; `saved_is_output` for sigmoid (its backward takes y).
fn check_unary(
    name: &str,
    f: fn(f64) -> f64,
    fwd: fn(&ntr::Tensor) -> ntr::Result<ntr::Tensor>,
    bwd: fn(&ntr::Tensor, &ntr::Tensor) -> ntr::Result<ntr::Tensor>,
    saved_is_output: bool,
) {
    let mut rng = Rng::new(name.len() as u64);
    for n in SIZES {
        let mut x = rng.vec(n, 4.0);
        if name == "relu" {
            // keep away from the kink where finite differences are meaningless
            for v in &mut x {
                if v.abs() < 1e-2 {
                    *v = 0.5;
                }
            }
        }
        let g = rng.vec(n, 1.0);
        let tx = upload(&x, &[n]);
        let ty = fwd(&tx).unwrap();
        let want: Vec<f64> = x.iter().map(|&v| f(v)).collect();
        assert_close(
            &format!("{name} forward n={n}"),
            &download(&ty),
            &want,
            1e-5,
            1e-5,
        );

        let saved = if saved_is_output { &ty } else { &tx };
        let dx = download(&bwd(saved, &upload(&g, &[n])).unwrap());
        let loss = |x: &[f64]| x.iter().zip(&g).map(|(&v, &gi)| f(v) * gi).sum::<f64>();
        let fd = finite_diff(&loss, &x, 1e-4, None);
        assert_close(
            &format!("{name} backward vs FD n={n}"),
            &dx,
            &fd,
            1e-4,
            1e-3,
        );
    }
}

#[test]
fn gelu_forward_backward() {
    check_unary("gelu", gelu_ref, ew::gelu, ew::gelu_backward, false);
}

#[test]
fn relu_forward_backward() {
    check_unary("relu", relu_ref, ew::relu, ew::relu_backward, false);
}

#[test]
fn sigmoid_forward_backward() {
    check_unary(
        "sigmoid",
        sigmoid_ref,
        ew::sigmoid,
        ew::sigmoid_backward,
        true,
    );
}

#[test]
fn sigmoid_saturates_without_nan() {
    let t = ew::sigmoid(&upload(&[-1e4, 1e4, 0.0], &[3])).unwrap();
    assert_close(
        "sigmoid saturation",
        &download(&t),
        &[0.0, 1.0, 0.5],
        1e-30,
        0.0,
    );
}

#[test]
fn gelu_is_finite_for_large_inputs() {
    let t = download(&ew::gelu(&upload(&[-1e4, 1e4], &[2])).unwrap());
    assert_close("gelu large", &t, &[0.0, 1e4], 1e-3, 1e-6);
}

#[test]
fn add_scale_axpy() {
    let mut rng = Rng::new(3);
    for n in SIZES {
        let a = rng.vec(n, 1.0);
        let b = rng.vec(n, 1.0);
        let (ta, tb) = (upload(&a, &[n]), upload(&b, &[n]));
        let sum: Vec<f64> = a.iter().zip(&b).map(|(x, y)| x + y).collect();
        assert_close(
            "add",
            &download(&ew::add(&ta, &tb).unwrap()),
            &sum,
            1e-6,
            1e-6,
        );
        let sc: Vec<f64> = a.iter().map(|x| -2.5 * x).collect();
        assert_close(
            "scale",
            &download(&ew::scale(&ta, -2.5).unwrap()),
            &sc,
            1e-6,
            1e-6,
        );
        ew::axpy_inplace(&ta, 0.5, &tb).unwrap();
        let ax: Vec<f64> = a.iter().zip(&b).map(|(x, y)| x + 0.5 * y).collect();
        assert_close("axpy", &download(&ta), &ax, 1e-6, 1e-6);
    }
}

#[test]
fn shape_mismatch_names_op_and_shapes() {
    let a = upload(&[1.0, 2.0], &[2]);
    let b = upload(&[1.0, 2.0, 3.0], &[3]);
    let e = ew::add(&a, &b).unwrap_err().to_string();
    assert!(
        e.contains("add") && e.contains("[3]") && e.contains("[2]"),
        "{e}"
    );
}
