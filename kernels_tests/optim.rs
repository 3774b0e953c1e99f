//! optim.wgsl + the gradient-norm reductions: AdamW over several steps against an f64
//! implementation of PyTorch's AdamW formula, EMA, global-norm clipping, the non-finite flag,
//! the lr schedule, and errors.
//! Tolerances: AdamW rtol 1e-5 on param, m and v, plus atol 1e-7 for param and m (they can
//! pass through 0 by cancellation of O(1) f32 terms, ~2 ulps of 1.0) and 1e-12 for v (>= 0,
//! no cancellation); EMA atol 1e-7 rtol 1e-6 (one f32
//! lerp of O(1) values per update); norm rtol 1e-5 (fixed-order f32 sum of squares, ~2e-6);
//! clipped gradients rtol 1e-5; gradients below max_norm must be bit-identical.
mod common;
use common::*;
use ntr::kernels::optim::{self, AdamW};
use ntr::Tensor;

const SIZES: [usize; 5] = [1, 7, 1000, 4097, 70001];

/// PyTorch's AdamW step for one tensor, in f64 on f32-rounded hyper-parameters.
fn adamw_ref(o: &AdamW, t: u32, p: &mut [f64], g: &[f64], m: &mut [f64], v: &mut [f64]) {
    let (lr, b1, b2) = (o.lr as f64, o.beta1 as f64, o.beta2 as f64);
    let (eps, wd) = (o.eps as f64, o.weight_decay as f64);
    let bc1 = 1.0 - b1.powi(t as i32);
    let bc2 = 1.0 - b2.powi(t as i32);
    for i in 0..p.len() {
        p[i] *= 1.0 - lr * wd;
        m[i] = b1 * m[i] + (1.0 - b1) * g[i];
        v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
        let denom = (v[i] / bc2).sqrt() + eps;
        p[i] -= lr * (m[i] / bc1) / denom;
    }
}

struct State {
    p: Vec<Vec<f64>>,
    m: Vec<Vec<f64>>,
    v: Vec<Vec<f64>>,
    tp: Vec<Tensor>,
    tm: Vec<Tensor>,
    tv: Vec<Tensor>,
}

impl State {
    fn new(rng: &mut Rng) -> State {
        let p: Vec<Vec<f64>> = SIZES.iter().map(|&n| rng.vec(n, 1.0)).collect();
        let zeros: Vec<Vec<f64>> = SIZES.iter().map(|&n| vec![0.0; n]).collect();
        let up =
            |x: &[Vec<f64>]| -> Vec<Tensor> { x.iter().map(|x| upload(x, &[x.len()])).collect() };
        State {
            tp: up(&p),
            tm: up(&zeros),
            tv: up(&zeros),
            p,
            m: zeros.clone(),
            v: zeros,
        }
    }

    fn check(&self, what: &str) {
        for (i, &n) in SIZES.iter().enumerate() {
            let w = format!("{what} n={n}");
            assert_close(
                &format!("{w} param"),
                &download(&self.tp[i]),
                &self.p[i],
                1e-7,
                1e-5,
            );
            assert_close(
                &format!("{w} m"),
                &download(&self.tm[i]),
                &self.m[i],
                1e-7,
                1e-5,
            );
            assert_close(
                &format!("{w} v"),
                &download(&self.tv[i]),
                &self.v[i],
                1e-12,
                1e-5,
            );
        }
    }
}

/// Five steps with a changing lr (warm-up then cosine), fresh random gradients each step.
fn run_adamw(o: AdamW, scale: Option<f64>, seed: u64) {
    let mut rng = Rng::new(seed);
    let mut s = State::new(&mut rng);
    let ts = scale.map(|v| upload(&[v], &[1]));
    for t in 1..=5u32 {
        let mut opt = o;
        opt.lr = ntr::train::optimizer::lr_at(o.lr, t as usize - 1, 6);
        let grads: Vec<Vec<f64>> = SIZES.iter().map(|&n| rng.vec(n, 1.0)).collect();
        let tg: Vec<Tensor> = grads.iter().map(|g| upload(g, &[g.len()])).collect();
        let list: Vec<_> = (0..SIZES.len())
            .map(|i| (&s.tp[i], &tg[i], &s.tm[i], &s.tv[i]))
            .collect();
        opt.step(t, &list, ts.as_ref()).unwrap();
        for (i, grad) in grads.iter().enumerate() {
            let g: Vec<f64> = grad.iter().map(|g| g * scale.unwrap_or(1.0)).collect();
            adamw_ref(&opt, t, &mut s.p[i], &g, &mut s.m[i], &mut s.v[i]);
        }
        s.check(&format!("AdamW {o:?} scale {scale:?} step {t}"));
    }
}

