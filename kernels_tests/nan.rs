//! NaN in, NaN out: every forward kernel gives NaN in each output that depends on a NaN input
//! (and finite values elsewhere), as PyTorch does, so a NaN pixel or weight reaches the loss
//! and the step is flagged by its loss, not only by its gradient. A `max` or `min` on the GPU
//! returns the other operand when one is NaN (IEEE maxNum; WGSL leaves it open), and a
//! `select` drops it; the kernels that reduce with them (softmax and attention row maxima,
//! ReLU, the sigmoid's clamp, dropout's zeros) say so explicitly.
//! Shapes: odd sizes (scalar paths) and multiples of 4 (vec4 paths); attention through both
//! implementations (Tk = 5: fused; Tk = 8, Dh = 4: the scores path CPU adapters use).
mod common;
use common::Rng;
use ntr::kernels::{
    attention, dropout, elementwise as ew, layernorm, loss, matmul, patch_embed as pe, reduce,
    softmax, tokens,
};
use ntr::Tensor;

const NAN: f32 = f32::NAN;

fn rand(rng: &mut Rng, n: usize) -> Vec<f32> {
    common::to_f32(&rng.vec(n, 1.0))
}

fn up(x: &[f32], shape: &[usize]) -> Tensor {
    Tensor::from_slice(x, shape).unwrap()
}

/// `got[i]` is NaN exactly where `nan(i)`, finite elsewhere.
#[track_caller]
fn check(what: &str, got: &[f32], nan: impl Fn(usize) -> bool) {
    for (i, v) in got.iter().enumerate() {
        if nan(i) {
            assert!(v.is_nan(), "{what}: element {i} is {v}, should be NaN");
        } else {
            assert!(
                v.is_finite(),
                "{what}: element {i} is {v}, should be finite"
            );
        }
    }
}

#[test]
fn elementwise_kernels_propagate_nan() {
    let mut rng = Rng::new(1);
    for n in [37usize, 64] {
        let mut x = rand(&mut rng, n);
        let bad = [3usize, n - 1];
        for &i in &bad {
            x[i] = NAN;
        }
        let t = up(&x, &[n]);
        let is_bad = |i: usize| bad.contains(&i);
        check("gelu", &ew::gelu(&t).unwrap().to_vec(), is_bad);
        check("relu", &ew::relu(&t).unwrap().to_vec(), is_bad);
        check("sigmoid", &ew::sigmoid(&t).unwrap().to_vec(), is_bad);
        check("scale", &ew::scale(&t, 0.5).unwrap().to_vec(), is_bad);
        let other = up(&rand(&mut rng, n), &[n]);
        check("add", &ew::add(&other, &t).unwrap().to_vec(), is_bad);
        // dropout: a dropped NaN stays NaN (x * 0), as in PyTorch
        check(
            "dropout",
            &dropout::dropout(&t, 0.5, 7, 3).unwrap().to_vec(),
            is_bad,
        );
        let gamma = up(&rand(&mut rng, n), &[n]);
        check(
            "layer_scale",
            &tokens::layer_scale(&t, &gamma).unwrap().to_vec(),
            is_bad,
        );
    }
}

#[test]
fn matmul_propagates_nan() {
    let mut rng = Rng::new(2);
    for (m, k, n) in [(9usize, 13usize, 11usize), (32, 32, 32)] {
        for trans_b in [false, true] {
            // NaN in A[2, 4]: row 2 of C; NaN in B[3, 5] (logical): column 5 of C.
            let mut a = rand(&mut rng, m * k);
            a[2 * k + 4] = NAN;
            let mut b = rand(&mut rng, k * n);
            let (bi, bshape) = if trans_b {
                (5 * k + 3, [n, k])
            } else {
                (3 * n + 5, [k, n])
            };
            b[bi] = NAN;
            let c = matmul::matmul(&up(&a, &[m, k]), &up(&b, &bshape), false, trans_b).unwrap();
            check(
                &format!("matmul {m}x{k}x{n} trans_b {trans_b}"),
                &c.to_vec(),
                |i| i / n == 2 || i % n == 5,
            );
        }
    }
}

#[test]
fn row_kernels_propagate_nan() {
    let mut rng = Rng::new(3);
    for cols in [7usize, 16] {
        let rows = 4;
        let mut x = rand(&mut rng, rows * cols);
        x[cols + 2] = NAN; // row 1
        let t = up(&x, &[rows, cols]);
        let row1 = |i: usize| i / cols == 1;
        check(
            &format!("softmax {cols}"),
            &softmax::softmax(&t).unwrap().to_vec(),
            row1,
        );
        let (g, b) = (
            up(&rand(&mut rng, cols), &[cols]),
            up(&rand(&mut rng, cols), &[cols]),
        );
        let (y, _) = layernorm::layernorm(&t, &g, &b, 1e-6).unwrap();
        check(&format!("layernorm {cols}"), &y.to_vec(), row1);
        check("sum_rows", &reduce::sum_rows(&t).unwrap().to_vec(), |i| {
            i == 1
        });
        check("sum_cols", &reduce::sum_cols(&t).unwrap().to_vec(), |i| {
            i == 2
        });
        check("sum", &reduce::sum(&t).unwrap().to_vec(), |_| true);
        check("mean", &reduce::mean(&t).unwrap().to_vec(), |_| true);
        check(
            "sum_squares",
            &reduce::sum_squares(&t).unwrap().to_vec(),
            |_| true,
        );
    }
}

