//! Loader: resize + ImageNet normalisation and mask pooling against plain f64 references
//! (brute force 2-D, not the separable code path), batch layout, shape errors, deterministic
//! shuffling, MCAP streaming with the shuffle buffer, and the GPU upload.
//! Tolerances: normalised pixels atol 1e-4 (f32 accumulation of <= ~100 taps, values ~2);
//! mask coverage atol 1e-5 (fractions in [0, 1]); identity-size normalisation atol 1e-6;
//! upload exact (copy).
#[path = "data/synth.rs"]
mod synth;
use ntr::data::loader::*;
use ntr::data::mcap::*;
use ntr::data::*;
use std::collections::BTreeSet;
use std::sync::Arc;

fn tri_ref(n_in: usize, n_out: usize, o: usize, i: usize) -> f64 {
    let scale = n_in as f64 / n_out as f64;
    let support = scale.max(1.0);
    let c = (o as f64 + 0.5) * scale;
    (1.0 - ((i as f64 + 0.5 - c) / support).abs()).max(0.0)
}

/// f64 reference: 2-D triangle filter, weights normalised per output pixel.
fn resize_ref(rgb: &[u8], w: usize, h: usize, ow: usize, oh: usize) -> Vec<f64> {
    let mut out = vec![0.0; 3 * ow * oh];
    for oy in 0..oh {
        for ox in 0..ow {
            let (mut acc, mut wsum) = ([0.0f64; 3], 0.0);
            for y in 0..h {
                for x in 0..w {
                    let wt = tri_ref(w, ow, ox, x) * tri_ref(h, oh, oy, y);
                    wsum += wt;
                    for c in 0..3 {
                        acc[c] += wt * rgb[(y * w + x) * 3 + c] as f64 / 255.0;
                    }
                }
            }
            for c in 0..3 {
                out[(c * oh + oy) * ow + ox] = acc[c] / wsum;
            }
        }
    }
    out
}

/// f64 reference: exact area of each patch covered by pixels with bit k, by brute force over
/// pixels and patches.
fn coverage_ref(bits: &[u8], w: usize, h: usize, hp: usize, wp: usize) -> Vec<f64> {
    let mut out = vec![0.0; 8 * hp * wp];
    let (sx, sy) = (w as f64 / wp as f64, h as f64 / hp as f64);
    for py in 0..hp {
        for px in 0..wp {
            for y in 0..h {
                for x in 0..w {
                    let ox =
                        ((px + 1) as f64 * sx).min(x as f64 + 1.0) - (px as f64 * sx).max(x as f64);
                    let oy =
                        ((py + 1) as f64 * sy).min(y as f64 + 1.0) - (py as f64 * sy).max(y as f64);
                    if ox <= 0.0 || oy <= 0.0 {
                        continue;
                    }
                    for k in 0..8 {
                        if bits[y * w + x] >> k & 1 == 1 {
                            out[(k * hp + py) * wp + px] += ox * oy / (sx * sy);
                        }
                    }
                }
            }
        }
    }
    out
}

fn max_diff(a: &[f32], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y).abs())
        .fold(0.0, f64::max)
}

fn random_bytes(seed: u64, n: usize) -> Vec<u8> {
    let mut r = synth::SplitMix::new(seed);
    (0..n).map(|_| r.next_u64() as u8).collect()
}

#[test]
fn resize_at_identity_size() {
    let (w, h) = (14, 28);
    let rgb = random_bytes(1, w * h * 3);
    let mut out = vec![0.0; 3 * w * h];
    resize_image(&rgb, w, h, w, h, &mut out);
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let want = rgb[(y * w + x) * 3 + c] as f64 / 255.0;
                assert!((out[(c * h + y) * w + x] as f64 - want).abs() < 1e-6);
            }
        }
    }
}

#[test]
fn resize_matches_reference() {
    // Shrink by non-integer factors, enlarge, 1 pixel, 1 row, very wide.
    for (i, &(w, h, ow, oh)) in [
        (37, 23, 28, 14),
        (5, 3, 14, 28),
        (1, 1, 14, 14),
        (100, 1, 42, 14),
        (29, 57, 14, 42),
        (140, 70, 28, 14),
    ]
    .iter()
    .enumerate()
    {
        let rgb = random_bytes(10 + i as u64, w * h * 3);
        let mut out = vec![0.0; 3 * ow * oh];
        resize_image(&rgb, w, h, ow, oh, &mut out);
        let d = max_diff(&out, &resize_ref(&rgb, w, h, ow, oh));
        assert!(d < 1e-4, "{w}x{h} -> {ow}x{oh}: max diff {d}");
    }
    // A constant image stays constant.
    let rgb: Vec<u8> = [200u8, 100, 50].repeat(33 * 19);
    let mut out = vec![0.0; 3 * 28 * 14];
    resize_image(&rgb, 33, 19, 28, 14, &mut out);
    for c in 0..3 {
        let want = [200.0f32, 100.0, 50.0][c] / 255.0;
        assert!(out[c * 28 * 14..(c + 1) * 28 * 14]
            .iter()
            .all(|v| (v - want).abs() < 1e-5));
    }
}

