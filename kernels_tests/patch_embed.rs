//! patch_embed.wgsl + matmul: patch embedding (Conv2d, kernel = stride = P) against a direct
//! f64 convolution; backward (dweight, dbias, dimages) against the analytic gradient and
//! central FD (eps 1e-3) of L = sum(y * g); im2col/col2im exact; image normalisation, and
//! the two in one pass (normalize_im2col: bit for bit the two kernels).
//! Tolerances: im2col/col2im are permutations (exact); conv forward and gradients atol 1e-4
//! rtol 1e-4 (f32 dot products of up to 3*14*14 = 588 O(0.1) terms, or sums over B*patches);
//! normalisation atol 1e-5 rtol 1e-6 (one f32 subtract and divide, outputs up to ~2.6).
mod common;
use common::*;
use ntr::kernels::patch_embed as pe;
use ntr::Tensor;

struct Case {
    b: usize,
    c: usize,
    h: usize,
    w: usize,
    p: usize,
    d: usize,
}

impl Case {
    fn hp(&self) -> usize {
        self.h / self.p
    }
    fn wp(&self) -> usize {
        self.w / self.p
    }
    fn img(&self, b: usize, c: usize, y: usize, x: usize) -> usize {
        ((b * self.c + c) * self.h + y) * self.w + x
    }
    fn wt(&self, o: usize, c: usize, ky: usize, kx: usize) -> usize {
        ((o * self.c + c) * self.p + ky) * self.p + kx
    }
    /// Every (b, patch, o, c, ky, kx) term of the convolution: (token index, image index,
    /// weight index).
    fn terms(&self, mut f: impl FnMut(usize, usize, usize)) {
        let (p, np) = (self.p, self.hp() * self.wp());
        for b in 0..self.b {
            for py in 0..self.hp() {
                for px in 0..self.wp() {
                    let tok = b * np + py * self.wp() + px;
                    for o in 0..self.d {
                        for c in 0..self.c {
                            for ky in 0..p {
                                for kx in 0..p {
                                    f(
                                        tok * self.d + o,
                                        self.img(b, c, py * p + ky, px * p + kx),
                                        self.wt(o, c, ky, kx),
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    fn conv_ref(&self, img: &[f64], w: &[f64], bias: &[f64]) -> Vec<f64> {
        let n = self.b * self.hp() * self.wp() * self.d;
        let mut y: Vec<f64> = (0..n).map(|i| bias[i % self.d]).collect();
        self.terms(|yi, ii, wi| y[yi] += w[wi] * img[ii]);
        y
    }
}

fn check_patch_embed(cs: &Case, seed: u64) {
    let mut rng = Rng::new(seed);
    let what = format!(
        "patch_embed B={} C={} {}x{} P={} D={}",
        cs.b, cs.c, cs.h, cs.w, cs.p, cs.d
    );
    let img = rng.vec(cs.b * cs.c * cs.h * cs.w, 1.0);
    let w = rng.vec(cs.d * cs.c * cs.p * cs.p, 0.1);
    let bias = rng.vec(cs.d, 1.0);
    let (ti, tw, tb) = (
        upload(&img, &[cs.b, cs.c, cs.h, cs.w]),
        upload(&w, &[cs.d, cs.c, cs.p, cs.p]),
        upload(&bias, &[cs.d]),
    );
    let np = cs.hp() * cs.wp();
    let y = pe::patch_embed(&ti, &tw, Some(&tb)).unwrap();
    assert_eq!(y.shape(), &[cs.b, np, cs.d], "{what}");
    assert_close(
        &what,
        &download(&y),
        &cs.conv_ref(&img, &w, &bias),
        1e-4,
        1e-4,
    );

    let g = rng.vec(cs.b * np * cs.d, 1.0);
    let grads = pe::patch_embed_backward(&ti, &tw, &upload(&g, &[cs.b, np, cs.d]), true).unwrap();
    assert_eq!(grads.dweight.shape(), tw.shape(), "{what}");
    assert_eq!(grads.dbias.shape(), &[cs.d], "{what}");
    let dimages = grads.dimages.expect("asked for dimages");
    assert_eq!(dimages.shape(), ti.shape(), "{what}");

    let (mut di, mut dw) = (vec![0.0; img.len()], vec![0.0; w.len()]);
    cs.terms(|yi, ii, wi| {
        di[ii] += g[yi] * w[wi];
        dw[wi] += g[yi] * img[ii];
    });
    let mut db = vec![0.0; cs.d];
    for (i, gv) in g.iter().enumerate() {
        db[i % cs.d] += gv;
    }
    let inputs = [img, w, bias];
    let gpu = [
        download(&dimages),
        download(&grads.dweight),
        download(&grads.dbias),
    ];
    let analytic = [di, dw, db];
    for k in 0..3 {
        let name = ["dimages", "dweight", "dbias"][k];
        assert_close(
            &format!("{what} {name} vs analytic"),
            &gpu[k],
            &analytic[k],
            1e-4,
            1e-4,
        );
        let coords = sample_coords(&mut rng, inputs[k].len(), 30);
        let f = |x: &[f64]| {
            let mut all = inputs.clone();
            all[k] = x.to_vec();
            dot(&cs.conv_ref(&all[0], &all[1], &all[2]), &g)
        };
        let fd = finite_diff(&f, &inputs[k], 1e-3, Some(&coords));
        assert_close(
            &format!("{what} {name} vs FD"),
            &pick(&gpu[k], &coords),
            &pick(&fd, &coords),
            1e-4,
            1e-4,
        );
    }
    // dimages is optional: skipping it must not change the parameter gradients.
    let lean = pe::patch_embed_backward(&ti, &tw, &upload(&g, &[cs.b, np, cs.d]), false).unwrap();
    assert!(lean.dimages.is_none());
    assert_eq!(
        download(&lean.dweight),
        gpu[1],
        "{what}: dweight without dimages"
    );
}

#[test]
fn vit_s14_patches_on_28x42() {
    check_patch_embed(
        &Case {
            b: 2,
            c: 3,
            h: 28,
            w: 42,
            p: 14,
            d: 7,
        },
        1,
    );
}

#[test]
fn small_patches_odd_sizes() {
    check_patch_embed(
        &Case {
            b: 3,
            c: 3,
            h: 4,
            w: 6,
            p: 2,
            d: 5,
        },
        2,
    );
    check_patch_embed(
        &Case {
            b: 1,
            c: 3,
            h: 2,
            w: 2,
            p: 2,
            d: 1,
        },
        3,
    ); // one patch, D = 1
    check_patch_embed(
        &Case {
            b: 1,
            c: 1,
            h: 6,
            w: 2,
            p: 2,
            d: 4,
        },
        4,
    ); // one channel, one column
}

#[test]
fn without_bias() {
    let mut rng = Rng::new(5);
    let cs = Case {
        b: 1,
        c: 3,
        h: 4,
        w: 4,
        p: 2,
        d: 3,
    };
    let img = rng.vec(48, 1.0);
    let w = rng.vec(36, 0.1);
    let y = pe::patch_embed(
        &upload(&img, &[1, 3, 4, 4]),
        &upload(&w, &[3, 3, 2, 2]),
        None,
    )
    .unwrap();
    assert_close(
        "no bias",
        &download(&y),
        &cs.conv_ref(&img, &w, &[0.0; 3]),
        1e-5,
        1e-5,
    );
}

#[test]
fn im2col_col2im_are_inverse_permutations() {
    let mut rng = Rng::new(6);
    let cs = Case {
        b: 2,
        c: 3,
        h: 6,
        w: 9,
        p: 3,
        d: 0,
    };
    let img = rng.vec(2 * 3 * 6 * 9, 1.0);
    let ti = upload(&img, &[2, 3, 6, 9]);
    let cols = pe::im2col(&ti, 3).unwrap();
    assert_eq!(cols.shape(), &[2 * 2 * 3, 27]);
    let mut want = vec![0.0; img.len()];
    let mut k = 0;
    for b in 0..2 {
        for py in 0..2 {
            for px in 0..3 {
                for c in 0..3 {
                    for ky in 0..3 {
                        for kx in 0..3 {
                            want[k] = img[cs.img(b, c, py * 3 + ky, px * 3 + kx)];
                            k += 1;
                        }
                    }
                }
            }
        }
    }
    assert_close("im2col", &download(&cols), &want, 0.0, 0.0);
    let back = pe::col2im(&cols, &[2, 3, 6, 9], 3).unwrap();
    assert_close("col2im(im2col(x))", &download(&back), &img, 0.0, 0.0);
}

fn norm_ref(rgb_hwc: &[f64], b: usize, h: usize, w: usize, norm: &pe::ImageNorm) -> Vec<f64> {
    let mut out = vec![0.0; b * 3 * h * w];
    for bi in 0..b {
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    let v = rgb_hwc[((bi * h + y) * w + x) * 3 + c];
                    out[((bi * 3 + c) * h + y) * w + x] =
                        (v - norm.mean[c] as f64) / norm.std[c] as f64;
                }
            }
        }
    }
    out
}

fn hwc_to_chw(x: &[f64], b: usize, h: usize, w: usize) -> Vec<f64> {
    let mut out = vec![0.0; x.len()];
    for n in 0..b {
        for c in 0..3 {
            for p in 0..h * w {
                out[(n * 3 + c) * h * w + p] = x[(n * h * w + p) * 3 + c];
            }
        }
    }
    out
}

#[test]
fn normalize_u8_and_f32_hwc() {
    let mut rng = Rng::new(7);
    // 2 * 3 * 5 * 3 = 90 bytes: the last u32 word is only half used.
    for (b, h, w) in [(2, 3, 5), (1, 1, 1), (1, 14, 28)] {
        let bytes: Vec<u8> = (0..b * h * w * 3).map(|_| rng.below(256) as u8).collect();
        let y = pe::normalize_u8_hwc(&bytes, b, h, w, &pe::IMAGENET).unwrap();
        assert_eq!(y.shape(), &[b, 3, h, w]);
        let unit: Vec<f64> = bytes.iter().map(|&v| v as f64 / 255.0).collect();
        let want = norm_ref(&unit, b, h, w, &pe::IMAGENET);
        assert_close(
            &format!("normalize u8 {b}x{h}x{w}"),
            &download(&y),
            &want,
            1e-5,
            1e-6,
        );

        let xf = rng
            .vec(b * h * w * 3, 0.5)
            .into_iter()
            .map(|v| v + 0.5)
            .collect::<Vec<_>>();
        let y = pe::normalize_hwc(&upload(&xf, &[b, h, w, 3]), &pe::IMAGENET).unwrap();
        let want = norm_ref(&xf, b, h, w, &pe::IMAGENET);
        assert_close(
            &format!("normalize f32 {b}x{h}x{w}"),
            &download(&y),
            &want,
            1e-5,
            1e-6,
        );
        // the same images already channel-major (the model's [B, 3, H, W] input)
        let chw = upload(&hwc_to_chw(&xf, b, h, w), &[b, 3, h, w]);
        let y = pe::normalize_chw(&chw, &pe::IMAGENET).unwrap();
        assert_close(
            &format!("normalize f32 chw {b}x{h}x{w}"),
            &download(&y),
            &want,
            1e-5,
            1e-6,
        );
    }
    // the extremes of the u8 range with ImageNet statistics
    let y = pe::normalize_u8_hwc(&[0, 255, 0], 1, 1, 1, &pe::IMAGENET)
        .unwrap()
        .to_vec();
    let want = [-0.485 / 0.229, (1.0 - 0.456) / 0.224, -0.406 / 0.225];
    assert_close(
        "normalize extremes",
        &y.iter().map(|&v| v as f64).collect::<Vec<_>>(),
        &want,
        1e-5,
        1e-6,
    );
}

/// `normalize_im2col` (the encoder's one pass) is `im2col(normalize_chw(x))` bit for bit and
/// the f64 normalisation permuted, for patch sizes and widths that are multiples of 4 (one
/// texel per 4 columns) and that are not (14, the ViT-S/14 patch; width 6), and a batch.
#[test]
fn normalize_im2col_is_normalize_then_im2col() {
    let mut rng = Rng::new(9);
    for (b, h, w, p) in [(2, 16, 32, 16), (1, 28, 42, 14), (3, 3, 6, 3), (1, 8, 8, 4)] {
        let xf: Vec<f64> = rng
            .vec(b * 3 * h * w, 0.5)
            .iter()
            .map(|v| v + 0.5)
            .collect();
        let x = upload(&xf, &[b, 3, h, w]);
        let got = pe::normalize_im2col(&x, p, &pe::IMAGENET).unwrap();
        let two = pe::im2col(&pe::normalize_chw(&x, &pe::IMAGENET).unwrap(), p).unwrap();
        assert_eq!(got.shape(), two.shape());
        let tag = format!("{b}x{h}x{w} p{p}");
        let same = got
            .to_vec()
            .iter()
            .zip(two.to_vec())
            .all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(
            same,
            "normalize_im2col {tag} differs from normalize_chw + im2col"
        );
        // against f64: normalise (reference), then permute exactly like im2col
        let (hp, wp) = (h / p, w / p);
        let norm = &pe::IMAGENET;
        let mut want = vec![0.0; b * 3 * h * w];
        for bi in 0..b {
            for c in 0..3 {
                for y in 0..h {
                    for xx in 0..w {
                        let v = xf[((bi * 3 + c) * h + y) * w + xx];
                        let row = (bi * hp + y / p) * wp + xx / p;
                        let col = (c * p + y % p) * p + xx % p;
                        want[row * 3 * p * p + col] =
                            (v - norm.mean[c] as f64) / norm.std[c] as f64;
                    }
                }
            }
        }
        assert_close(
            &format!("normalize_im2col {tag}"),
            &download(&got),
            &want,
            1e-5,
            1e-6,
        );
    }
}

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
    let w14 = Tensor::zeros(&[7, 3, 14, 14]).unwrap();
    let img = Tensor::zeros(&[1, 3, 28, 41]).unwrap();
    assert_names(
        &err(pe::patch_embed(&img, &w14, None)),
        &["patch_embed", "[1, 3, 28, 41]", "14"],
    );
    let img_ok = Tensor::zeros(&[1, 3, 28, 42]).unwrap();
    let w_c4 = Tensor::zeros(&[7, 4, 14, 14]).unwrap();
    assert_names(
        &err(pe::patch_embed(&img_ok, &w_c4, None)),
        &["patch_embed", "[1, 3, 28, 42]", "[7, 4, 14, 14]"],
    );
    let w_rect = Tensor::zeros(&[7, 3, 14, 7]).unwrap();
    assert_names(
        &err(pe::patch_embed(&img_ok, &w_rect, None)),
        &["patch_embed", "[7, 3, 14, 7]"],
    );
    let bias = Tensor::zeros(&[6]).unwrap();
    assert_names(
        &err(pe::patch_embed(&img_ok, &w14, Some(&bias))),
        &["matmul", "bias", "[6]", "[7]"],
    );
    let hwc = Tensor::zeros(&[1, 28, 42, 3]).unwrap();
    assert_names(
        &err(pe::patch_embed(&hwc, &w14, None)),
        &["patch_embed", "[1, 28, 42, 3]"],
    );
    let dtok = Tensor::zeros(&[1, 5, 7]).unwrap();
    assert_names(
        &err(pe::patch_embed_backward(&img_ok, &w14, &dtok, true)),
        &["patch_embed_backward", "[1, 5, 7]", "[1, 6, 7]"],
    );
    assert_names(&err(pe::im2col(&img, 14)), &["im2col", "[1, 3, 28, 41]"]);
    assert_names(
        &err(pe::col2im(
            &Tensor::zeros(&[6, 10]).unwrap(),
            &[1, 3, 28, 42],
            14,
        )),
        &["col2im", "[6, 10]", "[6, 588]"],
    );
    assert_names(
        &err(pe::normalize_u8_hwc(&[0; 10], 1, 2, 2, &pe::IMAGENET)),
        &["normalize_u8_hwc", "10 bytes", "12"],
    );
    assert_names(
        &err(pe::normalize_hwc(
            &Tensor::zeros(&[1, 3, 4, 4]).unwrap(),
            &pe::IMAGENET,
        )),
        &["normalize_hwc", "[1, 3, 4, 4]"],
    );
}
