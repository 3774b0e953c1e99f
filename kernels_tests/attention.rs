//! attention.wgsl and attention_scores.wgsl (the same op through materialized scores, the
//! default on CPU adapters; CI reruns this file with NTR_ATTN_SCORES=0 for the fused kernel):
//! fused multi-head attention against a plain f64 softmax-attention reference
//! (per head, full score matrix) for self- and cross-attention, Tq != Tk, sizes that are not
//! multiples of the tiles (and key counts the scores path pads), head dims 8, 20, 64, 7 and
//! 256, with and without a key mask (and a
//! batch whose keys are all masked); backward against central finite differences of the
//! reference (sampled coordinates) and against its analytic gradient; packed qkv against the
//! unpacked op; the backward from the probabilities the forward kept (scores path);
//! determinism; shape errors.
//! Tolerances: O atol 2e-5 rtol 1e-4 and LSE atol 1e-5 rtol 1e-5 (f32 accumulation over Tk
//! keys of O(1) terms); gradients atol 1e-4 rtol 1e-3 vs analytic, atol 2e-4 rtol 2e-3 vs FD
//! (eps 1e-3 in f64, FD error ~1e-6). Packed vs unpacked: atol 1e-6 (same arithmetic).
mod common;
use common::*;
use ntr::kernels::attention::*;
use ntr::Tensor;

#[derive(Clone, Copy, Debug)]
struct Case {
    b: usize,
    tq: usize,
    tk: usize,
    heads: usize,
    dh: usize,
}

impl Case {
    fn width(&self) -> usize {
        self.heads * self.dh
    }
}

/// Reference forward: (O [B, Tq, W], LSE [B, H, Tq]); rows with no valid key: O = 0,
/// LSE = -inf.
fn attn_ref(
    c: Case,
    q: &[f64],
    k: &[f64],
    v: &[f64],
    mask: Option<&[u32]>,
    scale: f64,
) -> (Vec<f64>, Vec<f64>) {
    let w = c.width();
    let mut o = vec![0.0; c.b * c.tq * w];
    let mut lse = vec![f64::NEG_INFINITY; c.b * c.heads * c.tq];
    for b in 0..c.b {
        for h in 0..c.heads {
            for i in 0..c.tq {
                let qi = &q[(b * c.tq + i) * w + h * c.dh..][..c.dh];
                let keys: Vec<usize> = (0..c.tk)
                    .filter(|&j| mask.is_none_or(|m| m[b * c.tk + j] != 0))
                    .collect();
                if keys.is_empty() {
                    continue;
                }
                let s: Vec<f64> = keys
                    .iter()
                    .map(|&j| scale * dot(qi, &k[(b * c.tk + j) * w + h * c.dh..][..c.dh]))
                    .collect();
                let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = s.iter().map(|x| (x - m).exp()).sum();
                lse[(b * c.heads + h) * c.tq + i] = m + z.ln();
                let oi = &mut o[(b * c.tq + i) * w + h * c.dh..][..c.dh];
                for (&j, &sj) in keys.iter().zip(&s) {
                    let pj = (sj - m).exp() / z;
                    for (od, vd) in oi.iter_mut().zip(&v[(b * c.tk + j) * w + h * c.dh..]) {
                        *od += pj * vd;
                    }
                }
            }
        }
    }
    (o, lse)
}

