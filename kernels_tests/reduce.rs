//! reduce.wgsl: whole-tensor sum / mean / sum of squares, row sums and means, column sums,
//! against f64 references; determinism (bit-identical reruns); errors.
//! Tolerances: a sum of n f32 terms in a fixed tree of depth <= ~30 has error
//! <= ~30 * 6e-8 * sum|x_i|, so whole-tensor results use atol = 2e-6 * sum|x_i| (+1e-7 for
//! the mean's 1/n rounding); row/column sums use the same bound per output.
mod common;
use common::*;
use ntr::kernels::reduce;
use ntr::Tensor;

const SIZES: [usize; 9] = [1, 7, 255, 1000, 4096, 4097, 70001, 262_145, 1 << 20];

fn l1_mass(x: &[f64]) -> f64 {
    x.iter().map(|v| v.abs()).sum()
}

#[test]
fn sum_mean_sumsq_match_f64() {
    let mut rng = Rng::new(1);
    for n in SIZES {
        // offset so the sum is not near zero, where a relative check would be vacuous
        let x: Vec<f64> = rng.vec(n, 1.0).iter().map(|v| v + 0.25).collect();
        let t = upload(&x, &[n]);
        let sum: f64 = x.iter().sum();
        let sq: Vec<f64> = x.iter().map(|v| v * v).collect();
        let tol = 2e-6 * l1_mass(&x);
        let got = reduce::sum(&t).unwrap();
        assert_eq!(got.shape(), &[1]);
        assert_close(&format!("sum n={n}"), &download(&got), &[sum], tol, 0.0);
        let mean = download(&reduce::mean(&t).unwrap());
        let mtol = tol / n as f64 + 1e-7 * (sum / n as f64).abs();
        assert_close(&format!("mean n={n}"), &mean, &[sum / n as f64], mtol, 0.0);
        let ss = download(&reduce::sum_squares(&t).unwrap());
        let want: f64 = sq.iter().sum();
        assert_close(&format!("sumsq n={n}"), &ss, &[want], 2e-6 * want, 0.0);
    }
}

#[test]
fn rank_and_empty_edges() {
    // a 2-D tensor reduces over all elements
    let x = [1.0, 2.0, 3.0, 4.0, 5.0, 6.5];
    let s = reduce::sum(&upload(&x, &[2, 3])).unwrap();
    assert_eq!(download(&s), vec![21.5]);
    // an empty tensor sums to 0; its mean is an error naming the op and the shape
    let e = Tensor::zeros(&[0, 3]).unwrap();
    assert_eq!(download(&reduce::sum(&e).unwrap()), vec![0.0]);
    let msg = reduce::mean(&e).unwrap_err().to_string();
    assert!(msg.contains("mean") && msg.contains("[0, 3]"), "{msg}");
}

fn rows_ref(x: &[f64], rows: usize, cols: usize) -> Vec<f64> {
    (0..rows)
        .map(|r| x[r * cols..(r + 1) * cols].iter().sum())
        .collect()
}

fn cols_ref(x: &[f64], rows: usize, cols: usize) -> Vec<f64> {
    (0..cols)
        .map(|c| (0..rows).map(|r| x[r * cols + c]).sum())
        .collect()
}

fn row_mass(x: &[f64], rows: usize, cols: usize) -> f64 {
    let m = (0..rows).map(|r| l1_mass(&x[r * cols..(r + 1) * cols]));
    m.fold(0.0, f64::max)
}

// (rows, cols): 1 row, 1 column, narrow rows (one invocation each), wide rows (a workgroup
// each from 256 on, unless there are >= 1024 rows), tall inputs (two-pass column sums).
const SHAPES: [(usize, usize); 13] = [
    (1, 1),
    (1, 7),
    (7, 1),
    (1, 1000),
    (7, 3),
    (1000, 7),
    (3, 255),
    (3, 256),
    (5, 4097),
    (70001, 3),
    (257, 300),
    (1100, 300),
    (100_003, 1),
];

