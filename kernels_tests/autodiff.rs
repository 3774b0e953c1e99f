//! The autodiff tape: gradients of composed graphs against central finite differences of the
//! same GPU forward pass (f32, eps 1e-2 on an O(1..10) loss: rounding noise ~1e-4, truncation
//! ~1e-4), tolerance atol 1e-3 + rtol 1e-2 on gradients of O(0.1); frozen parameters get no
//! gradient.
mod common;
use common::*;
use ntr::autodiff::{Graph, LoraAdapter, Var};

#[test]
fn mlp_with_lora_layernorm_residual() {
    let mut rng = Rng::new(7);
    let (rows, d, hidden, r) = (6, 8, 12, 2);
    let x = upload(&rng.vec(rows * d, 1.0), &[2, rows / 2, d]);
    let target = upload(&rng.vec(rows * d, 1.0), &[2, rows / 2, d]);
    let ln_g = param(&mut rng, "ln.weight", &[d], 1.0, true);
    let ln_b = param(&mut rng, "ln.bias", &[d], 0.5, true);
    let w1 = param(&mut rng, "fc1.weight", &[hidden, d], 0.5, false); // frozen base
    let b1 = param(&mut rng, "fc1.bias", &[hidden], 0.5, false);
    let la = param(&mut rng, "fc1.lora_a", &[r, d], 0.5, true);
    let lb = param(&mut rng, "fc1.lora_b", &[4, r], 0.5, true); // adapts columns 3..7
    let w2 = param(&mut rng, "fc2.weight", &[d, hidden], 0.5, true);
    let b2 = param(&mut rng, "fc2.bias", &[d], 0.5, true);
    let forward = || {
        let g = Graph::new();
        let xv = g.input(&x);
        let h = g
            .layernorm(&xv, &g.param(&ln_g), &g.param(&ln_b), 1e-6)
            .unwrap();
        let (a, b) = (g.param(&la), g.param(&lb));
        let h = g
            .linear_lora(
                &h,
                &g.param(&w1),
                Some(&g.param(&b1)),
                &[LoraAdapter {
                    a: &a,
                    b: &b,
                    col: 3,
                }],
            )
            .unwrap();
        let h = g.gelu(&h).unwrap();
        let h = g.linear(&h, &g.param(&w2), Some(&g.param(&b2))).unwrap();
        let y = g.add(&xv, &h).unwrap();
        let l = loss_of(&g, &y, &target);
        (g, l)
    };
    check_params(&[&ln_g, &ln_b, &w1, &b1, &la, &lb, &w2, &b2], &forward);
}

#[test]
fn shared_parameter_gradients_add() {
    // the same weight used twice: its gradient is the sum of both uses
    let mut rng = Rng::new(8);
    let x = upload(&rng.vec(12, 1.0), &[3, 4]);
    let target = upload(&rng.vec(12, 1.0), &[3, 4]);
    let w = param(&mut rng, "w", &[4, 4], 0.5, true);
    let forward = || {
        let g = Graph::new();
        let h = g.linear(&g.input(&x), &g.param(&w), None).unwrap();
        let h = g.relu(&h).unwrap();
        let y = g.linear(&h, &g.param(&w), None).unwrap();
        let l = loss_of(&g, &y, &target);
        (g, l)
    };
    check_params(&[&w], &forward);
}

#[test]
fn input_gradient_and_detach() {
    let mut rng = Rng::new(9);
    let w = param(&mut rng, "w", &[3, 3], 0.5, true);
    let x = upload(&rng.vec(6, 1.0), &[2, 3]);
    let g = Graph::new();
    let h = g.linear(&g.input(&x), &g.param(&w), None).unwrap();
    let cut = g.detach(&h);
    let y = g.linear(&cut, &g.param(&w), None).unwrap();
    let l = g
        .reshape(
            &g.matmul(
                &g.reshape(&y, &[1, 6]).unwrap(),
                &g.input(&upload(&[1.0; 6], &[6, 1])),
                false,
                false,
            )
            .unwrap(),
            &[1],
        )
        .unwrap();
    let grads = g.backward(&l).unwrap();
    // only the second use contributes: dW = sum over rows of 1 x h
    let hv = download(&h.value);
    let mut want = vec![0.0; 9];
    for o in 0..3 {
        for i in 0..3 {
            want[o * 3 + i] = hv[i] + hv[3 + i];
        }
    }
    assert_close(
        "detached first use",
        &download(grads.param(&w).unwrap()),
        &want,
        1e-5,
        1e-5,
    );
    assert!(grads.of(&cut).is_none());
}