/// Reference analytic gradient (dQ, dK, dV) of sum(O * d_o).
fn attn_grad_ref(
    c: Case,
    q: &[f64],
    k: &[f64],
    v: &[f64],
    d_o: &[f64],
    mask: Option<&[u32]>,
    scale: f64,
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let w = c.width();
    let (o, lse) = attn_ref(c, q, k, v, mask, scale);
    let (mut dq, mut dk, mut dv) = (vec![0.0; q.len()], vec![0.0; k.len()], vec![0.0; v.len()]);
    for b in 0..c.b {
        for h in 0..c.heads {
            for i in 0..c.tq {
                let l = lse[(b * c.heads + h) * c.tq + i];
                if l == f64::NEG_INFINITY {
                    continue;
                }
                let qo = (b * c.tq + i) * w + h * c.dh;
                let drow = dot(&d_o[qo..][..c.dh], &o[qo..][..c.dh]);
                for j in 0..c.tk {
                    if mask.is_some_and(|m| m[b * c.tk + j] == 0) {
                        continue;
                    }
                    let ko = (b * c.tk + j) * w + h * c.dh;
                    let p = (scale * dot(&q[qo..][..c.dh], &k[ko..][..c.dh]) - l).exp();
                    let dp = dot(&d_o[qo..][..c.dh], &v[ko..][..c.dh]);
                    let ds = p * (dp - drow);
                    for d in 0..c.dh {
                        dq[qo + d] += scale * ds * k[ko + d];
                        dk[ko + d] += scale * ds * q[qo + d];
                        dv[ko + d] += p * d_o[qo + d];
                    }
                }
            }
        }
    }
    (dq, dk, dv)
}

/// Compare LSE, where -inf must match exactly.
#[track_caller]
fn assert_lse(what: &str, got: &[f64], want: &[f64]) {
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        if w == f64::NEG_INFINITY {
            assert_eq!(g, w, "{what}: lse[{i}] of a fully masked row");
        }
    }
    let finite = |v: &[f64]| -> Vec<f64> { v.iter().map(|&x| x.max(-1e300)).collect() };
    assert_close(what, &finite(got), &finite(want), 1e-5, 1e-5);
}

struct Inputs {
    q: Vec<f64>,
    k: Vec<f64>,
    v: Vec<f64>,
    d_o: Vec<f64>,
    mask: Option<Vec<u32>>,
}

fn inputs(rng: &mut Rng, c: Case, masked: bool) -> Inputs {
    let w = c.width();
    let mask = masked.then(|| {
        let mut m: Vec<u32> = (0..c.b * c.tk)
            .map(|_| (rng.below(4) != 0) as u32)
            .collect();
        // batch 0 keeps key 0; the last batch (when B > 1) has every key masked
        m[0] = 1;
        if c.b > 1 {
            m[(c.b - 1) * c.tk..].fill(0);
        }
        m
    });
    Inputs {
        // q scaled up so the softmax is far from uniform
        q: rng.vec(c.b * c.tq * w, 2.0),
        k: rng.vec(c.b * c.tk * w, 1.0),
        v: rng.vec(c.b * c.tk * w, 1.0),
        d_o: rng.vec(c.b * c.tq * w, 1.0),
        mask,
    }
}