#[test]
fn row_sums_and_means_match_f64() {
    let mut rng = Rng::new(2);
    for (rows, cols) in SHAPES {
        let x = rng.vec(rows * cols, 2.0);
        let t = upload(&x, &[rows, cols]);
        let want = rows_ref(&x, rows, cols);
        let tol = 2e-6 * row_mass(&x, rows, cols) + 1e-7;
        let s = reduce::sum_rows(&t).unwrap();
        assert_eq!(s.shape(), &[rows]);
        assert_close(
            &format!("sum_rows {rows}x{cols}"),
            &download(&s),
            &want,
            tol,
            0.0,
        );
        let mean: Vec<f64> = want.iter().map(|v| v / cols as f64).collect();
        let m = download(&reduce::mean_rows(&t).unwrap());
        let mtol = tol / cols as f64 + 1e-7;
        assert_close(&format!("mean_rows {rows}x{cols}"), &m, &mean, mtol, 1e-7);
    }
    // rank 3 keeps the leading axes; rank 1 gives [1]
    let x = rng.vec(2 * 3 * 5, 1.0);
    let s = reduce::sum_rows(&upload(&x, &[2, 3, 5])).unwrap();
    assert_eq!(s.shape(), &[2, 3]);
    assert_close(
        "sum_rows rank 3",
        &download(&s),
        &rows_ref(&x, 6, 5),
        1e-6,
        0.0,
    );
    let s = reduce::sum_rows(&upload(&x, &[30])).unwrap();
    assert_eq!(s.shape(), &[1]);
}

#[test]
fn column_sums_match_f64() {
    let mut rng = Rng::new(3);
    for (rows, cols) in SHAPES {
        let x = rng.vec(rows * cols, 2.0);
        let want = cols_ref(&x, rows, cols);
        let mass = (0..cols)
            .map(|c| (0..rows).map(|r| x[r * cols + c].abs()).sum::<f64>())
            .fold(0.0, f64::max);
        let s = reduce::sum_cols(&upload(&x, &[rows, cols])).unwrap();
        assert_eq!(s.shape(), &[cols]);
        let what = format!("sum_cols {rows}x{cols}");
        assert_close(&what, &download(&s), &want, 2e-6 * mass + 1e-7, 0.0);
    }
}

#[test]
fn reductions_are_bit_identical_on_rerun() {
    let mut rng = Rng::new(4);
    let n = 1031 * 1017; // 1M+, not a multiple of the chunk
    let x = upload(&rng.vec(n, 3.0), &[n]);
    let once = |f: &dyn Fn(&Tensor) -> Tensor| -> Vec<u32> {
        f(&x).to_vec().iter().map(|v| v.to_bits()).collect()
    };
    type Op<'a> = (&'a str, &'a dyn Fn(&Tensor) -> Tensor);
    let ops: [Op; 5] = [
        ("sum", &|t| reduce::sum(t).unwrap()),
        ("sum_squares", &|t| reduce::sum_squares(t).unwrap()),
        ("sum_rows", &|t| {
            reduce::sum_rows(&t.reshape(&[1031, 1017]).unwrap()).unwrap()
        }),
        ("sum_cols", &|t| {
            reduce::sum_cols(&t.reshape(&[1031 * 339, 3]).unwrap()).unwrap()
        }),
        ("sum_cols tall", &|t| {
            reduce::sum_cols(&t.reshape(&[n, 1]).unwrap()).unwrap()
        }),
    ];
    for (name, f) in ops {
        assert_eq!(once(f), once(f), "{name} differs between two runs");
    }
}

#[test]
fn errors_name_the_op_and_shapes() {
    let u = Tensor::from_u32(&[1, 2, 3], &[3]).unwrap();
    let e = reduce::sum(&u).unwrap_err().to_string();
    assert!(e.contains("sum") && e.contains("U32"), "{e}");
    let z = Tensor::zeros(&[4, 0]).unwrap();
    let e = reduce::sum_rows(&z).unwrap_err().to_string();
    assert!(e.contains("sum_rows") && e.contains("[4, 0]"), "{e}");
    let e = reduce::sum_cols(&z).unwrap_err().to_string();
    assert!(e.contains("sum_cols") && e.contains("[4, 0]"), "{e}");
}
