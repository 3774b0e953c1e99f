//! dropout.wgsl: element dropout and drop-path. The kept mask is checked bit-for-bit against a
//! host mirror of the counter hash (pcg4d), and statistically: kept fraction, E[y] = x and
//! independence of neighbouring units within 5 sigma on 100k units. Backward against the
//! forward's own mask, the analytic gradient and central FD (eps 1e-3) of the f64 reference.
//! Tolerances: forward and backward values must equal the f32 product x * scale exactly
//! (one rounding, same on both sides); FD atol 1e-4 rtol 1e-4 (the loss is linear in x).
mod common;
use common::*;
use ntr::kernels::dropout as dr;
use ntr::Tensor;

/// Host mirror of shaders/dropout.wgsl's pcg4d (lane x).
fn pcg4d_x(v: [u32; 4]) -> u32 {
    let mut v = v.map(|a| a.wrapping_mul(1664525).wrapping_add(1013904223));
    let round = |v: &mut [u32; 4]| {
        v[0] = v[0].wrapping_add(v[1].wrapping_mul(v[3]));
        v[1] = v[1].wrapping_add(v[2].wrapping_mul(v[0]));
        v[2] = v[2].wrapping_add(v[0].wrapping_mul(v[1]));
        v[3] = v[3].wrapping_add(v[1].wrapping_mul(v[2]));
    };
    round(&mut v);
    for a in &mut v {
        *a ^= *a >> 16;
    }
    round(&mut v);
    v[0]
}

/// Whether unit `u` is kept, exactly as the kernel decides.
fn keep(u: usize, p: f32, seed: u64, step: u32, salt: u32) -> bool {
    let h = pcg4d_x([u as u32, step, seed as u32, (seed >> 32) as u32 ^ salt]);
    h >= dr::keep_threshold(p)
}

/// f64 reference: y = x * keep(i / per) * scale, with scale rounded to f32 as the kernel has it.
fn dropout_ref(x: &[f64], per: usize, p: f32, seed: u64, step: u32, salt: u32) -> Vec<f64> {
    let scale = (1.0 / (1.0 - p)) as f64;
    x.iter()
        .enumerate()
        .map(|(i, &v)| {
            if keep(i / per, p, seed, step, salt) {
                v * scale
            } else {
                0.0
            }
        })
        .collect()
}

/// The f32 product the kernel computes, for exact comparison.
fn f32_ref(y: &[f64]) -> Vec<f64> {
    y.iter().map(|&v| v as f32 as f64).collect()
}

fn nonzero_x(rng: &mut Rng, n: usize) -> Vec<f64> {
    rng.vec(n, 1.0)
        .into_iter()
        .map(|v| if v.abs() < 1e-3 { 0.5 } else { v })
        .collect()
}

type Op = fn(&Tensor, f32, u64, u32) -> ntr::Result<Tensor>;

