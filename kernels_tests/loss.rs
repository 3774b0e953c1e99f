//! loss.wgsl: L1, BCE-with-logits (optionally weighted: sum w term / sum w) and
//! winner-takes-all min-L1, forward
//! against f64 references and backward against the references' analytic gradients and
//! central finite differences (eps 1e-4, f64) of the reference losses.
//! Tolerances: forward atol 1e-7 + rtol 1e-5 (fixed-order f32 sum of O(1) terms, error
//! ~2e-6 relative); analytic gradients rtol 1e-5 + atol 3e-7 / n (a few f32 roundings of
//! dloss * w * s / n, plus f32 sigmoid's ~1e-7 absolute error in sigmoid(x) - t);
//! finite differences rtol 1e-4 + atol 1e-6 / n (the losses are piecewise linear or smooth,
//! so FD error is f64 rounding; gradients are O(1/n)). Non-differentiable points are kept away
//! (|pred - target| >= 1e-3, a clear WTA winner).
mod common;
use common::*;
use ntr::kernels::loss;
use ntr::Tensor;

const SIZES: [usize; 6] = [1, 7, 255, 1000, 4097, 70001];
const DLOSS: f64 = 0.7;

fn scalar(v: f64) -> Tensor {
    upload(&[v], &[1])
}

/// Shapes to test: 1-D sizes plus 2-D shapes that are not multiples of the workgroup.
fn shapes() -> Vec<Vec<usize>> {
    let mut s: Vec<Vec<usize>> = SIZES.iter().map(|&n| vec![n]).collect();
    s.push(vec![13, 37]);
    s.push(vec![1, 300]);
    s.push(vec![300, 1]);
    s
}

/// The mean's divisor: n, or the weight sum of a weighted mean.
fn divisor(n: usize, w: Option<&[f64]>) -> f64 {
    w.map_or(n as f64, |w| w.iter().sum())
}

fn l1_ref(p: &[f64], t: &[f64], w: Option<&[f64]>) -> f64 {
    let wi = |i: usize| w.map_or(1.0, |w| w[i]);
    (0..p.len())
        .map(|i| wi(i) * (p[i] - t[i]).abs())
        .sum::<f64>()
        / divisor(p.len(), w)
}

fn bce_term(x: f64, t: f64) -> f64 {
    x.max(0.0) - x * t + (-x.abs()).exp().ln_1p()
}