/// Forward, LSE and (when `grads`) backward of one case against the reference.
fn check(c: Case, masked: bool, grads: bool, seed: u64) {
    let mut rng = Rng::new(seed);
    let x = inputs(&mut rng, c, masked);
    let w = c.width();
    let scale = 1.0 / (c.dh as f64).sqrt();
    let (tq, tk, tv) = (
        upload(&x.q, &[c.b, c.tq, w]),
        upload(&x.k, &[c.b, c.tk, w]),
        upload(&x.v, &[c.b, c.tk, w]),
    );
    let tm = x
        .mask
        .as_ref()
        .map(|m| Tensor::from_u32(m, &[c.b, c.tk]).unwrap());
    let mask = x.mask.as_deref();
    let (o, lse) = attention_forward(&tq, &tk, &tv, c.heads, tm.as_ref(), None).unwrap();
    assert_eq!(o.shape(), [c.b, c.tq, w]);
    assert_eq!(lse.shape(), [c.b, c.heads, c.tq]);
    let (o_ref, lse_ref) = attn_ref(c, &x.q, &x.k, &x.v, mask, scale);
    let tag = format!("{c:?} masked={masked}");
    assert_close(&format!("O {tag}"), &download(&o), &o_ref, 2e-5, 1e-4);
    assert_lse(&format!("LSE {tag}"), &download(&lse), &lse_ref);
    if !grads {
        return;
    }
    let tdo = upload(&x.d_o, &[c.b, c.tq, w]);
    let (dq, dk, dv) =
        attention_backward(&tq, &tk, &tv, &o, &lse, &tdo, c.heads, tm.as_ref(), None).unwrap();
    let got = [download(&dq), download(&dk), download(&dv)];
    let (gq, gk, gv) = attn_grad_ref(c, &x.q, &x.k, &x.v, &x.d_o, mask, scale);
    let want = [gq, gk, gv];
    // the forward that keeps its probabilities (scores path, one chunk) and the backward
    // that reads them instead of recomputing S = Q K^T: the same O and LSE, the gradients
    // against the reference
    let (ko, klse, p) =
        attention_forward_keeping(&tq, &tk, &tv, c.heads, tm.as_ref(), None).unwrap();
    assert_close(&format!("kept O {tag}"), &download(&ko), &o_ref, 2e-5, 1e-4);
    assert_lse(&format!("kept LSE {tag}"), &download(&klse), &lse_ref);
    let saved = Saved {
        o: &ko,
        lse: &klse,
        d_o: &tdo,
        p: p.as_ref(),
    };
    let kept =
        attention_backward_needed(&tq, &tk, &tv, saved, c.heads, tm.as_ref(), None, [true; 3])
            .unwrap();
    for (n, name) in ["dQ", "dK", "dV"].iter().enumerate() {
        let g = download(kept[n].as_ref().unwrap());
        let what = format!("{name} from kept P (kept: {}) {tag}", p.is_some());
        assert_close(&what, &g, &want[n], 1e-4, 1e-3);
    }
    for (n, name) in ["dQ", "dK", "dV"].iter().enumerate() {
        assert_close(
            &format!("{name} vs analytic {tag}"),
            &got[n],
            &want[n],
            1e-4,
            1e-3,
        );
        let base = [&x.q, &x.k, &x.v];
        let loss = |t: &[f64]| {
            let mut a = [x.q.clone(), x.k.clone(), x.v.clone()];
            a[n] = t.to_vec();
            dot(&attn_ref(c, &a[0], &a[1], &a[2], mask, scale).0, &x.d_o)
        };
        let coords = sample_coords(&mut rng, base[n].len(), 16);
        let fd = finite_diff(&loss, base[n], 1e-3, Some(&coords));
        assert_close(
            &format!("{name} vs FD {tag}"),
            &pick(&got[n], &coords),
            &pick(&fd, &coords),
            2e-4,
            2e-3,
        );
    }
}

fn case(b: usize, tq: usize, tk: usize, heads: usize, dh: usize) -> Case {
    Case {
        b,
        tq,
        tk,
        heads,
        dh,
    }
}

/// Shapes that take the materialized-scores path on CPU adapters (Tk and Dh multiples of 4;
/// `.ci/test` reruns this file with NTR_ATTN_SCORES=0 for the fused kernel): with texture
/// copies (widths and Tk multiples of 64), with storage reads, masked (the last batch entry
/// fully masked) and not.
#[test]
fn scores_path_shapes() {
    check(case(2, 67, 128, 4, 16), true, true, 10);
    check(case(3, 9, 20, 3, 8), true, true, 11);
    check(case(1, 33, 64, 2, 32), false, true, 12);
    // `.ci/test` reruns with NTR_ATTN_SCORE_BYTES=50000: this batch of 3 then goes in
    // chunks of 2 and 1 entries
    check(case(3, 40, 64, 2, 16), true, true, 13);
}

/// Tk not a multiple of 4 with Dh one: on CPU adapters the scores path pads the keys with
/// zero rows that the score kernels never attend (the reconstruction decoder's 33 queries,
/// 2 heads of 64, are the model's case), masked and not; 7 batch entries go in chunks under
/// `.ci/test`'s NTR_ATTN_SCORE_BYTES=50000. The packed form is checked in
/// `packed_matches_unpacked`.
#[test]
fn padded_keys_shapes() {
    check(case(2, 33, 33, 2, 64), false, true, 15);
    check(case(7, 10, 13, 2, 8), true, true, 16);
    check(case(1, 4, 1, 1, 4), false, true, 17);
}

#[test]
fn self_attention_odd_sizes() {
    check(case(2, 67, 67, 2, 8), false, true, 1);
    check(case(1, 5, 5, 3, 20), true, true, 2);
}