/// Forward equals the host mirror exactly; backward equals mask * dy * scale, the analytic
/// gradient, and FD of the reference.
fn check_against_mirror(shape: &[usize], per: usize, salt: u32, fwd: Op, bwd: Op, seed: u64) {
    let mut rng = Rng::new(seed);
    let n: usize = shape.iter().product();
    let what = format!("{shape:?} per={per} salt={salt:#x}");
    for (p, s, step) in [
        (0.1f32, 0x1234_5678_9abc_def0u64, 0u32),
        (0.5, 7, 3),
        (0.9, u64::MAX, 123456),
    ] {
        let x = nonzero_x(&mut rng, n);
        let y = download(&fwd(&upload(&x, shape), p, s, step).unwrap());
        let want = dropout_ref(&x, per, p, s, step, salt);
        assert_close(
            &format!("{what} p={p} forward"),
            &y,
            &f32_ref(&want),
            0.0,
            0.0,
        );

        let g = rng.vec(n, 1.0);
        let dx = download(&bwd(&upload(&g, shape), p, s, step).unwrap());
        // the forward's own mask: y != 0 exactly where kept (x has no zeros)
        let scale = (1.0 / (1.0 - p)) as f64;
        let from_fwd: Vec<f64> = y
            .iter()
            .zip(&g)
            .map(|(&yv, &gv)| {
                if yv != 0.0 {
                    (gv * scale) as f32 as f64
                } else {
                    0.0
                }
            })
            .collect();
        assert_close(
            &format!("{what} p={p} backward vs forward mask"),
            &dx,
            &from_fwd,
            0.0,
            0.0,
        );
        let analytic = dropout_ref(&g, per, p, s, step, salt);
        assert_close(
            &format!("{what} p={p} backward vs analytic"),
            &dx,
            &analytic,
            1e-6,
            1e-6,
        );
        let loss = |x: &[f64]| dot(&dropout_ref(x, per, p, s, step, salt), &g);
        let coords = sample_coords(&mut rng, n, 40);
        let fd = finite_diff(&loss, &x, 1e-3, Some(&coords));
        assert_close(
            &format!("{what} p={p} backward vs FD"),
            &pick(&dx, &coords),
            &pick(&fd, &coords),
            1e-4,
            1e-4,
        );
    }
}

#[test]
fn dropout_matches_host_mirror() {
    // [3000]: the quads kernel over three workgroups
    for shape in [vec![1], vec![7], vec![3, 5, 7], vec![1000], vec![3000]] {
        check_against_mirror(&shape, 1, 0, dr::dropout, dr::dropout_backward, 1);
    }
}

#[test]
fn drop_path_matches_host_mirror() {
    // [40, 8, 7]: the quads kernel over three workgroups
    for shape in [
        vec![3, 5, 7],
        vec![1, 1, 1],
        vec![40, 1, 7],
        vec![16, 3, 1],
        vec![40, 8, 7],
    ] {
        let per = shape[1] * shape[2];
        check_against_mirror(
            &shape,
            per,
            dr::DROP_PATH_SALT,
            dr::drop_path,
            dr::drop_path_backward,
            2,
        );
    }
}

#[test]
fn drop_path_drops_whole_samples() {
    let (b, t, d) = (64, 5, 7);
    let y = dr::drop_path(
        &Tensor::from_slice(&vec![1.0; b * t * d], &[b, t, d]).unwrap(),
        0.5,
        9,
        1,
    )
    .unwrap()
    .to_vec();
    let mut dropped = 0;
    for blk in y.chunks(t * d) {
        assert!(
            blk.iter().all(|&v| v == blk[0]),
            "a sample block is partly dropped"
        );
        assert!(
            blk[0] == 0.0 || blk[0] == 2.0,
            "kept value {} should be 1/(1-p) = 2",
            blk[0]
        );
        dropped += (blk[0] == 0.0) as usize;
    }
    assert!(
        dropped > 10 && dropped < 54,
        "{dropped} of 64 samples dropped at p = 0.5"
    );
}

/// Statistics of y = dropout(ones) on `n` units: kept fraction, mean of y, and the fraction of
/// neighbouring pairs both kept, each within 5 sigma.
fn check_statistics(op: Op, shape: &[usize], p: f32, seed: u64) {
    let n = shape[0];
    let ones = Tensor::from_slice(&vec![1.0; shape.iter().product()], shape).unwrap();
    let y = op(&ones, p, seed, 5).unwrap().to_vec();
    let per = y.len() / n;
    let kept: Vec<bool> = y.chunks(per).map(|c| c[0] != 0.0).collect();
    let q = 1.0 - p as f64;
    let nf = n as f64;
    let frac = kept.iter().filter(|&&k| k).count() as f64 / nf;
    let sigma = (q * (1.0 - q) / nf).sqrt();
    assert!(
        (frac - q).abs() < 5.0 * sigma,
        "p={p}: kept {frac}, expected {q} +- {sigma}"
    );
    // E[y] = x = 1: y is 1/q with probability q
    let mean = y.iter().step_by(per).map(|&v| v as f64).sum::<f64>() / nf;
    let sigma_mean = ((1.0 - q) / q / nf).sqrt();
    assert!(
        (mean - 1.0).abs() < 5.0 * sigma_mean,
        "p={p}: E[y] = {mean}, expected 1 +- {sigma_mean}"
    );
    // neighbours independent: P(both kept) = q^2
    let pairs = n - 1;
    let both = kept.windows(2).filter(|w| w[0] && w[1]).count() as f64 / pairs as f64;
    let sigma_pair = (q * q * (1.0 - q * q) / pairs as f64).sqrt();
    assert!(
        (both - q * q).abs() < 5.0 * sigma_pair,
        "p={p}: neighbours both kept {both}, expected {} +- {sigma_pair}",
        q * q
    );
}