#[test]
fn backward_needs_a_scalar() {
    let g = Graph::new();
    let v = g.input(&upload(&[1.0, 2.0], &[2]));
    let e = g.backward(&v).err().expect("error").to_string();
    assert!(e.contains("backward") && e.contains("[2]"), "{e}");
}

#[test]
fn token_pipeline_patch_embed_concat_mask_slice_gather() {
    // The ViT's input path: patches -> + pos -> mask token -> [scene, cls, patches] -> LN ->
    // LayerScale -> slice scene tokens / gather patches.
    let mut rng = Rng::new(21);
    let (b, c, h, w, p, d) = (2, 3, 4, 6, 2, 5); // 2 x 3 = 6 patches per image
    let images = upload(&rng.vec(b * c * h * w, 1.0), &[b, c, h, w]);
    let pw = param(
        &mut rng,
        "patch_embed.proj.weight",
        &[d, c, p, p],
        0.5,
        true,
    );
    let pb = param(&mut rng, "patch_embed.proj.bias", &[d], 0.5, true);
    let pos = param(&mut rng, "pos_embed", &[1, 6, d], 0.5, true);
    let cls = param(&mut rng, "cls_token", &[1, 1, d], 0.5, true);
    let scene = param(&mut rng, "scene_tokens", &[b, 2, d], 0.5, true); // one set per "camera"
    let mask_tok = param(&mut rng, "mask_token", &[d], 0.5, true);
    let gamma = param(&mut rng, "ls.gamma", &[d], 1.0, true);
    let ln_g = param(&mut rng, "norm.weight", &[d], 1.0, true);
    let ln_b = param(&mut rng, "norm.bias", &[d], 0.5, false);
    let mask = ntr::Tensor::from_u32(&[0, 1, 0, 0, 1, 0, 1, 0, 0, 0, 0, 1], &[b, 6]).unwrap();
    let idx = ntr::Tensor::from_u32(&[1, 4, 4, 0, 5, 2], &[b, 3]).unwrap(); // duplicates
    let t1 = upload(&rng.vec(b * 2 * d, 1.0), &[b, 2, d]);
    let t2 = upload(&rng.vec(b * 3 * d, 1.0), &[b, 3, d]);
    let forward = || {
        let g = Graph::new();
        let x = g
            .patch_embed(&images, &g.param(&pw), &g.param(&pb))
            .unwrap();
        let x = g.add_pos_embed(&x, &g.param(&pos), 0).unwrap();
        let x = g.mask_tokens(&x, &mask, &g.param(&mask_tok)).unwrap();
        let x = g
            .concat_tokens(&[&g.param(&scene), &g.param(&cls), &x])
            .unwrap();
        let x = g
            .layernorm(&x, &g.param(&ln_g), &g.param(&ln_b), 1e-6)
            .unwrap();
        let x = g.layer_scale(&x, &g.param(&gamma)).unwrap();
        let s = g.slice_tokens(&x, 0, 2).unwrap();
        let patches = g.slice_tokens(&x, 3, 9).unwrap();
        let z = g.gather_tokens(&patches, &idx).unwrap();
        let l1 = loss_of(&g, &s, &t1);
        let l2 = loss_of(&g, &z, &t2);
        let l = g.add(&l1, &l2).unwrap();
        (g, l)
    };
    check_params(
        &[
            &pw, &pb, &pos, &cls, &scene, &mask_tok, &gamma, &ln_g, &ln_b,
        ],
        &forward,
    );
}

