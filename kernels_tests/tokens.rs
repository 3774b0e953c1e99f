//! tokens.wgsl: concat / slice / gather / mask token / positional embedding / LayerScale
//! against plain-Rust f64 references; every backward against the reference's analytic
//! gradient AND central finite differences of L = sum(y * g) for random g.
//! Tolerances: pure copies must match exactly (atol 0); forward with arithmetic atol 1e-6
//! rtol 1e-6 (one f32 op on O(1) values); backward vs analytic atol 1e-5 rtol 1e-5 (f32 sums
//! of <= 200 O(1) terms); backward vs FD (eps 1e-3, exact for these linear/bilinear losses up
//! to f64 rounding) atol 1e-4 rtol 1e-4.
mod common;
use common::*;
use ntr::kernels::tokens as tk;
use ntr::Tensor;

const ATOL_BWD: f64 = 1e-5;
const ATOL_FD: f64 = 1e-4;

fn upload_u32(v: &[u32], shape: &[usize]) -> Tensor {
    Tensor::from_u32(v, shape).expect("upload u32")
}

/// Check `gpu[k]` (the gradient of input k) against `analytic[k]` everywhere and against
/// central FD of `loss` at up to 40 coordinates of every input.
fn check_grads(
    what: &str,
    loss: &dyn Fn(&[Vec<f64>]) -> f64,
    inputs: &[Vec<f64>],
    gpu: &[Vec<f64>],
    analytic: &[Vec<f64>],
    rng: &mut Rng,
) {
    for k in 0..inputs.len() {
        assert_close(
            &format!("{what}: d input {k} vs analytic"),
            &gpu[k],
            &analytic[k],
            ATOL_BWD,
            1e-5,
        );
        let coords = sample_coords(rng, inputs[k].len(), 40);
        let f = |x: &[f64]| {
            let mut all = inputs.to_vec();
            all[k] = x.to_vec();
            loss(&all)
        };
        let fd = finite_diff(&f, &inputs[k], 1e-3, Some(&coords));
        assert_close(
            &format!("{what}: d input {k} vs FD"),
            &pick(&gpu[k], &coords),
            &pick(&fd, &coords),
            ATOL_FD,
            1e-4,
        );
    }
}

// ---------------------------------------------------------------- concat / slice

/// y[b, off_k + t, :] = part_k[b % bk, t, :].
fn concat_ref(parts: &[Vec<f64>], dims: &[(usize, usize)], b: usize, d: usize) -> Vec<f64> {
    let t: usize = dims.iter().map(|x| x.1).sum();
    let mut y = vec![0.0; b * t * d];
    for bi in 0..b {
        let mut off = 0;
        for (p, &(bk, tk)) in parts.iter().zip(dims) {
            for ti in 0..tk {
                for di in 0..d {
                    y[(bi * t + off + ti) * d + di] = p[((bi % bk) * tk + ti) * d + di];
                }
            }
            off += tk;
        }
    }
    y
}

/// Analytic gradient of sum(concat * g) for each part.
fn concat_grad_ref(g: &[f64], dims: &[(usize, usize)], b: usize, d: usize) -> Vec<Vec<f64>> {
    let t: usize = dims.iter().map(|x| x.1).sum();
    let mut off = 0;
    dims.iter()
        .map(|&(bk, tk)| {
            let mut gp = vec![0.0; bk * tk * d];
            for bi in 0..b {
                for ti in 0..tk {
                    for di in 0..d {
                        gp[((bi % bk) * tk + ti) * d + di] += g[(bi * t + off + ti) * d + di];
                    }
                }
            }
            off += tk;
            gp
        })
        .collect()
}