#[test]
fn dropout_statistics_on_100k_elements() {
    for (p, seed) in [(0.1, 1), (0.2, 2), (0.5, 3), (0.9, 4)] {
        check_statistics(dr::dropout, &[100_000], p, seed);
    }
}

#[test]
fn drop_path_statistics_on_100k_samples() {
    for (p, seed) in [(0.2, 5), (0.5, 6)] {
        check_statistics(dr::drop_path, &[100_000, 1, 2], p, seed);
    }
}

#[test]
fn same_seed_same_mask_other_seed_or_step_other_mask() {
    let n = 10_000;
    let x = Tensor::from_slice(&vec![1.0; n], &[n]).unwrap();
    let bits = |seed, step| -> Vec<u32> {
        dr::dropout(&x, 0.5, seed, step)
            .unwrap()
            .to_vec()
            .iter()
            .map(|v| v.to_bits())
            .collect()
    };
    let a = bits(42, 1);
    assert_eq!(a, bits(42, 1), "same (seed, step) must give the same mask");
    let differ = |b: &[u32]| a.iter().zip(b).filter(|(x, y)| x != y).count();
    // independent masks at p = 0.5 differ in about half the positions
    for (what, other) in [
        ("seed", bits(43, 1)),
        ("step", bits(42, 2)),
        ("high seed word", bits(42 | 1 << 40, 1)),
    ] {
        let d = differ(&other);
        assert!(
            d > n * 4 / 10 && d < n * 6 / 10,
            "another {what}: {d} of {n} differ"
        );
    }
    // dropout and drop-path with one seed are decorrelated by the salt
    let dp = dr::drop_path(&x.reshape(&[n, 1]).unwrap(), 0.5, 42, 1)
        .unwrap()
        .to_vec();
    let d = differ(&dp.iter().map(|v| v.to_bits()).collect::<Vec<_>>());
    assert!(
        d > n * 4 / 10 && d < n * 6 / 10,
        "drop-path vs dropout: {d} of {n} differ"
    );
}

#[test]
fn p_zero_is_identity_and_bad_p_errors() {
    let x = upload(&[1.0, -2.0, 3.0], &[3]);
    for op in [
        dr::dropout as Op,
        dr::dropout_backward,
        dr::drop_path,
        dr::drop_path_backward,
    ] {
        assert_eq!(download(&op(&x, 0.0, 1, 1).unwrap()), vec![1.0, -2.0, 3.0]);
        for p in [1.0, -0.1, f32::NAN, 2.0] {
            let e = op(&x, p, 1, 1).unwrap_err().to_string();
            assert!(e.contains("p =") && e.contains("[0, 1)"), "{e}");
        }
    }
    let e = dr::dropout(&x, 1.0, 1, 1).unwrap_err().to_string();
    assert!(e.contains("dropout"), "{e}");
    let u = Tensor::from_u32(&[1, 2], &[2]).unwrap();
    let e = dr::dropout(&u, 0.5, 1, 1).unwrap_err().to_string();
    assert!(e.contains("dropout") && e.contains("U32"), "{e}");
}

