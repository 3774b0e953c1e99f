//! Tensor views and `Packed` layouts: reads, writes, copies and kernels touch exactly a
//! view's elements, kernels read views through both the texture and the storage-buffer path
//! (CI reruns this file with NTR_TEXTURES=0), and optimizer steps over a packed buffer equal
//! the per-tensor steps. Views change no arithmetic, so GPU results are compared exactly
//! against the same kernels on standalone tensors (tolerance 0); the matmul against an f64
//! reference at 1e-5 relative.
mod common;
use common::{assert_close, download, upload, Rng};
use ntr::device::gpu;
use ntr::kernels::{elementwise, matmul, optim};
use ntr::tensor::Packed;
use ntr::Tensor;

fn align() -> usize {
    (gpu().view_align() / 4) as usize
}

#[test]
fn views_read_write_fill_and_copy_only_their_elements() {
    let a = align();
    let n = 3 * a + 5;
    let base: Vec<f64> = (0..n).map(|i| i as f64).collect();
    let t = upload(&base, &[n]);
    let v = t.view(a, &[2, 3]).unwrap();
    assert_eq!(download(&v), base[a..a + 6].to_vec());
    assert_eq!(download(&v.reshape(&[6]).unwrap()), base[a..a + 6].to_vec());

    v.write(&[-1.0; 6]).unwrap();
    let mut want = base.clone();
    want[a..a + 6].fill(-1.0);
    assert_eq!(download(&t), want);

    // a view of 3 elements: the clear must not round up to 16 bytes
    t.view(2 * a, &[3]).unwrap().fill_zero();
    want[2 * a..2 * a + 3].fill(0.0);
    assert_eq!(download(&t), want);

    let src = upload(&[7.0, 8.0, 9.0, 10.0, 11.0], &[5]);
    t.view(3 * a, &[5]).unwrap().copy_from(&src).unwrap();
    want[3 * a..3 * a + 5].copy_from_slice(&[7.0, 8.0, 9.0, 10.0, 11.0]);
    assert_eq!(download(&t), want);
    assert_eq!(t.view(3 * a, &[1]).unwrap().item(), 7.0);
}

#[test]
fn bad_views_and_copies_are_clear_errors() {
    let a = align();
    let t = Tensor::zeros(&[2 * a]).unwrap();
    let msg = t.view(1, &[4]).unwrap_err().to_string();
    assert!(
        msg.contains("Tensor::view") && msg.contains("multiples of"),
        "{msg}"
    );
    let msg = t.view(a, &[a + 1]).unwrap_err().to_string();
    assert!(
        msg.contains("Tensor::view") && msg.contains(&format!("[{}]", a + 1)),
        "{msg}"
    );
    let msg = t
        .copy_from(&Tensor::zeros(&[3]).unwrap())
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("Tensor::copy_from") && msg.contains("[3]"),
        "{msg}"
    );
    let p = Packed::zeros(&[&[2, 2]]).unwrap();
    let msg = p.gather(&[None, None]).unwrap_err().to_string();
    assert!(
        msg.contains("Packed::gather") && msg.contains("2 sources for 1 parts"),
        "{msg}"
    );
}

#[test]
fn kernels_read_and_write_views_in_place() {
    let mut rng = Rng::new(11);
    // sizes that are not multiples of 4 or of the view alignment
    let shapes: [&[usize]; 3] = [&[5, 7], &[33], &[4, 16]];
    let p = Packed::zeros(&shapes).unwrap();
    let data: Vec<Vec<f64>> = shapes
        .iter()
        .map(|s| rng.vec(s.iter().product(), 2.0))
        .collect();
    for (part, d) in p.parts.iter().zip(&data) {
        part.write(&common::to_f32(d)).unwrap();
    }
    for (part, d) in p.parts.iter().zip(&data) {
        let alone = upload(d, part.shape());
        assert_eq!(
            download(&elementwise::gelu(part).unwrap()),
            download(&elementwise::gelu(&alone).unwrap())
        );
    }
    // in-place into the middle part leaves its neighbours alone
    let before = download(&p.whole);
    let x = upload(&vec![1.0; 33], &[33]);
    elementwise::axpy_inplace(&p.parts[1], 0.5, &x).unwrap();
    let after = download(&p.whole);
    let start = 35usize.div_ceil(align()) * align(); // after the [5, 7] part's slot
    for (i, (b, a)) in before.iter().zip(&after).enumerate() {
        let inside = (start..start + 33).contains(&i);
        let want = if inside { (*b as f32 + 0.5) as f64 } else { *b };
        assert_eq!(*a, want, "element {i}");
    }
}

#[test]
fn matmul_reads_view_operands() {
    let mut rng = Rng::new(12);
    let (m, k, n) = (9, 16, 12);
    let p = Packed::zeros(&[&[3], &[m, k], &[n, k]]).unwrap();
    let a = rng.vec(m * k, 1.0);
    let w = rng.vec(n * k, 1.0);
    p.parts[1].write(&common::to_f32(&a)).unwrap();
    p.parts[2].write(&common::to_f32(&w)).unwrap();
    let got = download(&matmul::matmul(&p.parts[1], &p.parts[2], false, true).unwrap());
    let mut want = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            want[i * n + j] = (0..k).map(|kk| a[i * k + kk] * w[j * k + kk]).sum();
        }
    }
    assert_close("x W^T from views", &got, &want, 1e-5, 1e-5);
}