fn check_concat(b: usize, d: usize, dims: &[(usize, usize)], seed: u64) {
    let mut rng = Rng::new(seed);
    let what = format!("concat B={b} D={d} parts={dims:?}");
    let parts: Vec<Vec<f64>> = dims
        .iter()
        .map(|&(bk, tk)| rng.vec(bk * tk * d, 1.0))
        .collect();
    let tensors: Vec<Tensor> = parts
        .iter()
        .zip(dims)
        .map(|(p, &(bk, tk))| upload(p, &[bk, tk, d]))
        .collect();
    let refs: Vec<&Tensor> = tensors.iter().collect();
    let y = tk::concat_tokens(&refs).unwrap();
    let t: usize = dims.iter().map(|x| x.1).sum();
    assert_eq!(y.shape(), &[b, t, d], "{what}");
    let want = concat_ref(&parts, dims, b, d);
    assert_close(&what, &download(&y), &want, 0.0, 0.0);

    let g = rng.vec(b * t * d, 1.0);
    let grads = tk::concat_tokens_backward(&upload(&g, &[b, t, d]), dims).unwrap();
    for (gr, &(bk, tk)) in grads.iter().zip(dims) {
        assert_eq!(gr.shape(), &[bk, tk, d], "{what}");
    }
    let gpu: Vec<Vec<f64>> = grads.iter().map(download).collect();
    let loss = |xs: &[Vec<f64>]| dot(&concat_ref(xs, dims, b, d), &g);
    check_grads(
        &what,
        &loss,
        &parts,
        &gpu,
        &concat_grad_ref(&g, dims, b, d),
        &mut rng,
    );
}

#[test]
fn concat_vit_layout_with_broadcast_parameters() {
    // [scene (per view, V = 3), cls (1), registers (1), patches (B)] with B = 2 * 3.
    check_concat(6, 7, &[(3, 2), (1, 1), (1, 4), (6, 9)], 1);
    // scene tokens shared by all samples, odd sizes
    check_concat(3, 5, &[(1, 3), (3, 1), (3, 11)], 2);
    // D % 4 == 0: the quads kernels (concat_one_quads; slice_sum_quads for the broadcast
    // parts' gradients), the patches over two workgroups of quads
    check_concat(6, 8, &[(3, 2), (1, 1), (1, 4), (6, 40)], 7);
}

#[test]
fn concat_edge_sizes() {
    check_concat(1, 1, &[(1, 1), (1, 1)], 3); // T = 1 parts, D = 1
    check_concat(3, 1, &[(3, 1)], 4); // a single part
    check_concat(2, 7, &[(2, 0), (1, 2), (2, 3)], 5); // an empty part
    check_concat(3, 3, &[(1, 200), (3, 1)], 6); // long sequence
}

#[test]
fn concat_more_parts_than_one_dispatch_holds() {
    check_concat(
        3,
        4,
        &[(3, 1), (1, 2), (3, 3), (1, 1), (3, 2), (3, 4), (1, 1)],
        7,
    );
}

fn slice_ref(x: &[f64], b: usize, t: usize, d: usize, s: usize, e: usize) -> Vec<f64> {
    let mut y = Vec::new();
    for bi in 0..b {
        y.extend_from_slice(&x[(bi * t + s) * d..(bi * t + e) * d]);
    }
    y
}

/// One sample's token range with an aligned start is a view: no dispatch, the same values
/// (checked with the rest in `slice_forward_backward`); a batch of two is a copy.
#[test]
fn slice_of_one_sample_is_a_view() {
    let g = ntr::device::gpu();
    let x = upload(&Rng::new(5).vec(2 * 12 * 64, 1.0), &[2, 12, 64]);
    let one = x.view(12 * 64, &[1, 12, 64]).unwrap();
    let before = g.thread_dispatches();
    let y = tk::slice_tokens(&one, 3, 9).unwrap();
    assert_eq!(
        g.thread_dispatches(),
        before,
        "a batch-1 slice dispatched a copy"
    );
    assert_eq!(y.to_vec(), one.to_vec()[3 * 64..9 * 64]);
    let before = g.thread_dispatches();
    let _ = tk::slice_tokens(&x, 3, 9).unwrap();
    assert_eq!(g.thread_dispatches(), before + 1);
}