#[test]
fn second_backward_is_an_error() {
    let mut rng = Rng::new(31);
    let w = param(&mut rng, "w", &[3, 3], 0.5, true);
    let target = upload(&rng.vec(6, 1.0), &[2, 3]);
    let g = Graph::new();
    let y = g
        .linear(
            &g.input(&upload(&rng.vec(6, 1.0), &[2, 3])),
            &g.param(&w),
            None,
        )
        .unwrap();
    let l = loss_of(&g, &y, &target);
    assert!(g.backward(&l).unwrap().param(&w).is_some());
    let e = g.backward(&l).err().expect("second backward").to_string();
    assert!(e.contains("already ran"), "{e}");
}

#[test]
fn var_of_another_graph_is_an_error() {
    let mut rng = Rng::new(32);
    let w = param(&mut rng, "w", &[3, 3], 0.5, true);
    let target = upload(&rng.vec(6, 1.0), &[2, 3]);
    let other = Graph::new();
    let x_other = other.input(&upload(&rng.vec(6, 1.0), &[2, 3]));
    let g = Graph::new();
    let y = g.linear(&x_other, &g.param(&w), None).unwrap();
    let l = loss_of(&g, &y, &target);
    let e = g.backward(&l).err().expect("foreign var").to_string();
    assert!(e.contains("another graph") && e.contains("ops.rs"), "{e}");
    // a loss of another graph, and gradients asked for another graph's var
    let l_other = loss_of(&other, &x_other, &target);
    let e = g
        .backward(&l_other)
        .err()
        .expect("foreign loss")
        .to_string();
    assert!(e.contains("another graph"), "{e}");
    let grads = other.backward(&l_other).unwrap();
    assert!(grads.of(&y).is_none());
}

#[test]
fn matmul_broadcast_weight_gradient_sums_the_batch() {
    // a rank-3 input times a shared rank-2 weight, plain and both transposed: the weight's gradient
    // has the weight's shape (summed over the batch) and matches finite differences
    let mut rng = Rng::new(33);
    let (b, m, k, n) = (3, 2, 4, 5);
    for (ta, tb) in [(false, false), (true, true)] {
        let a_shape = if ta { [b, k, m] } else { [b, m, k] };
        let w_shape = if tb { [n, k] } else { [k, n] };
        let x = param(&mut rng, "x", &a_shape, 1.0, true);
        let w = param(&mut rng, "w", &w_shape, 0.5, true);
        let target = upload(&rng.vec(b * m * n, 1.0), &[b, m, n]);
        let forward = || {
            let g = Graph::new();
            let y = g.matmul(&g.param(&x), &g.param(&w), ta, tb).unwrap();
            let l = loss_of(&g, &y, &target);
            (g, l)
        };
        let (g, l) = forward();
        let grads = g.backward(&l).unwrap();
        assert_eq!(grads.param(&w).unwrap().shape(), &w_shape[..]);
        check_params(&[&x, &w], &forward);
        // and the other way round: a shared rank-2 left operand
        let a2_shape = if ta { [k, m] } else { [m, k] };
        let w3_shape = if tb { [b, n, k] } else { [b, k, n] };
        let a2 = param(&mut rng, "a2", &a2_shape, 1.0, true);
        let w3 = param(&mut rng, "w3", &w3_shape, 0.5, true);
        let forward = || {
            let g = Graph::new();
            let y = g.matmul(&g.param(&a2), &g.param(&w3), ta, tb).unwrap();
            let l = loss_of(&g, &y, &target);
            (g, l)
        };
        check_params(&[&a2, &w3], &forward);
    }
}