fn bce_ref(x: &[f64], t: &[f64], w: Option<&[f64]>) -> f64 {
    let wi = |i: usize| w.map_or(1.0, |w| w[i]);
    (0..x.len())
        .map(|i| wi(i) * bce_term(x[i], t[i]))
        .sum::<f64>()
        / divisor(x.len(), w)
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Targets at least 1e-3 away from pred, so L1 is differentiable under FD with eps 1e-4.
fn l1_inputs(rng: &mut Rng, n: usize) -> (Vec<f64>, Vec<f64>) {
    let p = rng.vec(n, 2.0);
    let t: Vec<f64> = p
        .iter()
        .map(|&v| {
            let d = rng.uniform();
            let d = if d.abs() < 1e-2 { 0.5 } else { d };
            (v + d) as f32 as f64
        })
        .collect();
    (p, t)
}

/// Weights in [0, 2), rounded to f32.
fn weights(rng: &mut Rng, n: usize) -> Vec<f64> {
    rng.vec(n, 1.0).iter().map(|v| v + 1.0).collect()
}

type LossFwd = fn(&Tensor, &Tensor, Option<&Tensor>) -> ntr::Result<Tensor>;
type LossBwd = fn(&Tensor, &Tensor, Option<&Tensor>, &Tensor) -> ntr::Result<Tensor>;
type RefLoss = fn(&[f64], &[f64], Option<&[f64]>) -> f64;
/// Random (pred, target) of n elements.
type Inputs = fn(&mut Rng, usize) -> (Vec<f64>, Vec<f64>);

/// Forward, analytic and FD checks of one elementwise loss on every shape, with and without
/// weights. `analytic(p, t)` is d term / d p for one element.
fn check_elementwise(
    name: &str,
    fwd: LossFwd,
    bwd: LossBwd,
    reference: RefLoss,
    analytic: fn(f64, f64) -> f64,
    inputs: Inputs,
) {
    let mut rng = Rng::new(name.len() as u64 + 10);
    for shape in shapes() {
        let n: usize = shape.iter().product();
        for weighted in [false, true] {
            let what = format!("{name} {shape:?} weighted={weighted}");
            let (p, t) = inputs(&mut rng, n);
            let w = weighted.then(|| weights(&mut rng, n));
            let (tp, tt) = (upload(&p, &shape), upload(&t, &shape));
            let tw = w.as_ref().map(|w| upload(w, &shape));

            let got = fwd(&tp, &tt, tw.as_ref()).unwrap();
            assert_eq!(got.shape(), &[1]);
            let want = reference(&p, &t, w.as_deref());
            assert_close(
                &format!("{what} forward"),
                &download(&got),
                &[want],
                1e-7,
                1e-5,
            );

            let dp = download(&bwd(&tp, &tt, tw.as_ref(), &scalar(DLOSS)).unwrap());
            let div = divisor(n, w.as_deref());
            let exact: Vec<f64> = (0..n)
                .map(|i| {
                    let wi = w.as_ref().map_or(1.0, |w| w[i]);
                    DLOSS * wi * analytic(p[i], t[i]) / div
                })
                .collect();
            let what_a = format!("{what} backward vs analytic");
            assert_close(&what_a, &dp, &exact, 3e-7 / n as f64, 1e-5);

            let coords = sample_coords(&mut rng, n, 40);
            let f = |x: &[f64]| DLOSS * reference(x, &t, w.as_deref());
            let fd = finite_diff(&f, &p, 1e-4, Some(&coords));
            let what = format!("{what} backward vs FD");
            assert_close(
                &what,
                &pick(&dp, &coords),
                &pick(&fd, &coords),
                1e-6 / n as f64,
                1e-4,
            );
        }
    }
}

fn sign(d: f64) -> f64 {
    if d > 0.0 {
        1.0
    } else if d < 0.0 {
        -1.0
    } else {
        0.0
    }
}

#[test]
fn l1_forward_backward() {
    check_elementwise(
        "l1",
        loss::l1_loss,
        loss::l1_loss_backward,
        l1_ref,
        |p, t| sign(p - t),
        l1_inputs,
    );
}

#[test]
fn l1_gradient_is_zero_where_pred_equals_target() {
    let p = [0.5, -1.0, 2.0, 3.0];
    let t = [0.5, -1.0, 1.0, 3.0];
    let (tp, tt) = (upload(&p, &[4]), upload(&t, &[4]));
    let g = download(&loss::l1_loss_backward(&tp, &tt, None, &scalar(1.0)).unwrap());
    assert_eq!(g, vec![0.0, 0.0, 0.25, 0.0]);
    assert_eq!(
        download(&loss::l1_loss(&tp, &tt, None).unwrap()),
        vec![0.25]
    );
}

/// A weighted mean divides by the weight sum: elements of weight 0 are left out (they do not
/// lower the loss), weights scaled by a constant give the same mean, and with every weight 0
/// the loss and its gradient are 0.
#[test]
fn weighted_means_divide_by_the_weight_sum() {
    type Pair = (LossFwd, LossBwd);
    let l1: Pair = (loss::l1_loss, loss::l1_loss_backward);
    let bce: Pair = (loss::bce_with_logits, loss::bce_with_logits_backward);
    let mut rng = Rng::new(99);
    for (name, (fwd, bwd)) in [("l1", l1), ("bce", bce)] {
        for n in [10usize, 9000] {
            let (p, t) = bce_inputs(&mut rng, n);
            let keep = |i: usize| i % 3 != 1;
            let kept: Vec<usize> = (0..n).filter(|&i| keep(i)).collect();
            let sub = |v: &[f64]| kept.iter().map(|&i| v[i]).collect::<Vec<f64>>();
            let (ps, ts) = (sub(&p), sub(&t));
            let subset =
                download(&fwd(&upload(&ps, &[ps.len()]), &upload(&ts, &[ts.len()]), None).unwrap());
            let (tp, tt) = (upload(&p, &[n]), upload(&t, &[n]));
            for c in [1.0, 6.0, 0.25] {
                let w: Vec<f64> = (0..n).map(|i| if keep(i) { c } else { 0.0 }).collect();
                let tw = upload(&w, &[n]);
                let what = format!("{name} n {n} weights {c} / 0");
                let got = download(&fwd(&tp, &tt, Some(&tw)).unwrap());
                assert_close(&what, &got, &subset, 1e-7, 1e-5);
                let g = download(&bwd(&tp, &tt, Some(&tw), &scalar(DLOSS)).unwrap());
                let gs = download(
                    &bwd(
                        &upload(&ps, &[ps.len()]),
                        &upload(&ts, &[ts.len()]),
                        None,
                        &scalar(DLOSS),
                    )
                    .unwrap(),
                );
                assert_close(&format!("{what} grad (kept)"), &sub(&g), &gs, 1e-9, 1e-5);
                assert!(
                    (0..n).filter(|&i| !keep(i)).all(|i| g[i] == 0.0),
                    "{what}: an element of weight 0 got a gradient"
                );
            }
            let zero = upload(&vec![0.0; n], &[n]);
            assert_eq!(download(&fwd(&tp, &tt, Some(&zero)).unwrap()), [0.0]);
            let g = download(&bwd(&tp, &tt, Some(&zero), &scalar(DLOSS)).unwrap());
            assert!(g.iter().all(|&v| v == 0.0), "{name}: every weight 0");
        }
    }
}

fn bce_inputs(rng: &mut Rng, n: usize) -> (Vec<f64>, Vec<f64>) {
    let x = rng.vec(n, 6.0);
    // soft targets in [0, 1], with exact 0 and 1 mixed in
    let t = (0..n)
        .map(|i| match i % 5 {
            0 => 0.0,
            1 => 1.0,
            _ => (0.5 + 0.5 * rng.uniform()) as f32 as f64,
        })
        .collect();
    (x, t)
}

#[test]
fn bce_forward_backward() {
    check_elementwise(
        "bce",
        loss::bce_with_logits,
        loss::bce_with_logits_backward,
        bce_ref,
        |x, t| sigmoid(x) - t,
        bce_inputs,
    );
}

#[test]
fn bce_is_stable_for_huge_logits() {
    let x = [1e4, -1e4, 1e4, -1e4, 1e4, 100.0, -100.0, 20.0, -20.0, 0.0];
    let t = [1.0, 0.0, 0.0, 1.0, 0.3, 1.0, 0.0, 1.0, 0.0, 0.5];
    let t: Vec<f64> = t.iter().map(|&v: &f64| v as f32 as f64).collect();
    let n = x.len();
    for i in 0..n {
        let (tx, tt) = (upload(&x[i..=i], &[1]), upload(&t[i..=i], &[1]));
        let l = download(&loss::bce_with_logits(&tx, &tt, None).unwrap());
        let want = bce_term(x[i], t[i]);
        // relative for the big terms, absolute 1e-12 where the exact loss is ~exp(-20)
        assert_close(
            &format!("bce x={} t={}", x[i], t[i]),
            &l,
            &[want],
            1e-12,
            1e-6,
        );
        let g = download(&loss::bce_with_logits_backward(&tx, &tt, None, &scalar(1.0)).unwrap());
        let want = sigmoid(x[i]) - t[i];
        assert_close(&format!("bce grad x={}", x[i]), &g, &[want], 1e-7, 1e-6);
    }
}

// ---- winner-takes-all ----

struct Wta {
    b: usize,
    m: usize,
    tc: usize,
    pred: Vec<f64>,
    target: Vec<f64>,
}

impl Wta {
    fn mode_loss(&self, pred: &[f64], b: usize, m: usize) -> f64 {
        let p = &pred[(b * self.m + m) * self.tc..][..self.tc];
        let t = &self.target[b * self.tc..][..self.tc];
        p.iter().zip(t).map(|(x, y)| (x - y).abs()).sum::<f64>() / self.tc as f64
    }
    /// (winner, min loss) per sample; lowest index on ties.
    fn winners(&self, pred: &[f64]) -> Vec<(usize, f64)> {
        (0..self.b)
            .map(|b| {
                let mut best = (0, self.mode_loss(pred, b, 0));
                for m in 1..self.m {
                    let l = self.mode_loss(pred, b, m);
                    if l < best.1 {
                        best = (m, l);
                    }
                }
                best
            })
            .collect()
    }
    fn loss(&self, pred: &[f64]) -> f64 {
        self.winners(pred).iter().map(|w| w.1).sum::<f64>() / self.b as f64
    }
    fn upload(&self, t: usize, c: usize) -> (Tensor, Tensor) {
        (
            upload(&self.pred, &[self.b, self.m, t, c]),
            upload(&self.target, &[self.b, t, c]),
        )
    }
}

/// One proposal per sample within 0.05 of the target (elementwise, >= 1e-2 away), the others
/// at least 0.5 away on average: the winner is clear and FD well defined.
fn wta_case(rng: &mut Rng, b: usize, m: usize, tc: usize) -> (Wta, Vec<usize>) {
    let target = rng.vec(b * tc, 3.0);
    let chosen: Vec<usize> = (0..b).map(|_| rng.below(m)).collect();
    let mut pred = vec![0.0; b * m * tc];
    for bi in 0..b {
        for mi in 0..m {
            for k in 0..tc {
                let u = rng.uniform();
                let d = if mi == chosen[bi] {
                    u.signum() * (0.01 + 0.04 * u.abs())
                } else {
                    u.signum() * (0.5 + u.abs())
                };
                pred[(bi * m + mi) * tc + k] = (target[bi * tc + k] + d) as f32 as f64;
            }
        }
    }
    (
        Wta {
            b,
            m,
            tc,
            pred,
            target,
        },
        chosen,
    )
}

#[test]
fn wta_forward_backward() {
    let mut rng = Rng::new(77);
    // (B, M, T, C): the planner's 64 x 64 x 8 x 3, modes beyond one workgroup, edges
    let cases = [
        (1, 1, 1, 1),
        (1, 64, 8, 3),
        (3, 5, 8, 3),
        (64, 64, 8, 3),
        (2, 65, 8, 3),
        (7, 130, 2, 5),
        (1, 3, 1, 1),
    ];
    for (b, m, t, c) in cases {
        let what = format!("wta B={b} M={m} T={t} C={c}");
        let (w, chosen) = wta_case(&mut rng, b, m, t * c);
        let (tp, tt) = w.upload(t, c);
        let out = loss::wta_l1_loss(&tp, &tt).unwrap();
        let want = w.winners(&w.pred);
        let win: Vec<usize> = want.iter().map(|x| x.0).collect();
        assert_eq!(win, chosen, "{what}: reference winners");
        let got: Vec<usize> = out.winner.to_u32().iter().map(|&v| v as usize).collect();
        assert_eq!(got, win, "{what}: winners");
        let mins: Vec<f64> = want.iter().map(|x| x.1).collect();
        assert_close(
            &format!("{what} per sample"),
            &download(&out.per_sample),
            &mins,
            1e-7,
            1e-5,
        );
        assert_close(
            &format!("{what} loss"),
            &download(&out.loss),
            &[w.loss(&w.pred)],
            1e-7,
            1e-5,
        );

        let g =
            download(&loss::wta_l1_loss_backward(&tp, &tt, &out.winner, &scalar(DLOSS)).unwrap());
        let tc = t * c;
        let exact: Vec<f64> = (0..w.pred.len())
            .map(|i| {
                let (bi, mi, k) = (i / (m * tc), (i / tc) % m, i % tc);
                if mi != win[bi] {
                    return 0.0;
                }
                DLOSS * sign(w.pred[i] - w.target[bi * tc + k]) / (b * tc) as f64
            })
            .collect();
        assert_close(
            &format!("{what} backward vs analytic"),
            &g,
            &exact,
            0.0,
            1e-5,
        );
        // FD at random coordinates plus every element of the first sample's winner
        let mut coords = sample_coords(&mut rng, w.pred.len(), 40);
        coords.extend((0..tc).map(|k| win[0] * tc + k));
        let f = |x: &[f64]| DLOSS * w.loss(x);
        let fd = finite_diff(&f, &w.pred, 1e-4, Some(&coords));
        let what = format!("{what} backward vs FD");
        let atol = 1e-6 / (b * tc) as f64;
        assert_close(&what, &pick(&g, &coords), &pick(&fd, &coords), atol, 1e-4);
    }
}

#[test]
fn wta_ties_go_to_the_lowest_index() {
    let mut rng = Rng::new(5);
    let (b, m, t, c) = (3, 64, 8, 3);
    let tc = t * c;
    let (mut w, chosen) = wta_case(&mut rng, b, m, tc);
    // sample 0: copy its winner to a lower and a higher mode: the lowest copy wins
    // sample 1: every mode identical: mode 0 wins
    // sample 2: winner copied to mode 63 only: the original (lower) wins
    let copy = |w: &mut Wta, b: usize, from: usize, to: usize| {
        for k in 0..tc {
            w.pred[(b * m + to) * tc + k] = w.pred[(b * m + from) * tc + k];
        }
    };
    let lo = if chosen[0] == 0 { 0 } else { chosen[0] / 2 };
    copy(&mut w, 0, chosen[0], lo);
    copy(&mut w, 0, chosen[0], 63.max(chosen[0]));
    for mi in 0..m {
        copy(&mut w, 1, chosen[1], mi);
    }
    let c2 = chosen[2].min(62);
    copy(&mut w, 2, chosen[2], c2);
    copy(&mut w, 2, c2, 63);
    let expect = [lo.min(chosen[0]), 0, c2];
    let (tp, tt) = w.upload(t, c);
    let out = loss::wta_l1_loss(&tp, &tt).unwrap();
    let got: Vec<usize> = out.winner.to_u32().iter().map(|&v| v as usize).collect();
    assert_eq!(got, expect);
    let g = download(&loss::wta_l1_loss_backward(&tp, &tt, &out.winner, &scalar(1.0)).unwrap());
    for bi in 0..b {
        for mi in 0..m {
            let nonzero = (0..tc).any(|k| g[(bi * m + mi) * tc + k] != 0.0);
            assert_eq!(
                nonzero,
                mi == expect[bi],
                "sample {bi} mode {mi}: gradient only to the winner"
            );
        }
    }
}

#[test]
fn wta_non_finite_proposal_poisons_its_sample() {
    let mut rng = Rng::new(6);
    let (b, m, t, c) = (3, 8, 2, 3);
    let (mut w, _) = wta_case(&mut rng, b, m, t * c);
    w.pred[(m + 5) * t * c + 2] = f64::NAN; // sample 1, a losing mode
    w.pred[(2 * m + 1) * t * c] = f64::INFINITY; // sample 2
    let (tp, tt) = w.upload(t, c);
    let out = loss::wta_l1_loss(&tp, &tt).unwrap();
    let per = download(&out.per_sample);
    assert!(per[0].is_finite(), "sample 0 is clean: {per:?}");
    assert!(per[1].is_nan() && per[2].is_nan(), "{per:?}");
    assert!(out.loss.item().is_nan());
}

#[test]
fn errors_name_the_op_and_shapes() {
    let a = Tensor::zeros(&[2, 3]).unwrap();
    let b = Tensor::zeros(&[3, 2]).unwrap();
    let e = loss::l1_loss(&a, &b, None).unwrap_err().to_string();
    assert!(
        e.contains("l1_loss") && e.contains("[3, 2]") && e.contains("[2, 3]"),
        "{e}"
    );
    let e = loss::bce_with_logits(&a, &a, Some(&b))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("bce_with_logits") && e.contains("weight") && e.contains("[3, 2]"),
        "{e}"
    );
    let e = loss::l1_loss_backward(&a, &a, None, &a)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("l1_loss_backward") && e.contains("[2, 3]") && e.contains("[1]"),
        "{e}"
    );
    let e = loss::l1_loss(
        &Tensor::zeros(&[0]).unwrap(),
        &Tensor::zeros(&[0]).unwrap(),
        None,
    )
    .unwrap_err();
    assert!(e.to_string().contains("empty"), "{e}");

    let pred = Tensor::zeros(&[2, 4, 8, 3]).unwrap();
    let e = loss::wta_l1_loss(&pred, &Tensor::zeros(&[2, 8, 2]).unwrap())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("wta_l1_loss") && e.contains("[2, 8, 2]") && e.contains("[2, 8, 3]"),
        "{e}"
    );
    let e = loss::wta_l1_loss(
        &Tensor::zeros(&[2, 8, 3]).unwrap(),
        &Tensor::zeros(&[2, 8, 3]).unwrap(),
    );
    let e = e.unwrap_err().to_string();
    assert!(e.contains("[B, M, T, C]") && e.contains("[2, 8, 3]"), "{e}");
    let target = Tensor::zeros(&[2, 8, 3]).unwrap();
    let bad_winner = Tensor::zeros(&[2]).unwrap(); // f32, not u32
    let e = loss::wta_l1_loss_backward(&pred, &target, &bad_winner, &scalar(1.0)).unwrap_err();
    assert!(e.to_string().contains("winner"), "{e}");
    let winner = Tensor::from_u32(&[0, 0, 0], &[3]).unwrap();
    let e = loss::wta_l1_loss_backward(&pred, &target, &winner, &scalar(1.0)).unwrap_err();
    assert!(
        e.to_string().contains("[3]") && e.to_string().contains("[2]"),
        "{e}"
    );
}