#[test]
fn packed_optimizer_steps_equal_per_tensor_steps() {
    let mut rng = Rng::new(13);
    let shapes: [&[usize]; 4] = [&[1], &[7, 3], &[1000], &[5, 65]];
    let params = Packed::zeros(&shapes).unwrap();
    let (m, v) = (params.zeros_like().unwrap(), params.zeros_like().unwrap());
    let grads_packed = params.zeros_like().unwrap();
    let mut alone = Vec::new();
    let mut grads = Vec::new();
    for (i, s) in shapes.iter().enumerate() {
        let n: usize = s.iter().product();
        let (x, g) = (rng.vec(n, 1.0), rng.vec(n, 0.1));
        params.parts[i].write(&common::to_f32(&x)).unwrap();
        alone.push((
            upload(&x, s),
            Tensor::zeros(s).unwrap(),
            Tensor::zeros(s).unwrap(),
        ));
        grads.push(upload(&g, s));
    }
    // the last parameter got no gradient: its packed slot is zeroed
    let sources: Vec<Option<&Tensor>> = grads
        .iter()
        .enumerate()
        .map(|(i, g)| (i < 3).then_some(g))
        .collect();
    grads_packed.gather(&sources).unwrap();
    let zero_grad = Tensor::zeros(shapes[3]).unwrap();

    let opt = optim::AdamW {
        lr: 0.01,
        ..Default::default()
    };
    let norm_packed = optim::grad_norm(&[&grads_packed.whole], 1.0).unwrap();
    let mut separate: Vec<&Tensor> = grads.iter().take(3).collect();
    separate.push(&zero_grad);
    let norm_alone = optim::grad_norm(&separate, 1.0).unwrap();
    assert_close(
        "packed gradient norm",
        &download(&norm_packed.norm),
        &download(&norm_alone.norm),
        0.0,
        1e-6,
    );
    for t in 1..=3 {
        opt.step(
            t,
            &[(&params.whole, &grads_packed.whole, &m.whole, &v.whole)],
            Some(&norm_packed.scale),
        )
        .unwrap();
        let list: Vec<_> = alone
            .iter()
            .zip(&separate)
            .map(|((p, m, v), g)| (p, *g, m, v))
            .collect();
        opt.step(t, &list, Some(&norm_packed.scale)).unwrap();
    }
    let teacher = params.zeros_like().unwrap();
    optim::ema_update(&[&teacher.whole], &[&params.whole], 0.9).unwrap();
    for (i, (p, _, _)) in alone.iter().enumerate() {
        assert_eq!(download(&params.parts[i]), download(p), "param {i}");
        let want: Vec<f64> = download(p)
            .iter()
            .map(|x| (0.1 * x) as f32 as f64)
            .collect();
        assert_close(
            &format!("ema {i}"),
            &download(&teacher.parts[i]),
            &want,
            0.0,
            1e-6,
        );
    }
    // padding stays zero under AdamW (decay of 0, zero moments)
    let live: usize = params.parts.iter().map(|p| p.numel()).sum();
    let nonzero = download(&params.whole)
        .iter()
        .filter(|x| **x != 0.0)
        .count();
    assert!(
        nonzero <= live,
        "{nonzero} non-zero elements for {live} live ones"
    );
}

#[test]
fn packed_of_finds_tiled_views_and_refuses_the_rest() {
    let shapes: [&[usize]; 3] = [&[5, 7], &[33], &[4, 16]];
    let p = Packed::zeros(&shapes).unwrap();
    let parts: Vec<&Tensor> = p.parts.iter().collect();
    let found = Packed::of(&parts).expect("a Packed's own parts");
    assert!(found.same_layout(&p) && found.whole.same_storage(&p.whole));
    // any order: the layout is found by offset, the parts keep the order given
    let shuffled = [parts[2], parts[0], parts[1]];
    let found = Packed::of(&shuffled).expect("shuffled parts");
    assert_eq!(found.whole.numel(), p.whole.numel());
    assert!(found.parts[0].same_storage(parts[2]));
    // a contiguous run of parts is a Packed of its own (the trainable tail of a model)
    let tail = Packed::of(&parts[1..]).expect("the last two parts");
    assert!(tail.same_layout(&Packed::zeros(&shapes[1..]).unwrap()));
    // a gap (the middle part missing), a repeat, separate buffers: no
    assert!(Packed::of(&[parts[0], parts[2]]).is_none());
    assert!(Packed::of(&[parts[0], parts[0]]).is_none());
    let (a, b) = (Tensor::zeros(&[4]).unwrap(), Tensor::zeros(&[4]).unwrap());
    assert!(Packed::of(&[&a, &b]).is_none());
    assert!(Packed::of(&[]).is_none());
    // zeros_like keeps a found layout (its parts need not start at element 0)
    let z = tail.zeros_like().unwrap();
    assert!(z.same_layout(&tail) && !z.whole.same_storage(&tail.whole));
}

#[test]
fn an_impossible_tensor_is_an_error_naming_its_shape() {
    let too_big = gpu().limits.max_storage_buffer_binding_size as usize / 4 + 1024;
    for e in [
        Tensor::empty(&[too_big]).unwrap_err(),
        Tensor::zeros(&[too_big]).unwrap_err(),
        Tensor::empty_u32(&[too_big]).unwrap_err(),
    ] {
        let msg = e.to_string();
        assert!(
            msg.contains(&format!("[{too_big}]")) && msg.contains("binding"),
            "{msg}"
        );
    }
}