#[test]
fn mask_coverage_matches_reference() {
    for (i, &(w, h, hp, wp)) in [
        (37, 23, 2, 3),
        (14, 14, 1, 1),
        (28, 28, 2, 2),
        (5, 3, 2, 4),
        (1, 1, 3, 3),
        (100, 1, 1, 7),
        (61, 45, 4, 5),
    ]
    .iter()
    .enumerate()
    {
        let bits = random_bytes(20 + i as u64, w * h);
        let mut out = vec![0.0; 8 * hp * wp];
        mask_coverage(&bits, w, h, hp, wp, &mut out);
        let d = max_diff(&out, &coverage_ref(&bits, w, h, hp, wp));
        assert!(d < 1e-5, "{w}x{h} -> {hp}x{wp}: max diff {d}");
    }
    // Integer case by counting, and full coverage.
    let bits: Vec<u8> = (0..28 * 28)
        .map(|i| if (i % 28) < 7 { 0b101 } else { 0 })
        .collect();
    let mut out = vec![0.0; 8 * 2 * 2];
    mask_coverage(&bits, 28, 28, 2, 2, &mut out);
    let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
    assert!(close(&out[0..4], &[0.5, 0.0, 0.5, 0.0]), "{:?}", &out[0..4]);
    assert!(close(&out[4..8], &[0.0; 4]));
    assert!(close(&out[8..12], &[0.5, 0.0, 0.5, 0.0]));
    let mut out = vec![0.0; 8 * 3 * 2];
    mask_coverage(&[0xff; 17 * 11], 17, 11, 3, 2, &mut out);
    assert!(out.iter().all(|v| (v - 1.0).abs() < 1e-6));
}

fn cfg(batch: usize) -> LoaderConfig {
    LoaderConfig {
        batch_size: batch,
        width: 28,
        height: 14,
        ..Default::default()
    }
}

#[test]
fn batch_layout() {
    let samples: Vec<Arc<Sample>> = synth::samples(3, 3, &[(37, 23), (16, 9)], true)
        .into_iter()
        .map(Arc::new)
        .collect();
    let mut no_mask = (*samples[1]).clone();
    no_mask.cameras[1].mask_bits.clear();
    let samples = vec![samples[0].clone(), Arc::new(no_mask), samples[2].clone()];
    let c = cfg(3);
    let hb = make_batch(samples.clone(), &c).unwrap();
    let (b, v, h, w, k, hp, wp, t) = (3, 2, 14, 28, 8, 1, 2, 8);
    assert_eq!(
        (
            hb.batch,
            hb.views,
            hb.height,
            hb.width,
            hb.categories,
            hb.hp,
            hb.wp,
            hb.horizon
        ),
        (b, v, h, w, k, hp, wp, t)
    );
    assert_eq!(hb.images.len(), b * v * 3 * h * w);
    assert_eq!(hb.masks.len(), b * v * k * hp * wp);
    for (i, s) in samples.iter().enumerate() {
        for (j, cam) in s.cameras.iter().enumerate() {
            let (cw, ch) = (cam.calib.width as usize, cam.calib.height as usize);
            let img = &hb.images[(i * v + j) * 3 * h * w..][..3 * h * w];
            assert!(max_diff(img, &resize_ref(&cam.rgb, cw, ch, w, h)) < 1e-4);
            let m = &hb.masks[(i * v + j) * k * hp * wp..][..k * hp * wp];
            if cam.mask_bits.is_empty() {
                assert!(m.iter().all(|&x| x == 0.0));
                assert_eq!(hb.mask_valid[i * v + j], 0.0);
            } else {
                assert!(max_diff(m, &coverage_ref(&cam.mask_bits, cw, ch, hp, wp)) < 1e-5);
                assert_eq!(hb.mask_valid[i * v + j], 1.0);
            }
        }
        assert_eq!(&hb.ego[i * 11..(i + 1) * 11], &s.ego.features());
        for (p, pose) in s.expert.poses.iter().enumerate() {
            assert_eq!(
                &hb.expert[(i * t + p) * 3..][..3],
                &[pose.x, pose.y, pose.heading]
            );
        }
        assert!(Arc::ptr_eq(&hb.samples[i], s));
    }
    // Mismatched camera count: an error naming the sample.
    let mut odd = (*samples[2]).clone();
    odd.cameras.pop();
    odd.scene = "odd-scene".into();
    let e = make_batch(vec![samples[0].clone(), Arc::new(odd)], &c)
        .unwrap_err()
        .to_string();
    assert!(e.contains("odd-scene") && e.contains("1 cameras"), "{e}");
    // Sizes not multiples of the patch.
    let bad = LoaderConfig {
        width: 30,
        ..cfg(2)
    };
    let e = make_batch(samples.clone(), &bad).unwrap_err().to_string();
    assert!(e.contains("30x14") && e.contains("patch size 14"), "{e}");
    assert!(Loader::from_samples(vec![(*samples[0]).clone()], &bad).is_err());
}