#[test]
fn slice_forward_backward() {
    let mut rng = Rng::new(11);
    for (b, t, d, s, e) in [
        (3, 10, 7, 2, 9),
        (1, 1, 1, 0, 1),
        (2, 5, 3, 0, 5),
        (3, 300, 2, 17, 299),
        (3, 300, 8, 17, 299),
        (2, 4, 3, 4, 4),
        (1, 6, 8, 2, 5),
        (1, 12, 64, 3, 9),
    ] {
        let what = format!("slice B={b} T={t} D={d} {s}..{e}");
        let x = rng.vec(b * t * d, 1.0);
        let y = tk::slice_tokens(&upload(&x, &[b, t, d]), s, e).unwrap();
        assert_eq!(y.shape(), &[b, e - s, d], "{what}");
        assert_close(
            &what,
            &download(&y),
            &slice_ref(&x, b, t, d, s, e),
            0.0,
            0.0,
        );

        let g = rng.vec(b * (e - s) * d, 1.0);
        let dx = tk::slice_tokens_backward(&upload(&g, &[b, e - s, d]), t, s).unwrap();
        assert_eq!(dx.shape(), &[b, t, d], "{what}");
        let mut want = vec![0.0; x.len()];
        for bi in 0..b {
            for ti in s..e {
                for di in 0..d {
                    want[(bi * t + ti) * d + di] = g[(bi * (e - s) + ti - s) * d + di];
                }
            }
        }
        let loss = |xs: &[Vec<f64>]| dot(&slice_ref(&xs[0], b, t, d, s, e), &g);
        check_grads(&what, &loss, &[x], &[download(&dx)], &[want], &mut rng);
    }
}

#[test]
fn slice_backward_zeroes_a_reused_buffer() {
    // The pool hands back dirty buffers: rows outside the slice must still be 0.
    let junk = Tensor::from_slice(&[7.0; 2 * 6 * 3], &[2, 6, 3]).unwrap();
    drop(junk);
    let dy = Tensor::from_slice(&[1.0; 2 * 2 * 3], &[2, 2, 3]).unwrap();
    let dx = download(&tk::slice_tokens_backward(&dy, 6, 3).unwrap());
    for (i, v) in dx.iter().enumerate() {
        let t = (i / 3) % 6;
        assert_eq!(
            *v,
            if (3..5).contains(&t) { 1.0 } else { 0.0 },
            "element {i}"
        );
    }
}

// ---------------------------------------------------------------- gather

fn gather_ref(
    x: &[f64],
    bx: usize,
    t: usize,
    d: usize,
    idx: &[u32],
    b: usize,
    m: usize,
) -> Vec<f64> {
    let _ = bx;
    let mut y = vec![0.0; b * m * d];
    for bi in 0..b {
        for mi in 0..m {
            let ti = idx[bi * m + mi] as usize;
            if ti < t {
                for di in 0..d {
                    y[(bi * m + mi) * d + di] = x[((bi % bx) * t + ti) * d + di];
                }
            }
        }
    }
    y
}

fn gather_grad_ref(
    g: &[f64],
    bx: usize,
    t: usize,
    d: usize,
    idx: &[u32],
    b: usize,
    m: usize,
) -> Vec<f64> {
    let mut dx = vec![0.0; bx * t * d];
    for bi in 0..b {
        for mi in 0..m {
            let ti = idx[bi * m + mi] as usize;
            if ti < t {
                for di in 0..d {
                    dx[((bi % bx) * t + ti) * d + di] += g[(bi * m + mi) * d + di];
                }
            }
        }
    }
    dx
}