/// Backward of `f(inputs)` from a fixed upstream gradient with the inputs in `frozen` held
/// fixed, and with all inputs trainable: each frozen set leaves the other inputs' gradients
/// bit for bit the same and, where marked `true`, takes fewer dispatches (on this thread).
/// (A frozen x of mask_tokens / layer_scale saves only the dx writes, not a dispatch.)
fn check_frozen_skips(
    inputs: &[ntr::Tensor],
    frozen_sets: &[(&[usize], bool)],
    f: &dyn Fn(&Graph, &[Var]) -> Var,
) {
    use ntr::autodiff::Param;
    let run = |frozen: &[usize]| {
        let g = Graph::new();
        let params: Vec<Param> = inputs
            .iter()
            .enumerate()
            .map(|(i, t)| Param::new(format!("in{i}"), t.clone(), !frozen.contains(&i)))
            .collect();
        let vars: Vec<Var> = params.iter().map(|p| g.param(p)).collect();
        let y = f(&g, &vars);
        let n = y.value.numel();
        let dy = upload(&Rng::new(5).vec(n, 1.0), y.shape());
        let before = ntr::device::gpu().thread_dispatches();
        let grads = g.backward_from(&y, dy).unwrap();
        let dispatches = ntr::device::gpu().thread_dispatches() - before;
        let got: Vec<Option<Vec<f64>>> = vars.iter().map(|v| grads.of(v).map(download)).collect();
        (got, dispatches)
    };
    let (all, n_all) = run(&[]);
    assert!(all.iter().all(|g| g.is_some()));
    for &(frozen, fewer) in frozen_sets {
        let (some, n) = run(frozen);
        assert!(
            n < n_all || (!fewer && n == n_all),
            "inputs {frozen:?} frozen: {n} backward dispatches, {n_all} with all trainable"
        );
        for (i, (g, want)) in some.iter().zip(&all).enumerate() {
            if frozen.contains(&i) {
                assert!(g.is_none(), "frozen input {i} got a gradient");
            } else {
                assert_eq!(
                    g, want,
                    "input {i}'s gradient changed with {frozen:?} frozen"
                );
            }
        }
    }
}

#[test]
fn frozen_inputs_skip_backward_work_matmul_tokens_patch_embed() {
    let mut rng = Rng::new(41);
    let mut t = |shape: &[usize]| upload(&rng.vec(shape.iter().product(), 1.0), shape);
    let both: &[(&[usize], bool)] = &[(&[0], true), (&[1], true)];
    check_frozen_skips(&[t(&[2, 3, 4]), t(&[4, 5])], both, &|g, v| {
        g.matmul(&v[0], &v[1], false, false).unwrap()
    });
    check_frozen_skips(&[t(&[1, 2, 4]), t(&[2, 3, 4])], both, &|g, v| {
        g.concat_tokens(&[&v[0], &v[1]]).unwrap()
    });
    // 80 rows: two row chunks, so the per-channel gradient takes a second dispatch
    let x_only: &[(&[usize], bool)] = &[(&[0], false), (&[1], true)];
    let bits: Vec<u32> = (0..80).map(|i| (i % 3 == 0) as u32).collect();
    let mask = ntr::Tensor::from_u32(&bits, &[2, 40]).unwrap();
    check_frozen_skips(&[t(&[2, 40, 4]), t(&[4])], x_only, &|g, v| {
        g.mask_tokens(&v[0], &mask, &v[1]).unwrap()
    });
    check_frozen_skips(&[t(&[2, 40, 4]), t(&[4])], x_only, &|g, v| {
        g.layer_scale(&v[0], &v[1]).unwrap()
    });
    // dx of add_pos_embed is dy itself: only a frozen table saves work
    check_frozen_skips(&[t(&[2, 5, 4]), t(&[3, 4])], &[(&[1], true)], &|g, v| {
        g.add_pos_embed(&v[0], &v[1], 1).unwrap()
    });
    let images = t(&[2, 3, 4, 4]);
    check_frozen_skips(&[t(&[5, 3, 2, 2]), t(&[5])], both, &|g, v| {
        g.patch_embed(&images, &v[0], &v[1]).unwrap()
    });
}

#[test]
fn frozen_inputs_skip_backward_work_attention() {
    // on CPU adapters Tk = 8 takes the scores path, Tk = 5 the same with the keys padded to
    // 8, and head dim 3 (width 6) the fused kernel (dK and dV come from one fused kernel
    // there, so k and v are frozen together)
    let mut rng = Rng::new(42);
    for (tk, w) in [(8, 8), (5, 8), (5, 6)] {
        let mut t = |shape: &[usize]| upload(&rng.vec(shape.iter().product(), 1.0), shape);
        let inputs = [t(&[2, 3, w]), t(&[2, tk, w]), t(&[2, tk, w])];
        let bits: Vec<u32> = (0..2 * tk).map(|i| (i % 3 != 1) as u32).collect();
        let mask = ntr::Tensor::from_u32(&bits, &[2, tk]).unwrap();
        check_frozen_skips(&inputs, &[(&[0], true), (&[1, 2], true)], &|g, v| {
            g.attention(&v[0], &v[1], &v[2], 2, Some(&mask)).unwrap()
        });
    }
}