/// -mean_b sum_m y log softmax(x)_m in f64 (the imitation head's loss).
fn xent_ref(x: &[f64], y: &[f64], b: usize, m: usize) -> f64 {
    let mut total = 0.0;
    for r in 0..b {
        let (xr, yr) = (&x[r * m..(r + 1) * m], &y[r * m..(r + 1) * m]);
        let mx = xr.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let lse = mx + xr.iter().map(|v| (v - mx).exp()).sum::<f64>().ln();
        total += xr.iter().zip(yr).map(|(v, t)| t * (lse - v)).sum::<f64>();
    }
    total / b as f64
}

/// Rows of soft targets (a softmax, so each row sums to 1, with one row of an unnormalised
/// sum to check the general gradient sum_m y_m softmax - y).
fn xent_inputs(rng: &mut Rng, b: usize, m: usize) -> (Vec<f64>, Vec<f64>) {
    let x = rng.vec(b * m, 4.0);
    let mut y = vec![0.0; b * m];
    for r in 0..b {
        let z = rng.vec(m, 3.0);
        let s: f64 = z.iter().map(|v| v.exp()).sum();
        let norm = if r == 1 { 0.5 * s } else { s };
        for k in 0..m {
            y[r * m + k] = (z[k].exp() / norm) as f32 as f64;
        }
    }
    (x, y)
}