fn check_gather(bx: usize, b: usize, t: usize, m: usize, d: usize, dups: bool, seed: u64) {
    let mut rng = Rng::new(seed);
    let what = format!("gather Bx={bx} B={b} T={t} M={m} D={d} dups={dups}");
    let x = rng.vec(bx * t * d, 1.0);
    let idx: Vec<u32> = (0..b)
        .flat_map(|_| {
            if dups {
                (0..m).map(|_| rng.below(t) as u32).collect::<Vec<_>>()
            } else {
                // distinct indices, like a mask drawn without replacement
                let mut all: Vec<u32> = (0..t as u32).collect();
                for i in (1..all.len()).rev() {
                    all.swap(i, rng.below(i + 1));
                }
                all.truncate(m);
                all
            }
        })
        .collect();
    let tidx = upload_u32(&idx, &[b, m]);
    let y = tk::gather_tokens(&upload(&x, &[bx, t, d]), &tidx).unwrap();
    assert_eq!(y.shape(), &[b, m, d], "{what}");
    assert_close(
        &what,
        &download(&y),
        &gather_ref(&x, bx, t, d, &idx, b, m),
        0.0,
        0.0,
    );

    let g = rng.vec(b * m * d, 1.0);
    let dx = tk::gather_tokens_backward(&upload(&g, &[b, m, d]), &tidx, bx, t).unwrap();
    assert_eq!(dx.shape(), &[bx, t, d], "{what}");
    let loss = |xs: &[Vec<f64>]| dot(&gather_ref(&xs[0], bx, t, d, &idx, b, m), &g);
    let want = gather_grad_ref(&g, bx, t, d, &idx, b, m);
    check_grads(&what, &loss, &[x], &[download(&dx)], &[want], &mut rng);
}

#[test]
fn gather_distinct_indices() {
    check_gather(3, 3, 20, 6, 7, false, 21);
    check_gather(1, 1, 1, 1, 1, false, 22);
    check_gather(2, 2, 300, 90, 3, false, 23);
    // D % 4 == 0: the quads kernels, over more than one workgroup of quads
    check_gather(2, 2, 300, 90, 12, false, 26);
}

#[test]
fn gather_duplicate_indices_sum() {
    // M > T forces many duplicates per row.
    check_gather(3, 3, 5, 17, 7, true, 24);
    check_gather(2, 2, 1, 4, 1, true, 25); // every index is 0
    check_gather(3, 3, 5, 17, 8, true, 27);
}

#[test]
fn gather_from_a_broadcast_table() {
    // E_pos[Omega]: one [T, D] table gathered by per-sample indices; grads summed over B.
    check_gather(1, 3, 12, 5, 7, true, 26);
    check_gather(1, 3, 12, 5, 8, true, 28);
}

#[test]
fn gather_out_of_range_index_gives_zero_row_and_no_gradient() {
    let x = upload(&[1.0, 2.0, 3.0, 4.0], &[1, 2, 2]);
    let idx = upload_u32(&[1, 9, 0], &[1, 3]);
    let y = download(&tk::gather_tokens(&x, &idx).unwrap());
    assert_eq!(y, vec![3.0, 4.0, 0.0, 0.0, 1.0, 2.0]);
    let dy = upload(&[1.0, 1.0, 5.0, 5.0, 2.0, 2.0], &[1, 3, 2]);
    let dx = download(&tk::gather_tokens_backward(&dy, &idx, 1, 2).unwrap());
    assert_eq!(dx, vec![2.0, 2.0, 1.0, 1.0]);
}

#[test]
fn gather_backward_is_deterministic() {
    let mut rng = Rng::new(27);
    let (b, t, m, d) = (2, 7, 40, 5);
    let idx: Vec<u32> = (0..b * m).map(|_| rng.below(t) as u32).collect();
    let g = rng.vec(b * m * d, 1.0);
    let tidx = upload_u32(&idx, &[b, m]);
    let tg = upload(&g, &[b, m, d]);
    let first = tk::gather_tokens_backward(&tg, &tidx, b, t)
        .unwrap()
        .to_vec();
    for _ in 0..3 {
        let again = tk::gather_tokens_backward(&tg, &tidx, b, t)
            .unwrap()
            .to_vec();
        assert!(
            first
                .iter()
                .zip(&again)
                .all(|(a, c)| a.to_bits() == c.to_bits()),
            "gather backward differs between runs"
        );
    }
}

// ---------------------------------------------------------------- mask token

fn mask_ref(x: &[f64], mask: &[u32], token: &[f64], d: usize) -> Vec<f64> {
    x.iter()
        .enumerate()
        .map(|(i, &v)| if mask[i / d] != 0 { token[i % d] } else { v })
        .collect()
}