#[test]
fn adamw_matches_pytorch_formula() {
    // big lr and weight decay so that decay, bias correction and eps placement all show
    let defaults = AdamW {
        lr: 0.05,
        weight_decay: 0.1,
        ..AdamW::default()
    };
    run_adamw(defaults, None, 1);
    let other = AdamW {
        lr: 0.02,
        beta1: 0.8,
        beta2: 0.95,
        eps: 1e-3,
        weight_decay: 0.3,
    };
    run_adamw(other, None, 2);
    run_adamw(other, Some(0.37), 3);
}

#[test]
fn adamw_skips_the_step_on_a_non_finite_scale() {
    let mut rng = Rng::new(4);
    let s = State::new(&mut rng);
    let g: Vec<Tensor> = SIZES
        .iter()
        .map(|&n| upload(&rng.vec(n, 1.0), &[n]))
        .collect();
    let list: Vec<_> = (0..SIZES.len())
        .map(|i| (&s.tp[i], &g[i], &s.tm[i], &s.tv[i]))
        .collect();
    let nan = Tensor::from_slice(&[f32::NAN], &[1]).unwrap();
    AdamW::default().step(1, &list, Some(&nan)).unwrap();
    s.check("AdamW with a NaN grad scale leaves everything as it was");
}

/// The one schedule training uses (`train::optimizer::lr_at`): 100 steps warm up over 10.
#[test]
fn warmup_cosine_schedule() {
    let lr = |s| ntr::train::optimizer::lr_at(2e-4, s, 100) as f64;
    assert_close(
        "warm-up",
        &[lr(0), lr(4), lr(9)],
        &[2e-5, 1e-4, 2e-4],
        1e-12,
        1e-6,
    );
    assert_close(
        "cosine",
        &[lr(10), lr(55), lr(100)],
        &[2e-4, 1e-4, 0.0],
        1e-12,
        1e-6,
    );
    // one step of warm-up at least, and a schedule of one step is its base
    assert_close(
        "short",
        &[ntr::train::optimizer::lr_at(1.0, 0, 1) as f64],
        &[1.0],
        1e-12,
        0.0,
    );
}

#[test]
fn ema_matches_reference() {
    let mut rng = Rng::new(5);
    let mut teacher: Vec<Vec<f64>> = SIZES.iter().map(|&n| rng.vec(n, 1.0)).collect();
    let tt: Vec<Tensor> = teacher.iter().map(|x| upload(x, &[x.len()])).collect();
    for mu in [0.999f32, 0.5, 0.0, 1.0] {
        let online: Vec<Vec<f64>> = SIZES.iter().map(|&n| rng.vec(n, 1.0)).collect();
        let to: Vec<Tensor> = online.iter().map(|x| upload(x, &[x.len()])).collect();
        let t_refs: Vec<&Tensor> = tt.iter().collect();
        let o_refs: Vec<&Tensor> = to.iter().collect();
        optim::ema_update(&t_refs, &o_refs, mu).unwrap();
        let mu = mu as f64;
        for (i, t) in teacher.iter_mut().enumerate() {
            for (tv, ov) in t.iter_mut().zip(&online[i]) {
                *tv = mu * *tv + (1.0 - mu) * ov;
            }
            let what = format!("ema mu={mu} n={}", SIZES[i]);
            assert_close(&what, &download(&tt[i]), t, 1e-7, 1e-6);
        }
    }
}

fn grads(rng: &mut Rng) -> (Vec<Vec<f64>>, Vec<Tensor>) {
    let mut sizes = SIZES.to_vec();
    sizes.push(0); // an empty gradient contributes nothing
    let g: Vec<Vec<f64>> = sizes.iter().map(|&n| rng.vec(n, 0.1)).collect();
    let t = g.iter().map(|x| upload(x, &[x.len()])).collect();
    (g, t)
}