#[test]
fn attention_propagates_nan_on_both_paths() {
    let mut rng = Rng::new(4);
    let (b, heads, tq) = (2usize, 2usize, 3usize);
    for (tk, dh) in [(5usize, 3usize), (8, 4)] {
        let w = heads * dh;
        let q = rand(&mut rng, b * tq * w);
        let k = rand(&mut rng, b * tk * w);
        let v = rand(&mut rng, b * tk * w);
        let what = format!("attention tk {tk} dh {dh}");
        let run = |q: &[f32], k: &[f32], v: &[f32]| {
            let (o, _) = attention::attention_forward(
                &up(q, &[b, tq, w]),
                &up(k, &[b, tk, w]),
                &up(v, &[b, tk, w]),
                heads,
                None,
                None,
            )
            .unwrap();
            o.to_vec()
        };
        // (sample, token, column) of output element i
        let at = |i: usize| (i / (tq * w), (i / w) % tq, i % w);
        // a NaN key (sample 1, key 2, head 0): every row of head 0 of sample 1
        let mut kk = k.clone();
        kk[(tk + 2) * w + 1] = NAN;
        check(&format!("{what}: key"), &run(&q, &kk, &v), |i| {
            let (s, _, c) = at(i);
            s == 1 && c / dh == 0
        });
        // a NaN value (sample 0, key 1, head 1, its dim 0): that column of every row
        let mut vv = v.clone();
        vv[w + dh] = NAN;
        check(&format!("{what}: value"), &run(&q, &k, &vv), |i| {
            let (s, _, c) = at(i);
            s == 0 && c == dh
        });
        // a NaN query (sample 0, row 1, head 1): that row of head 1
        let mut qq = q.clone();
        qq[w + dh + 1] = NAN;
        check(&format!("{what}: query"), &run(&qq, &k, &v), |i| {
            let (s, r, c) = at(i);
            s == 0 && r == 1 && c / dh == 1
        });
    }
}

#[test]
fn image_token_and_loss_kernels_propagate_nan() {
    let mut rng = Rng::new(5);
    // a NaN pixel (channel 1 of patch 1 of a 2x2 grid of 4x4 patches): that patch's token
    let (c, h, wd, p, d) = (3usize, 8usize, 8usize, 4usize, 6usize);
    let mut img = common::to_f32(&rng.vec(c * h * wd, 0.5))
        .iter()
        .map(|v| v + 0.5)
        .collect::<Vec<f32>>();
    img[h * wd + wd + 5] = NAN;
    let imgs = up(&img, &[1, c, h, wd]);
    let norm = pe::normalize_chw(&imgs, &pe::IMAGENET).unwrap();
    check("normalize_chw", &norm.to_vec(), |i| i == h * wd + wd + 5);
    let weight = up(&rand(&mut rng, d * c * p * p), &[d, c, p, p]);
    let bias = up(&rand(&mut rng, d), &[d]);
    let tok = pe::patch_embed(&norm, &weight, Some(&bias)).unwrap();
    check("patch_embed", &tok.to_vec(), |i| i / d == 1);
    let pos = up(&rand(&mut rng, 4 * d), &[4, d]);
    let y = tokens::add_pos_embed(&tok, &pos, 0).unwrap();
    check("add_pos_embed", &y.to_vec(), |i| i / d == 1);
    let extra = up(&rand(&mut rng, 2 * d), &[1, 2, d]);
    let cat = tokens::concat_tokens(&[&extra, &y]).unwrap();
    check("concat_tokens", &cat.to_vec(), |i| i / d == 3);
    let idx = Tensor::from_u32(&[1, 0], &[1, 2]).unwrap();
    let g = tokens::gather_tokens(&y, &idx).unwrap();
    check("gather_tokens", &g.to_vec(), |i| i / d == 0);
    // losses: a NaN prediction makes the loss NaN, also where its weight is 0
    let n = 10;
    let mut pred = rand(&mut rng, n);
    pred[6] = NAN;
    let (pt, tt) = (up(&pred, &[n]), up(&vec![0.25; n], &[n]));
    let mut w = vec![1.0; n];
    w[6] = 0.0;
    let wt = up(&w, &[n]);
    for weight in [None, Some(&wt)] {
        let l1 = loss::l1_loss(&pt, &tt, weight).unwrap().to_vec();
        let bce = loss::bce_with_logits(&pt, &tt, weight).unwrap().to_vec();
        assert!(
            l1[0].is_nan() && bce[0].is_nan(),
            "weight {}: l1 {l1:?} bce {bce:?}",
            weight.is_some()
        );
    }
    let props = {
        let mut x = rand(&mut rng, 2 * 3 * 4 * 3);
        x[4 * 3 + 1] = NAN; // sample 0, proposal 1
        up(&x, &[2, 3, 4, 3])
    };
    let truth = up(&rand(&mut rng, 2 * 4 * 3), &[2, 4, 3]);
    let wta = loss::wta_l1_loss(&props, &truth).unwrap();
    assert!(wta.loss.to_vec()[0].is_nan(), "wta");
}