#[test]
fn mask_tokens_forward_backward() {
    let mut rng = Rng::new(31);
    // 3 * 50 = 150 rows: more than one 64-row chunk of the fused backward.
    // D % 4 == 0: the quads kernel, (3, 50, 8) over two workgroups of quads
    for (b, t, d) in [
        (3, 10, 7),
        (1, 1, 1),
        (3, 50, 7),
        (2, 1, 5),
        (1, 130, 1),
        (3, 50, 8),
        (2, 3, 4),
    ] {
        let what = format!("mask B={b} T={t} D={d}");
        let x = rng.vec(b * t * d, 1.0);
        let token = rng.vec(d, 1.0);
        let mut mask: Vec<u32> = (0..b * t).map(|_| (rng.below(10) < 3) as u32).collect();
        mask[0] = 1; // at least one masked row so dtoken is not trivially 0
        let tmask = upload_u32(&mask, &[b, t]);
        let y = tk::mask_tokens(&upload(&x, &[b, t, d]), &tmask, &upload(&token, &[d])).unwrap();
        assert_close(
            &what,
            &download(&y),
            &mask_ref(&x, &mask, &token, d),
            0.0,
            0.0,
        );

        let g = rng.vec(b * t * d, 1.0);
        let (dx, dtok) = tk::mask_tokens_backward(&upload(&g, &[b, t, d]), &tmask).unwrap();
        assert_eq!(dtok.shape(), &[d], "{what}");
        let dx_want = mask_ref(&g, &mask, &vec![0.0; d], d);
        let mut dtok_want = vec![0.0; d];
        for (i, &gv) in g.iter().enumerate() {
            if mask[i / d] != 0 {
                dtok_want[i % d] += gv;
            }
        }
        let loss = |xs: &[Vec<f64>]| dot(&mask_ref(&xs[0], &mask, &xs[1], d), &g);
        check_grads(
            &what,
            &loss,
            &[x, token],
            &[download(&dx), download(&dtok)],
            &[dx_want, dtok_want],
            &mut rng,
        );
    }
}

#[test]
fn mask_token_accepts_parameter_shape() {
    let x = upload(&[1.0, 2.0, 3.0, 4.0], &[1, 2, 2]);
    let mask = upload_u32(&[0, 1], &[1, 2]);
    let token = upload(&[9.0, 8.0], &[1, 1, 2]);
    let y = download(&tk::mask_tokens(&x, &mask, &token).unwrap());
    assert_eq!(y, vec![1.0, 2.0, 9.0, 8.0]);
}

// ---------------------------------------------------------------- positional embedding

fn pos_ref(x: &[f64], pos: &[f64], t: usize, d: usize, off: usize) -> Vec<f64> {
    let p = pos.len() / d.max(1);
    x.iter()
        .enumerate()
        .map(|(i, &v)| {
            let ti = (i / d) % t;
            if ti >= off && ti < off + p {
                v + pos[(ti - off) * d + i % d]
            } else {
                v
            }
        })
        .collect()
}

#[test]
fn pos_embed_forward_backward() {
    let mut rng = Rng::new(41);
    // (B, T, D, offset, P): patches after scene + cls + registers; whole-sequence add; T = 1.
    for (b, t, d, off, p) in [
        (3, 12, 7, 5, 7),
        (2, 9, 3, 0, 9),
        (1, 1, 1, 0, 1),
        (3, 140, 2, 21, 119),
        // D % 4 == 0: the quads kernel, over several workgroups of quads
        (3, 140, 8, 21, 119),
        (2, 9, 4, 0, 9),
    ] {
        let what = format!("pos B={b} T={t} D={d} off={off} P={p}");
        let x = rng.vec(b * t * d, 1.0);
        let pos = rng.vec(p * d, 1.0);
        let y = tk::add_pos_embed(&upload(&x, &[b, t, d]), &upload(&pos, &[1, p, d]), off).unwrap();
        assert_close(
            &what,
            &download(&y),
            &pos_ref(&x, &pos, t, d, off),
            1e-6,
            1e-6,
        );

        let g = rng.vec(b * t * d, 1.0);
        let tg = upload(&g, &[b, t, d]);
        let (dx, dpos) = tk::add_pos_embed_backward(&tg, p, off).unwrap();
        assert_eq!(dpos.shape(), &[p, d], "{what}");
        let mut dpos_want = vec![0.0; p * d];
        for bi in 0..b {
            for pi in 0..p {
                for di in 0..d {
                    dpos_want[pi * d + di] += g[(bi * t + off + pi) * d + di];
                }
            }
        }
        let loss = |xs: &[Vec<f64>]| dot(&pos_ref(&xs[0], &xs[1], t, d, off), &g);
        check_grads(
            &what,
            &loss,
            &[x, pos],
            &[download(&dx), download(&dpos)],
            &[g.clone(), dpos_want],
            &mut rng,
        );
    }
}