#[test]
fn cross_attention_with_a_key_mask_matches_finite_differences() {
    // q, k, v gradients of Graph::attention; on CPU adapters Tk = 8 takes the scores path,
    // Tk = 5 the same with padded keys, head dim 3 (width 6) the fused kernel
    let mut rng = Rng::new(43);
    for (tk, w) in [(8, 8), (5, 8), (5, 6)] {
        let q = param(&mut rng, "q", &[2, 3, w], 1.0, true);
        let k = param(&mut rng, "k", &[2, tk, w], 1.0, true);
        let v = param(&mut rng, "v", &[2, tk, w], 1.0, true);
        let bits: Vec<u32> = (0..2 * tk).map(|i| (i % 3 != 1) as u32).collect();
        let mask = ntr::Tensor::from_u32(&bits, &[2, tk]).unwrap();
        let target = upload(&rng.vec(2 * 3 * w, 1.0), &[2, 3, w]);
        let forward = || {
            let g = Graph::new();
            let o = g
                .attention(&g.param(&q), &g.param(&k), &g.param(&v), 2, Some(&mask))
                .unwrap();
            let l = loss_of(&g, &o, &target);
            (g, l)
        };
        check_params(&[&q, &k, &v], &forward);
    }
}

/// The fused GELU MLP (`Graph::mlp_gelu`, what `nn::Mlp` runs: the planner's and the
/// decoder's) against finite differences of every input, with the weights trainable and
/// frozen, and bit for bit against the composed `linear`, `gelu`, `linear`. 37 rows (not a
/// multiple of the 32-row tile), widths 12 -> 20 -> 8.
#[test]
fn mlp_gelu_matches_composed_bits_and_finite_differences() {
    use ntr::autodiff::LinearVars;
    let mut rng = Rng::new(45);
    let (b, t, d, h, o) = (1, 37, 12, 20, 8);
    for weights_train in [false, true] {
        let x = param(&mut rng, "x", &[b, t, d], 1.0, true);
        let w1 = param(&mut rng, "w1", &[h, d], 0.5, weights_train);
        let b1 = param(&mut rng, "b1", &[h], 0.5, weights_train);
        let w2 = param(&mut rng, "w2", &[o, h], 0.5, weights_train);
        let b2 = param(&mut rng, "b2", &[o], 0.5, weights_train);
        let target = upload(&rng.vec(b * t * o, 1.0), &[b, t, o]);
        let run = |fused: bool| {
            let g = Graph::new();
            let xv = g.param(&x);
            let (w1v, b1v, w2v, b2v) = (g.param(&w1), g.param(&b1), g.param(&w2), g.param(&b2));
            let y = if fused {
                let fc = |w, b| LinearVars { w, b: Some(b) };
                g.mlp_gelu(&xv, fc(&w1v, &b1v), fc(&w2v, &b2v)).unwrap()
            } else {
                let hh = g.gelu(&g.linear(&xv, &w1v, Some(&b1v)).unwrap()).unwrap();
                g.linear(&hh, &w2v, Some(&b2v)).unwrap()
            };
            let l = loss_of(&g, &y, &target);
            (g, l)
        };
        let params = [&x, &w1, &b1, &w2, &b2];
        check_params(&params, &|| run(true));
        let grads = |fused: bool| {
            let (g, l) = run(fused);
            let gr = g.backward(&l).unwrap();
            let mut bits: Vec<u32> = l.value.to_vec().iter().map(|v| v.to_bits()).collect();
            for p in &params {
                if let Some(d) = gr.param(p) {
                    bits.extend(d.to_vec().iter().map(|v| v.to_bits()));
                }
            }
            bits
        };
        let (fused, composed) = (grads(true), grads(false));
        assert_eq!(fused.len(), composed.len(), "weights_train={weights_train}");
        let differ = fused.iter().zip(&composed).filter(|(a, b)| a != b).count();
        assert_eq!(
            differ, 0,
            "{differ} values differ, weights_train={weights_train}"
        );
    }
}