#[test]
fn cross_attention_tq_ne_tk() {
    check(case(1, 5, 130, 3, 20), false, true, 3);
    check(case(2, 67, 3, 2, 64), true, true, 4);
    check(case(1, 1, 1, 1, 64), false, true, 5);
    check(case(2, 1, 130, 1, 8), true, true, 6);
}

#[test]
fn head_dims_not_multiple_of_four_and_wide() {
    check(case(1, 9, 11, 2, 7), true, true, 7);
    check(case(1, 6, 5, 1, 256), false, true, 8);
}

#[test]
fn long_sequence_forward_and_backward() {
    // one long key axis with several key blocks per invocation and several query workgroups
    let c = case(1, 300, 300, 1, 64);
    check(c, true, false, 9);
    let mut rng = Rng::new(10);
    let c = case(1, 160, 301, 2, 64);
    let x = inputs(&mut rng, c, false);
    let w = c.width();
    let (tq, tk, tv, tdo) = (
        upload(&x.q, &[1, c.tq, w]),
        upload(&x.k, &[1, c.tk, w]),
        upload(&x.v, &[1, c.tk, w]),
        upload(&x.d_o, &[1, c.tq, w]),
    );
    let (o, lse) = attention_forward(&tq, &tk, &tv, c.heads, None, Some(0.3)).unwrap();
    let (dq, dk, dv) =
        attention_backward(&tq, &tk, &tv, &o, &lse, &tdo, c.heads, None, Some(0.3)).unwrap();
    let (gq, gk, gv) = attn_grad_ref(c, &x.q, &x.k, &x.v, &x.d_o, None, 0.3);
    assert_close(
        "long O",
        &download(&o),
        &attn_ref(c, &x.q, &x.k, &x.v, None, 0.3).0,
        2e-5,
        1e-4,
    );
    assert_close("long dQ", &download(&dq), &gq, 1e-4, 1e-3);
    assert_close("long dK", &download(&dk), &gk, 1e-4, 1e-3);
    assert_close("long dV", &download(&dv), &gv, 1e-4, 1e-3);
}

#[test]
fn fully_masked_rows_are_zero_not_nan() {
    let c = case(2, 4, 6, 2, 8);
    let mut rng = Rng::new(12);
    let x = inputs(&mut rng, c, true); // batch 1 has no valid key
    let w = c.width();
    let (tq, tk, tv, tdo) = (
        upload(&x.q, &[2, 4, w]),
        upload(&x.k, &[2, 6, w]),
        upload(&x.v, &[2, 6, w]),
        upload(&x.d_o, &[2, 4, w]),
    );
    let m = Tensor::from_u32(x.mask.as_ref().unwrap(), &[2, 6]).unwrap();
    let (o, lse) = attention_forward(&tq, &tk, &tv, 2, Some(&m), None).unwrap();
    let (dq, dk, dv) =
        attention_backward(&tq, &tk, &tv, &o, &lse, &tdo, 2, Some(&m), None).unwrap();
    let half = |t: &Tensor| download(t)[t.numel() / 2..].to_vec();
    assert!(half(&o).iter().all(|&v| v == 0.0), "O of masked batch");
    assert!(
        half(&lse).iter().all(|&v| v == f64::NEG_INFINITY),
        "LSE of masked batch"
    );
    for (name, g) in [("dQ", &dq), ("dK", &dk), ("dV", &dv)] {
        assert!(half(g).iter().all(|&v| v == 0.0), "{name} of masked batch");
        assert!(download(g).iter().all(|v| v.is_finite()), "{name} finite");
    }
    // masked keys of batch 0 get zero dK, dV
    let mk = x.mask.as_ref().unwrap();
    let dkv = download(&dk);
    for j in (0..6).filter(|&j| mk[j] == 0) {
        assert!(
            dkv[j * w..(j + 1) * w].iter().all(|&v| v == 0.0),
            "dK of masked key {j}"
        );
    }
}

/// [B, T, 3D] from three [B, T, D].
fn pack(q: &[f64], k: &[f64], v: &[f64], d: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(q.len() * 3);
    for ((a, b), c) in q.chunks(d).zip(k.chunks(d)).zip(v.chunks(d)) {
        out.extend_from_slice(a);
        out.extend_from_slice(b);
        out.extend_from_slice(c);
    }
    out
}