// ---------------------------------------------------------------- LayerScale

#[test]
fn layer_scale_forward_backward() {
    let mut rng = Rng::new(51);
    for (rows, d) in [(30, 7), (1, 1), (1, 7), (200, 3), (129, 1), (3, 384)] {
        let what = format!("layer_scale rows={rows} D={d}");
        let x = rng.vec(rows * d, 1.0);
        let gamma = rng.vec(d, 1.0);
        let fwd = |x: &[f64], gm: &[f64]| -> Vec<f64> {
            x.iter().enumerate().map(|(i, v)| v * gm[i % d]).collect()
        };
        // rank 3 view [1, rows, D]: LayerScale accepts any rank.
        let tx = upload(&x, &[1, rows, d]);
        let tgam = upload(&gamma, &[d]);
        let y = tk::layer_scale(&tx, &tgam).unwrap();
        assert_close(&what, &download(&y), &fwd(&x, &gamma), 1e-6, 1e-6);

        let g = rng.vec(rows * d, 1.0);
        let (dx, dgam) = tk::layer_scale_backward(&tx, &tgam, &upload(&g, &[1, rows, d])).unwrap();
        let dx_want = fwd(&g, &gamma);
        let mut dg_want = vec![0.0; d];
        for i in 0..x.len() {
            dg_want[i % d] += g[i] * x[i];
        }
        let loss = |xs: &[Vec<f64>]| dot(&fwd(&xs[0], &xs[1]), &g);
        check_grads(
            &what,
            &loss,
            &[x.clone(), gamma.clone()],
            &[download(&dx), download(&dgam)],
            &[dx_want, dg_want],
            &mut rng,
        );
    }
}

// ---------------------------------------------------------------- errors