fn norm_ref(g: &[Vec<f64>]) -> f64 {
    g.iter().flatten().map(|v| v * v).sum::<f64>().sqrt()
}

#[test]
fn clip_scales_above_max_norm_only() {
    let mut rng = Rng::new(6);
    let (g, tg) = grads(&mut rng);
    let refs: Vec<&Tensor> = tg.iter().collect();
    let norm = norm_ref(&g);

    // below: scale exactly 1, gradients bit-identical
    let before: Vec<Vec<f32>> = tg.iter().map(|t| t.to_vec()).collect();
    let gn = optim::clip_grad_norm(&refs, (2.0 * norm) as f32).unwrap();
    assert_close("norm", &download(&gn.norm), &[norm], 0.0, 1e-5);
    assert_eq!(gn.scale.to_vec(), vec![1.0]);
    assert_eq!(gn.nonfinite.to_u32(), vec![0]);
    let after: Vec<Vec<f32>> = tg.iter().map(|t| t.to_vec()).collect();
    assert_eq!(before, after, "gradients below max_norm must not change");

    // above: every gradient times max_norm / (norm + 1e-6)
    let max_norm = norm / 3.0;
    let gn = optim::clip_grad_norm(&refs, max_norm as f32).unwrap();
    let factor = (max_norm as f32 as f64) / (norm + 1e-6);
    assert_close("norm above", &download(&gn.norm), &[norm], 0.0, 1e-5);
    assert_close("scale", &download(&gn.scale), &[factor], 0.0, 1e-5);
    for (i, t) in tg.iter().enumerate() {
        let want: Vec<f64> = g[i].iter().map(|v| v * factor).collect();
        assert_close(
            &format!("clipped grad {i}"),
            &download(t),
            &want,
            1e-12,
            1e-5,
        );
    }
    // and the clipped norm is max_norm
    let gn = optim::grad_norm(&refs, 1e9).unwrap();
    assert_close(
        "norm after clipping",
        &download(&gn.norm),
        &[max_norm],
        0.0,
        1e-5,
    );
}

#[test]
fn adamw_takes_the_clip_factor_as_grad_scale() {
    let mut rng = Rng::new(7);
    let mut s = State::new(&mut rng);
    let g: Vec<Vec<f64>> = SIZES.iter().map(|&n| rng.vec(n, 1.0)).collect();
    let tg: Vec<Tensor> = g.iter().map(|x| upload(x, &[x.len()])).collect();
    let refs: Vec<&Tensor> = tg.iter().collect();
    let max_norm = norm_ref(&g) / 4.0;
    let gn = optim::grad_norm(&refs, max_norm as f32).unwrap();
    let factor = gn.scale.item() as f64;
    let o = AdamW {
        lr: 0.05,
        ..AdamW::default()
    };
    let list: Vec<_> = (0..SIZES.len())
        .map(|i| (&s.tp[i], &tg[i], &s.tm[i], &s.tv[i]))
        .collect();
    o.step(1, &list, Some(&gn.scale)).unwrap();
    for (i, grad) in g.iter().enumerate() {
        let gi: Vec<f64> = grad.iter().map(|v| v * factor).collect();
        adamw_ref(&o, 1, &mut s.p[i], &gi, &mut s.m[i], &mut s.v[i]);
    }
    s.check("AdamW with clip factor");
}