/// The residual branch in one kernel (x + drop_path(dropout(h)) and its gradient) has the bits
/// of the composed kernels, with either probability 0, NaNs in h and dy kept, and through the
/// autodiff op: the same output and gradients as add / drop_path / dropout recorded apart.
#[test]
fn residual_branch_has_the_composed_ops_bits() {
    // 105 elements: not a multiple of the 256-wide workgroup (nor of 4: the per-element
    // kernels); 1152: the quads kernels over two workgroups
    for shape in [[3, 5, 7], [3, 16, 24]] {
        residual_branch_bits(shape);
    }
}

fn residual_branch_bits(shape: [usize; 3]) {
    use ntr::autodiff::{DropSeed, Graph, Param};
    let n: usize = shape.iter().product();
    let mut rng = Rng::new(17);
    let mut hv = rng.vec(n, 1.0);
    hv[4] = f64::NAN;
    let (x, h, dy) = (
        upload(&rng.vec(n, 1.0), &shape),
        upload(&hv, &shape),
        upload(&rng.vec(n, 1.0), &shape),
    );
    let bits = |t: &Tensor| t.to_vec().iter().map(|v| v.to_bits()).collect::<Vec<u32>>();
    let (s1, s2, step) = (0x1234_5678_9abc_def0_u64, 77_u64, 5);
    for (p1, p2) in [(0.3, 0.4), (0.0, 0.4), (0.3, 0.0)] {
        let masks = (
            dr::Mask::dropout(p1, s1),
            dr::Mask::drop_path(p2, s2, &shape),
        );
        let fused = dr::residual_branch(&x, &h, masks.0, masks.1, step).unwrap();
        let composed = dr::drop_path(&dr::dropout(&h, p1, s1, step).unwrap(), p2, s2, step)
            .and_then(|b| ntr::kernels::elementwise::add(&x, &b))
            .unwrap();
        assert_eq!(
            bits(&fused),
            bits(&composed),
            "forward {shape:?}, p = {p1}, {p2}"
        );
        assert!(fused.to_vec()[4].is_nan());
        let fused = dr::residual_branch_backward(&dy, masks.0, masks.1, step).unwrap();
        let composed = dr::drop_path_backward(&dy, p2, s2, step)
            .and_then(|d| dr::dropout_backward(&d, p1, s1, step))
            .unwrap();
        assert_eq!(
            bits(&fused),
            bits(&composed),
            "backward {shape:?}, p = {p1}, {p2}"
        );

        // the autodiff op against the composed graph, both inputs trainable
        let (xp, hp) = (
            Param::new("x", x.clone(), true),
            Param::new("h", h.clone(), true),
        );
        let run = |fused: bool| {
            let g = Graph::new();
            let (xv, hv) = (g.param(&xp), g.param(&hp));
            let (d1, d2) = (DropSeed { seed: s1, step }, DropSeed { seed: s2, step });
            let y = if fused {
                g.residual_branch(&xv, &hv, (p1, d1), (p2, d2)).unwrap()
            } else {
                let b = g
                    .drop_path(&g.dropout(&hv, p1, d1).unwrap(), p2, d2)
                    .unwrap();
                g.add(&xv, &b).unwrap()
            };
            let out = bits(&y.value);
            let grads = g.backward_from(&y, dy.clone()).unwrap();
            (
                out,
                bits(grads.param(&xp).unwrap()),
                bits(grads.param(&hp).unwrap()),
            )
        };
        assert_eq!(run(true), run(false), "autodiff, p = {p1}, {p2}");
    }
    let short = upload(&hv[..n - 1], &[n - 1]);
    let (m1, m2) = (dr::Mask::dropout(0.1, 1), dr::Mask::dropout(0.1, 2));
    let bad = dr::residual_branch(&x, &short, m1, m2, 1);
    assert!(bad.unwrap_err().to_string().contains("residual_branch"));
}