fn times(l: &Loader, epoch: usize) -> Vec<Vec<u64>> {
    l.epoch(epoch)
        .map(|b| b.unwrap().samples.iter().map(|s| s.timestamp_ns).collect())
        .collect()
}

#[test]
fn in_memory_epochs_are_deterministic_shuffles() {
    let samples = synth::samples(4, 11, &[(9, 5)], true);
    let all: BTreeSet<u64> = samples.iter().map(|s| s.timestamp_ns).collect();
    let l = Loader::from_samples(samples.clone(), &cfg(4)).unwrap();
    assert_eq!(l.batches_per_epoch(), Some(3));
    let e0 = times(&l, 0);
    assert_eq!(e0.iter().map(|b| b.len()).collect::<Vec<_>>(), [4, 4, 3]);
    assert_eq!(e0.concat().into_iter().collect::<BTreeSet<_>>(), all);
    assert_eq!(e0, times(&l, 0), "same seed and epoch, same batches");
    assert_ne!(e0, times(&l, 1), "epochs reshuffle");
    let other = Loader::from_samples(samples.clone(), &LoaderConfig { seed: 9, ..cfg(4) }).unwrap();
    assert_ne!(e0, times(&other, 0));
    let fixed = Loader::from_samples(
        samples.clone(),
        &LoaderConfig {
            shuffle: false,
            drop_last: true,
            ..cfg(4)
        },
    )
    .unwrap();
    assert_eq!(fixed.batches_per_epoch(), Some(2));
    let f = times(&fixed, 3);
    assert_eq!(
        f.concat(),
        samples[..8]
            .iter()
            .map(|s| s.timestamp_ns)
            .collect::<Vec<_>>()
    );
    // Dropping an epoch early stops its thread (no hang).
    let mut it = l.epoch(5);
    assert!(it.next().is_some());
    drop(it);
}

#[test]
fn mcap_streaming_loader() {
    let d = std::env::temp_dir().join(format!("ntr-data-loader-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    let mut all = Vec::new();
    for f in 0..3u64 {
        let mut s = synth::samples(5 + f, 5, &[(12, 8), (10, 6)], f != 1);
        for x in &mut s {
            x.timestamp_ns += f * 100_000_000_000;
        }
        let mut w =
            SampleWriter::create(&d.join(format!("f{f}.mcap")), &WriterOptions::default()).unwrap();
        for x in &s {
            w.write(x).unwrap();
        }
        w.finish().unwrap();
        all.extend(s);
    }
    let in_order = Loader::from_mcap(
        &d,
        &ReadOptions::default(),
        &LoaderConfig {
            shuffle: false,
            ..cfg(4)
        },
    )
    .unwrap();
    let got = times(&in_order, 0).concat();
    assert_eq!(got, all.iter().map(|s| s.timestamp_ns).collect::<Vec<_>>());
    // The decoded samples equal the written ones (PNG).
    let first = in_order.epoch(0).next().unwrap().unwrap();
    assert_eq!(*first.samples[0], all[0]);
    let shuffled = Loader::from_mcap(
        &d,
        &ReadOptions::default(),
        &LoaderConfig {
            shuffle_buffer: 4,
            ..cfg(4)
        },
    )
    .unwrap();
    let s0 = times(&shuffled, 0);
    assert_eq!(
        s0.concat().into_iter().collect::<BTreeSet<_>>(),
        got.iter().copied().collect()
    );
    assert_ne!(s0.concat(), got);
    assert_eq!(s0, times(&shuffled, 0));
    assert!(Loader::from_mcap(&d.join("missing"), &ReadOptions::default(), &cfg(2)).is_err());
}

#[test]
fn upload_to_gpu() {
    let samples: Vec<Arc<Sample>> = synth::samples(6, 2, &[(15, 7), (8, 8)], true)
        .into_iter()
        .map(Arc::new)
        .collect();
    let hb = make_batch(samples, &cfg(2)).unwrap();
    let g = hb.upload().unwrap();
    assert_eq!(g.images.shape(), &[2, 2, 3, 14, 28]);
    assert_eq!(g.ego.shape(), &[2, 11]);
    assert_eq!(g.expert.shape(), &[2, 8, 3]);
    assert_eq!(g.images.to_vec(), hb.images);
    assert_eq!(g.ego.to_vec(), hb.ego);
    assert_eq!(g.expert.to_vec(), hb.expert);
    // the masks stay on the host (Omega is drawn there)
    assert_eq!(hb.masks.len(), 2 * 2 * 8 * 2);
}