#[test]
fn packed_matches_unpacked() {
    for (c, masked) in [
        (case(2, 37, 37, 3, 8), false),
        (case(2, 9, 9, 2, 20), true),
        (case(3, 33, 33, 2, 16), true),
    ] {
        let mut rng = Rng::new(13);
        let x = inputs(&mut rng, c, masked);
        let w = c.width();
        let sh = [c.b, c.tq, w];
        let (tq, tk, tv, tdo) = (
            upload(&x.q, &sh),
            upload(&x.k, &sh),
            upload(&x.v, &sh),
            upload(&x.d_o, &sh),
        );
        let tm = x
            .mask
            .as_ref()
            .map(|m| Tensor::from_u32(m, &[c.b, c.tk]).unwrap());
        let qkv = upload(&pack(&x.q, &x.k, &x.v, w), &[c.b, c.tq, 3 * w]);
        let (o, lse) = attention_forward(&tq, &tk, &tv, c.heads, tm.as_ref(), None).unwrap();
        let (po, plse) = attention_packed_forward(&qkv, c.heads, tm.as_ref(), None).unwrap();
        assert_close("packed O", &download(&po), &download(&o), 1e-6, 0.0);
        assert_lse("packed LSE", &download(&plse), &download(&lse));
        let (dq, dk, dv) =
            attention_backward(&tq, &tk, &tv, &o, &lse, &tdo, c.heads, tm.as_ref(), None).unwrap();
        let dqkv =
            attention_packed_backward(&qkv, &po, &plse, &tdo, c.heads, tm.as_ref(), None).unwrap();
        assert_eq!(dqkv.shape(), qkv.shape());
        let want = pack(&download(&dq), &download(&dk), &download(&dv), w);
        assert_close("packed dqkv", &download(&dqkv), &want, 1e-6, 0.0);
        // and against the reference, so a shared bug cannot hide
        let (gq, gk, gv) = attn_grad_ref(
            c,
            &x.q,
            &x.k,
            &x.v,
            &x.d_o,
            x.mask.as_deref(),
            1.0 / (c.dh as f64).sqrt(),
        );
        assert_close(
            "packed dqkv vs analytic",
            &download(&dqkv),
            &pack(&gq, &gk, &gv, w),
            1e-4,
            1e-3,
        );
        // with the probabilities kept by the forward (scores path)
        let (ko, klse, p) =
            attention_packed_forward_keeping(&qkv, c.heads, tm.as_ref(), None).unwrap();
        assert_close("kept packed O", &download(&ko), &download(&o), 1e-6, 0.0);
        let kept = attention_packed_backward_saved(
            &qkv,
            &ko,
            &klse,
            p.as_ref(),
            &tdo,
            c.heads,
            tm.as_ref(),
            None,
        )
        .unwrap();
        assert_close(
            "kept packed dqkv vs analytic",
            &download(&kept),
            &pack(&gq, &gk, &gv, w),
            1e-4,
            1e-3,
        );
    }
}

#[test]
fn deterministic() {
    let c = case(1, 70, 70, 2, 64);
    let mut rng = Rng::new(14);
    let x = inputs(&mut rng, c, false);
    let sh = [1, 70, 128];
    let (tq, tk, tv, tdo) = (
        upload(&x.q, &sh),
        upload(&x.k, &sh),
        upload(&x.v, &sh),
        upload(&x.d_o, &sh),
    );
    let run = || {
        let (o, lse) = attention_forward(&tq, &tk, &tv, 2, None, None).unwrap();
        let (dq, dk, dv) =
            attention_backward(&tq, &tk, &tv, &o, &lse, &tdo, 2, None, None).unwrap();
        [o, lse, dq, dk, dv].map(|t| t.to_vec())
    };
    let (a, b) = (run(), run());
    for (x, y) in a.iter().zip(&b) {
        assert!(x.iter().zip(y).all(|(u, v)| u.to_bits() == v.to_bits()));
    }
}