#[test]
fn non_finite_flag_catches_nan_and_inf() {
    let mut rng = Rng::new(8);
    let (_, tg) = grads(&mut rng);
    let refs: Vec<&Tensor> = tg.iter().collect();
    let clean = optim::grad_norm(&refs, 1.0).unwrap();
    assert_eq!(clean.nonfinite.to_u32(), vec![0]);
    assert!(clean.scale.item().is_finite());

    for (tensor, index, bad) in [
        (4, 70000, f32::NAN),
        (0, 0, f32::INFINITY),
        (2, 517, f32::NEG_INFINITY),
    ] {
        let mut v = tg[tensor].to_vec();
        let keep = v[index];
        v[index] = bad;
        tg[tensor].write(&v).unwrap();
        let gn = optim::grad_norm(&refs, 1.0).unwrap();
        assert_eq!(gn.nonfinite.to_u32(), vec![1], "{bad} in grad {tensor}");
        assert!(gn.scale.item().is_nan(), "a bad step's clip factor is NaN");
        v[index] = keep;
        tg[tensor].write(&v).unwrap();
    }

    // huge but finite: the sum of squares overflows, the elements are fine
    let big = upload(&[1e20, -3e19], &[2]);
    let gn = optim::grad_norm(&[&big], 1.0).unwrap();
    assert_eq!(gn.nonfinite.to_u32(), vec![0]);
    assert_eq!(gn.norm.item(), f32::INFINITY);

    // the loss is checked on top of the gradients; a set flag stays set
    let flag = clean.nonfinite;
    optim::flag_nonfinite(&flag, &upload(&[0.25], &[1])).unwrap();
    assert_eq!(flag.to_u32(), vec![0]);
    let loss = Tensor::from_slice(&[f32::NAN], &[1]).unwrap();
    optim::flag_nonfinite(&flag, &loss).unwrap();
    assert_eq!(flag.to_u32(), vec![1]);
    optim::flag_nonfinite(&flag, &upload(&[0.25], &[1])).unwrap();
    assert_eq!(flag.to_u32(), vec![1]);
    // a longer tensor, Inf past the first workgroup's stride
    let flag = Tensor::from_u32(&[0], &[1]).unwrap();
    let mut x = vec![0.5f32; 1000];
    x[999] = f32::INFINITY;
    optim::flag_nonfinite(&flag, &Tensor::from_slice(&x, &[1000]).unwrap()).unwrap();
    assert_eq!(flag.to_u32(), vec![1]);
}

#[test]
fn grad_norm_is_bit_identical_on_rerun() {
    let mut rng = Rng::new(9);
    let (_, tg) = grads(&mut rng);
    let refs: Vec<&Tensor> = tg.iter().collect();
    let a = optim::grad_norm(&refs, 1.0).unwrap().norm.item().to_bits();
    let b = optim::grad_norm(&refs, 1.0).unwrap().norm.item().to_bits();
    assert_eq!(a, b);
}

#[test]
fn errors_name_the_op_and_shapes() {
    let p = Tensor::zeros(&[3, 4]).unwrap();
    let g = Tensor::zeros(&[4, 3]).unwrap();
    let e = AdamW::default()
        .step(1, &[(&p, &g, &p, &p)], None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("AdamW") && e.contains("[4, 3]") && e.contains("[3, 4]"),
        "{e}"
    );
    let e = AdamW::default()
        .step(0, &[(&p, &p, &p, &p)], None)
        .unwrap_err();
    assert!(e.to_string().contains("t starts at 1"), "{e}");
    let e = AdamW::default()
        .step(1, &[(&p, &p, &p, &p)], Some(&p))
        .unwrap_err();
    assert!(
        e.to_string().contains("grad_scale") && e.to_string().contains("[3, 4]"),
        "{e}"
    );

    let e = optim::ema_update(&[&p], &[&p, &p], 0.9)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("ema_update") && e.contains("1 teacher") && e.contains("2 online"),
        "{e}"
    );
    let e = optim::ema_update(&[&p], &[&g], 0.9)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("ema_update") && e.contains("[4, 3]") && e.contains("[3, 4]"),
        "{e}"
    );
    let e = optim::ema_update(&[&p], &[&p], 1.5)
        .unwrap_err()
        .to_string();
    assert!(e.contains("mu"), "{e}");

    let e = optim::clip_grad_norm(&[&p], 0.0).unwrap_err().to_string();
    assert!(e.contains("max_norm"), "{e}");
    let u = Tensor::from_u32(&[1], &[1]).unwrap();
    let e = optim::grad_norm(&[&p, &u], 1.0).unwrap_err().to_string();
    assert!(
        e.contains("grad_norm") && e.contains("grad 1") && e.contains("U32"),
        "{e}"
    );
    let e = optim::flag_nonfinite(&p, &p).unwrap_err().to_string();
    assert!(e.contains("flag_nonfinite") && e.contains("flag"), "{e}");
}