/// Softmax cross-entropy forward against the f64 reference and backward against central
/// finite differences (eps 1e-4) of it, on row counts and widths that are not multiples of
/// the workgroup (1 x 1 up to 300 x 64), and huge logits without overflow.
/// Tolerances: forward atol 1e-6 + rtol 1e-5 (f32 exp/log over a row of O(1) terms);
/// gradient atol 1e-6 / B + rtol 1e-4.
#[test]
fn softmax_xent_forward_backward() {
    let mut rng = Rng::new(41);
    for (b, m) in [(1, 1), (1, 32), (3, 7), (8, 32), (300, 64), (2, 257)] {
        let (x, y) = xent_inputs(&mut rng, b, m);
        let (tx, ty) = (upload(&x, &[b, m]), upload(&y, &[b, m]));
        let what = format!("xent {b}x{m}");
        let got = download(&loss::softmax_xent(&tx, &ty).unwrap());
        assert_close(&what, &got, &[xent_ref(&x, &y, b, m)], 1e-6, 1e-5);
        let g = download(&loss::softmax_xent_backward(&tx, &ty, &scalar(DLOSS)).unwrap());
        let eps = 1e-4;
        let fd: Vec<f64> = (0..b * m)
            .map(|i| {
                let at = |d: f64| {
                    let mut v = x.clone();
                    v[i] += d;
                    xent_ref(&v, &y, b, m)
                };
                DLOSS * (at(eps) - at(-eps)) / (2.0 * eps)
            })
            .collect();
        assert_close(&format!("{what} grad"), &g, &fd, 1e-6 / b as f64, 1e-4);
    }
    // logits of 1e4: the max is subtracted before exp
    let (x, y) = ([1e4, -1e4, 0.0, 1e4], [0.5, 0.5, 0.0, 0.0]);
    let (tx, ty) = (upload(&x, &[1, 4]), upload(&y, &[1, 4]));
    let got = download(&loss::softmax_xent(&tx, &ty).unwrap());
    assert_close("xent huge", &got, &[xent_ref(&x, &y, 1, 4)], 1e-3, 1e-5);
    assert!(
        loss::softmax_xent(&tx, &upload(&y, &[4])).is_err(),
        "shape mismatch accepted"
    );
}