#[test]
fn shape_errors_name_op_and_shapes() {
    let t = |s: &[usize]| Tensor::zeros(s).unwrap();
    let err = |r: ntr::Result<(Tensor, Tensor)>| r.unwrap_err().to_string();
    let (q, k) = (t(&[2, 5, 12]), t(&[2, 7, 12]));
    let e = err(attention_forward(&q, &k, &k, 5, None, None));
    assert!(
        e.contains("attention_forward") && e.contains("5 heads") && e.contains("[2, 5, 12]"),
        "{e}"
    );
    let e = err(attention_forward(
        &q,
        &t(&[1, 7, 12]),
        &t(&[1, 7, 12]),
        2,
        None,
        None,
    ));
    assert!(
        e.contains("attention_forward") && e.contains("[1, 7, 12]"),
        "{e}"
    );
    let e = err(attention_forward(&q, &k, &t(&[2, 6, 12]), 2, None, None));
    assert!(e.contains("[2, 6, 12]"), "{e}");
    let bad_mask = Tensor::from_u32(&[1; 14], &[2, 7, 1]).unwrap();
    let e = err(attention_forward(&q, &k, &k, 2, Some(&bad_mask), None));
    assert!(
        e.contains("key mask") && e.contains("[2, 7, 1]") && e.contains("[2, 7]"),
        "{e}"
    );
    let e = err(attention_forward(&q, &k, &k, 2, Some(&t(&[2, 7])), None));
    assert!(e.contains("key mask") && e.contains("U32"), "{e}");
    let e = err(attention_forward(&t(&[5, 12]), &k, &k, 2, None, None));
    assert!(e.contains("[5, 12]"), "{e}");
    let e = err(attention_forward(
        &t(&[1, 2, 514]),
        &t(&[1, 2, 514]),
        &t(&[1, 2, 514]),
        2,
        None,
        None,
    ));
    assert!(e.contains("head dim 257"), "{e}");
    let e = err(attention_packed_forward(&t(&[1, 4, 13]), 1, None, None));
    assert!(
        e.contains("attention_packed_forward") && e.contains("[1, 4, 13]"),
        "{e}"
    );
    let (o, lse) = attention_forward(&q, &k, &k, 2, None, None).unwrap();
    let e = attention_backward(&q, &k, &k, &o, &t(&[2, 5, 2]), &o, 2, None, None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("attention_backward") && e.contains("lse") && e.contains("[2, 2, 5]"),
        "{e}"
    );
    let e = attention_backward(&q, &k, &k, &o, &lse, &t(&[2, 5, 11]), 2, None, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("d_o") && e.contains("[2, 5, 11]"), "{e}");
}