/// The fused residual ops (`Graph::linear_scale_residual`, `Graph::mlp_scale_residual`, what
/// the ViT block runs without drop-path) against finite differences of every trainable
/// input, with the weights trainable and frozen (the LayerScale frozen: the fused path; and
/// trainable: the composed fallback), and against the composed ops' gradients. 37 rows (not a
/// multiple of the 32-row tile), widths 12 -> 20 -> 12.
#[test]
fn fused_residual_ops_match_composed_and_finite_differences() {
    use ntr::autodiff::LinearVars;
    let mut rng = Rng::new(44);
    let (b, t, d, h) = (1, 37, 12, 20);
    for (weights_train, gamma_trains) in [(false, false), (true, false), (true, true)] {
        let x = param(&mut rng, "x", &[b, t, d], 1.0, true);
        let r = param(&mut rng, "residual", &[b, t, d], 1.0, true);
        let w1 = param(&mut rng, "w1", &[h, d], 0.5, weights_train);
        let b1 = param(&mut rng, "b1", &[h], 0.5, weights_train);
        let w2 = param(&mut rng, "w2", &[d, h], 0.5, weights_train);
        let b2 = param(&mut rng, "b2", &[d], 0.5, weights_train);
        let wp = param(&mut rng, "wp", &[d, d], 0.5, weights_train);
        let gamma = param(&mut rng, "gamma", &[d], 1.0, gamma_trains);
        let target = upload(&rng.vec(b * t * d, 1.0), &[b, t, d]);
        // the MLP branch into r, then a projection of that into x, fused or composed
        let run = |fused: bool| {
            let g = Graph::new();
            let (xv, rv) = (g.param(&x), g.param(&r));
            let (w1v, b1v, w2v, b2v) = (g.param(&w1), g.param(&b1), g.param(&w2), g.param(&b2));
            let (wpv, gv) = (g.param(&wp), g.param(&gamma));
            let y = if fused {
                let fc1 = LinearVars {
                    w: &w1v,
                    b: Some(&b1v),
                };
                let fc2 = LinearVars {
                    w: &w2v,
                    b: Some(&b2v),
                };
                let y = g.mlp_scale_residual(&xv, fc1, fc2, &gv, &rv).unwrap();
                g.linear_scale_residual(&y, LinearVars { w: &wpv, b: None }, &gv, &xv)
                    .unwrap()
            } else {
                let hh = g.gelu(&g.linear(&xv, &w1v, Some(&b1v)).unwrap()).unwrap();
                let hh = g.linear(&hh, &w2v, Some(&b2v)).unwrap();
                let y = g.add(&rv, &g.layer_scale(&hh, &gv).unwrap()).unwrap();
                let p = g.linear(&y, &wpv, None).unwrap();
                g.add(&xv, &g.layer_scale(&p, &gv).unwrap()).unwrap()
            };
            let l = loss_of(&g, &y, &target);
            (g, l)
        };
        let params = [&x, &r, &w1, &b1, &w2, &b2, &wp, &gamma];
        check_params(&params, &|| run(true));
        // the same gradients as the composed ops, to f32 rounding
        let grads = |fused: bool| {
            let (g, l) = run(fused);
            let gr = g.backward(&l).unwrap();
            let out: Vec<Option<Vec<f64>>> =
                params.iter().map(|p| gr.param(p).map(download)).collect();
            (download(&l.value), out)
        };
        let ((lf, gf), (lc, gc)) = (grads(true), grads(false));
        let tag = format!("weights_train={weights_train} gamma_trains={gamma_trains}");
        assert_close(&format!("loss {tag}"), &lf, &lc, 1e-6, 1e-6);
        for ((p, f), c) in params.iter().zip(&gf).zip(&gc) {
            assert_eq!(f.is_some(), c.is_some(), "{} {tag}", p.name);
            if let (Some(f), Some(c)) = (f, c) {
                assert_close(
                    &format!("d {} fused vs composed {tag}", p.name),
                    f,
                    c,
                    1e-5,
                    1e-4,
                );
            }
        }
    }
}
