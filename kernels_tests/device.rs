//! The device layer: adapter selection errors, limits, the buffer pool and the recorder.
mod common;
use ntr::device::{choose_adapter, gpu, parse_backends, DeviceOptions};
use ntr::Tensor;
use std::sync::Mutex;

/// Tests that read the device's global counters must not run beside other allocating tests.
static COUNTERS: Mutex<()> = Mutex::new(());

#[test]
fn unknown_backend_names_the_choices() {
    let e = parse_backends(Some("cuda")).unwrap_err().to_string();
    assert!(e.contains("cuda") && e.contains("vulkan"), "{e}");
}

#[test]
fn unmatched_adapter_filter_lists_what_exists() {
    let opts = DeviceOptions {
        adapter: Some("no-such-adapter-xyz".into()),
        ..Default::default()
    };
    let e = choose_adapter(&opts).unwrap_err().to_string();
    assert!(e.contains("no-such-adapter-xyz"), "{e}");
    // either it lists the adapters it saw, or it names the driver to install
    assert!(
        e.contains(&gpu().info.name) || e.contains("mesa-vulkan-drivers"),
        "{e}"
    );
}

#[test]
fn oversized_buffer_is_a_clear_error() {
    let g = gpu();
    let too_big = g.limits.max_storage_buffer_binding_size as u64 + 16;
    let e = g
        .check_fits("attention scores", too_big)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("attention scores") && e.contains(&too_big.to_string()),
        "{e}"
    );
    assert!(g.check_fits("small", 1024).is_ok());
}

#[test]
fn pool_reuses_buffers_of_a_repeated_step() {
    let _guard = COUNTERS.lock().unwrap();
    let g = gpu();
    let step = || {
        let a = Tensor::zeros(&[333, 7]);
        let b = ntr::kernels::elementwise::scale(&a, 2.0);
        b.item()
    };
    step();
    let before = g.pool_stats();
    for _ in 0..3 {
        assert_eq!(step(), 0.0);
    }
    assert_eq!(
        g.pool_stats(),
        before,
        "a repeated step allocated new buffers"
    );
}

#[test]
fn many_dispatches_share_few_submits() {
    let _guard = COUNTERS.lock().unwrap();
    let g = gpu();
    let x = Tensor::zeros(&[64]);
    g.sync();
    let (d0, s0) = g.counters();
    let mut y = x.clone();
    for _ in 0..100 {
        y = ntr::kernels::elementwise::scale(&y, 1.0);
    }
    assert_eq!(y.to_vec(), vec![0.0; 64]);
    let (d1, s1) = g.counters();
    assert!(d1 - d0 >= 100);
    assert!(s1 - s0 <= 3, "{} submits for 100 dispatches", s1 - s0);
}