/// `attention_packed_prefix_*` (the encoder's last block: only the scene tokens' queries):
/// O, LSE and the packed gradient against the reference restricted to the first rows (the
/// q gradient of the other rows zero), with a key mask, Tk a multiple of 4 and not; with
/// NTR_ATTN_SCORES=0 the fused kernel's fallback (the full attention, sliced).
#[test]
fn prefix_queries_match_the_reference() {
    for (c, rows, masked) in [
        (case(3, 24, 24, 2, 16), 5, true),
        (case(2, 33, 33, 2, 8), 16, false),
        (case(1, 8, 8, 1, 4), 8, true),
    ] {
        let mut rng = Rng::new(31);
        let x = inputs(&mut rng, c, masked);
        let w = c.width();
        let qkv = upload(&pack(&x.q, &x.k, &x.v, w), &[c.b, c.tq, 3 * w]);
        let tm = x
            .mask
            .as_ref()
            .map(|m| Tensor::from_u32(m, &[c.b, c.tk]).unwrap());
        let scale = 1.0 / (c.dh as f64).sqrt();
        let (o, lse, p) =
            attention_packed_prefix_forward_keeping(&qkv, rows, c.heads, tm.as_ref(), None)
                .unwrap();
        assert_eq!(o.shape(), [c.b, rows, w]);
        assert_eq!(lse.shape(), [c.b, c.heads, rows]);
        let (o_ref, lse_ref) = attn_ref(c, &x.q, &x.k, &x.v, x.mask.as_deref(), scale);
        let first = |v: &[f64], per: usize, blocks: usize| -> Vec<f64> {
            (0..blocks)
                .flat_map(|b| v[b * c.tq * per..][..rows * per].to_vec())
                .collect()
        };
        let tag = format!("{c:?} rows={rows}");
        assert_close(
            &format!("prefix O {tag}"),
            &download(&o),
            &first(&o_ref, w, c.b),
            2e-5,
            1e-4,
        );
        assert_lse(
            &format!("prefix LSE {tag}"),
            &download(&lse),
            &first(&lse_ref, 1, c.b * c.heads),
        );
        // upstream gradient on the first rows only: the reference's with zeros elsewhere
        let mut d_o = vec![0.0; c.b * c.tq * w];
        let small = rng.vec(c.b * rows * w, 1.0);
        for b in 0..c.b {
            d_o[b * c.tq * w..][..rows * w].copy_from_slice(&small[b * rows * w..][..rows * w]);
        }
        let tdo = upload(&small, &[c.b, rows, w]);
        let dqkv = attention_packed_prefix_backward_saved(
            &qkv,
            rows,
            &o,
            &lse,
            p.as_ref(),
            &tdo,
            c.heads,
            tm.as_ref(),
            None,
        )
        .unwrap();
        assert_eq!(dqkv.shape(), qkv.shape());
        let (gq, gk, gv) = attn_grad_ref(c, &x.q, &x.k, &x.v, &d_o, x.mask.as_deref(), scale);
        assert_close(
            &format!("prefix dqkv {tag}"),
            &download(&dqkv),
            &pack(&gq, &gk, &gv, w),
            1e-4,
            1e-3,
        );
    }
}

/// `attention_packed_queries_forward` (the teacher's last block: queries gathered from the
/// packed qkv at some rows, every token a key) against the reference's rows, masked, Tk a
/// multiple of 4 and not.
#[test]
fn gathered_queries_match_the_reference() {
    for (c, masked) in [
        (case(3, 24, 24, 2, 16), true),
        (case(2, 33, 33, 2, 8), false),
    ] {
        let mut rng = Rng::new(32);
        let x = inputs(&mut rng, c, masked);
        let w = c.width();
        let packed_all = pack(&x.q, &x.k, &x.v, w);
        let qkv = upload(&packed_all, &[c.b, c.tq, 3 * w]);
        let tm = x
            .mask
            .as_ref()
            .map(|m| Tensor::from_u32(m, &[c.b, c.tk]).unwrap());
        let rows: Vec<usize> = vec![c.tq - 1, 2, 2, 0, 5];
        let gathered: Vec<f64> = (0..c.b)
            .flat_map(|b| {
                rows.iter()
                    .flat_map(|&r| packed_all[(b * c.tq + r) * 3 * w..][..3 * w].to_vec())
                    .collect::<Vec<_>>()
            })
            .collect();
        let queries = upload(&gathered, &[c.b, rows.len(), 3 * w]);
        let (o, lse) =
            attention_packed_queries_forward(&qkv, &queries, c.heads, tm.as_ref(), None).unwrap();
        let scale = 1.0 / (c.dh as f64).sqrt();
        let (o_ref, lse_ref) = attn_ref(c, &x.q, &x.k, &x.v, x.mask.as_deref(), scale);
        let want_o: Vec<f64> = (0..c.b)
            .flat_map(|b| {
                rows.iter()
                    .flat_map(|&r| o_ref[(b * c.tq + r) * w..][..w].to_vec())
                    .collect::<Vec<_>>()
            })
            .collect();
        let want_lse: Vec<f64> = (0..c.b * c.heads)
            .flat_map(|bh| {
                rows.iter()
                    .map(|&r| lse_ref[bh * c.tq + r])
                    .collect::<Vec<_>>()
            })
            .collect();
        assert_close(
            &format!("gathered O {c:?}"),
            &download(&o),
            &want_o,
            2e-5,
            1e-4,
        );
        assert_lse(&format!("gathered LSE {c:?}"), &download(&lse), &want_lse);
    }
}