fn err(r: ntr::Result<impl Sized>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

#[track_caller]
fn assert_names(e: &str, parts: &[&str]) {
    for p in parts {
        assert!(e.contains(p), "error {e:?} should mention {p:?}");
    }
}

#[test]
fn shape_errors_name_op_and_shapes() {
    let a = Tensor::zeros(&[2, 3, 4]).unwrap();
    let b = Tensor::zeros(&[2, 3, 5]).unwrap();
    let c = Tensor::zeros(&[3, 1, 4]).unwrap();
    assert_names(
        &err(tk::concat_tokens(&[&a, &b])),
        &["concat_tokens", "[2, 3, 4]", "[2, 3, 5]"],
    );
    assert_names(
        &err(tk::concat_tokens(&[&a, &c])),
        &["concat_tokens", "[3, 1, 4]"],
    );
    assert_names(&err(tk::concat_tokens(&[])), &["concat_tokens"]);
    let flat = Tensor::zeros(&[6, 4]).unwrap();
    assert_names(
        &err(tk::concat_tokens(&[&a, &flat])),
        &["concat_tokens", "[6, 4]"],
    );
    assert_names(
        &err(tk::concat_tokens_backward(&a, &[(2, 1), (2, 1)])),
        &["concat_tokens_backward", "[2, 3, 4]"],
    );
    assert_names(
        &err(tk::slice_tokens(&a, 1, 4)),
        &["slice_tokens", "1..4", "[2, 3, 4]"],
    );
    assert_names(
        &err(tk::slice_tokens_backward(&a, 4, 2)),
        &["slice_tokens_backward", "[2, 3, 4]"],
    );

    let idx = Tensor::from_u32(&[0; 6], &[3, 2]).unwrap();
    assert_names(
        &err(tk::gather_tokens(&a, &idx)),
        &["gather_tokens", "[3, 2]", "[2, 3, 4]"],
    );
    let fidx = Tensor::zeros(&[2, 2]).unwrap();
    assert_names(
        &err(tk::gather_tokens(&a, &fidx)),
        &["gather_tokens", "idx", "U32"],
    );
    let idx2 = Tensor::from_u32(&[0; 4], &[2, 2]).unwrap();
    assert_names(
        &err(tk::gather_tokens_backward(&a, &idx2, 2, 5)),
        &["gather_tokens_backward", "[2, 3, 4]", "[2, 2]"],
    );

    let mask = Tensor::from_u32(&[0; 4], &[2, 2]).unwrap();
    let tok = Tensor::zeros(&[4]).unwrap();
    assert_names(
        &err(tk::mask_tokens(&a, &mask, &tok)),
        &["mask_tokens", "[2, 2]", "[2, 3]"],
    );
    let mask_ok = Tensor::from_u32(&[0; 6], &[2, 3]).unwrap();
    assert_names(
        &err(tk::mask_tokens(&a, &mask_ok, &Tensor::zeros(&[5]).unwrap())),
        &["mask_tokens", "[5]", "[4]"],
    );
    assert_names(
        &err(tk::mask_tokens_backward(&a, &mask)),
        &["mask_tokens_backward", "[2, 2]"],
    );

    let pos = Tensor::zeros(&[2, 4]).unwrap();
    assert_names(
        &err(tk::add_pos_embed(&a, &pos, 2)),
        &["add_pos_embed", "[2, 4]", "[2, 3, 4]"],
    );
    assert_names(
        &err(tk::add_pos_embed(&a, &Tensor::zeros(&[2, 5]).unwrap(), 0)),
        &["add_pos_embed", "[2, 5]"],
    );
    assert_names(
        &err(tk::add_pos_embed_backward(&a, 3, 1)),
        &["add_pos_embed_backward", "[2, 3, 4]"],
    );

    assert_names(
        &err(tk::layer_scale(&a, &Tensor::zeros(&[3]).unwrap())),
        &["layer_scale", "[3]", "[4]"],
    );
    assert_names(
        &err(tk::layer_scale_backward(&a, &tok, &b)),
        &["layer_scale_backward", "[2, 3, 5]", "[2, 3, 4]"],
    );
}

/// `gather_tokens_at` (rows idx + offset, the teacher's patch rows without a slice) equals
/// the gather of the slice from `offset` bit for bit (an index past the end gives zeros), and
/// its autodiff op's gradient matches finite differences.
#[test]
fn gather_at_an_offset() {
    use ntr::autodiff::Graph;
    use ntr::kernels::tokens::{gather_tokens, gather_tokens_at, slice_tokens};
    let mut rng = Rng::new(77);
    let (b, t, d, off) = (2, 9, 5, 4);
    let x = upload(&rng.vec(b * t * d, 1.0), &[b, t, d]);
    let idx = ntr::Tensor::from_u32(&[0, 4, 2, 2, 9, 1], &[b, 3]).unwrap();
    let got = gather_tokens_at(&x, &idx, off).unwrap().to_vec();
    let want = gather_tokens(&slice_tokens(&x, off, t).unwrap(), &idx)
        .unwrap()
        .to_vec();
    assert_eq!(
        got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        want.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    assert!(
        got[4 * d..5 * d].iter().all(|&v| v == 0.0),
        "index 9 + 4 is past the end"
    );
    let p = param(&mut rng, "x", &[b, t, d], 1.0, true);
    let target = upload(&rng.vec(b * 3 * d, 1.0), &[b, 3, d]);
    check_params(&[&p], &|| {
        let g = Graph::new();
        let y = g.gather_tokens_at(&g.param(&p), &idx, off).unwrap();
        let l = loss_of(&g, &y, &target);
        (g, l)
    });
}
