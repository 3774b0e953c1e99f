//! The device layer: adapter selection errors, limits, the buffer pool and the recorder.
mod common;
use ntr::device::{choose_adapter, gpu, parse_backends, DeviceOptions};
use ntr::Tensor;
use std::sync::Mutex;

/// Tests that read the device's global counters, or allocate and dispatch on the shared
/// device, must not run beside each other: a test that counts bind groups or pool buffers
/// sees another test's allocations otherwise (the selftest's, once, in CI).
static COUNTERS: Mutex<()> = Mutex::new(());

/// The counters' lock; a test that failed while holding it does not fail the others.
fn counters() -> std::sync::MutexGuard<'static, ()> {
    COUNTERS.lock().unwrap_or_else(|e| e.into_inner())
}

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

/// On a headless machine (no `XDG_RUNTIME_DIR`) a command prints nothing from probing the
/// adapters: Mesa's device-select Vulkan layer made libwayland print `error: XDG_RUNTIME_DIR
/// is invalid or not set in the environment.` once per instance (three times for `ntr info`).
#[test]
fn headless_start_prints_no_display_errors() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_ntr"))
        .arg("info")
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove("WAYLAND_DISPLAY")
        .env_remove("NODEVICE_SELECT")
        .env_remove("NTR_BACKEND")
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stdout}{stderr}");
    assert!(stdout.contains("adapter"), "{stdout}");
    assert!(
        !stderr.contains("XDG_RUNTIME_DIR"),
        "stderr of a headless `ntr info`:\n{stderr}"
    );
}

/// `NTR_TUNING` picks the tuning class on any adapter; another value is an error naming it.
#[test]
fn tuning_class_can_be_forced() {
    let info = |tuning: &str| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_ntr"))
            .arg("info")
            .env("NTR_TUNING", tuning)
            .env_remove("NTR_MM_TILE")
            .env_remove("NTR_MM_WORKGROUP")
            .env_remove("NTR_TEXTURES")
            .env_remove("NTR_ATTN_SCORES")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string()
            + &String::from_utf8_lossy(&out.stderr);
        (out.status.success(), text)
    };
    let (ok, gpu) = info("gpu");
    assert!(ok, "{gpu}");
    assert!(
        gpu.contains("mm_tile: (4, 8)") && gpu.contains("attn_scores: false"),
        "{gpu}"
    );
    let (ok, cpu) = info("cpu");
    assert!(ok, "{cpu}");
    assert!(
        cpu.contains("mm_tile: (32, 16)") && cpu.contains("textures: true"),
        "{cpu}"
    );
    let (ok, bad) = info("fast");
    assert!(
        !ok && bad.contains("NTR_TUNING") && bad.contains("cpu or gpu"),
        "{bad}"
    );
}

/// `NTR_LIMITS=webgpu` makes the device request the WebGPU defaults (16 KiB of workgroup
/// storage, 256-byte view alignment, which lavapipe's own limits exceed and undercut); another
/// value is an error naming it.
#[test]
fn webgpu_limits_can_be_requested() {
    let info = |limits: &str| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_ntr"))
            .arg("info")
            .env("NTR_LIMITS", limits)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string()
            + &String::from_utf8_lossy(&out.stderr);
        (out.status.success(), text)
    };
    let d = wgpu::Limits::default();
    let (ok, web) = info("webgpu");
    assert!(ok, "{web}");
    let want = format!(
        "limits: storage binding {} MiB, buffer {} MiB, workgroup storage {} KiB, {} invocations, views aligned to {} bytes",
        d.max_storage_buffer_binding_size >> 20,
        d.max_buffer_size >> 20,
        d.max_compute_workgroup_storage_size >> 10,
        d.max_compute_invocations_per_workgroup,
        d.min_storage_buffer_offset_alignment.max(16),
    );
    assert!(web.contains(&want), "want {want:?} in\n{web}");
    let (ok, adapter) = info("adapter");
    assert!(ok, "{adapter}");
    let (ok, bad) = info("max");
    assert!(
        !ok && bad.contains("NTR_LIMITS") && bad.contains("adapter or webgpu"),
        "{bad}"
    );
}

#[test]
fn invalid_tile_settings_name_the_accepted_form() {
    use ntr::device::Tuning;
    assert_eq!(Tuning::parse_mm_tile("16x8").unwrap(), (16, 8));
    assert_eq!(Tuning::parse_mm_workgroup(" 8x4 ").unwrap(), (8, 4));
    for bad in ["16", "16x6", "0x16", "axb", "16*16"] {
        let e = Tuning::parse_mm_tile(bad).unwrap_err().to_string();
        assert!(
            e.contains("NTR_MM_TILE") && e.contains("multiples of 4"),
            "{e}"
        );
    }
    for bad in ["8x3", "32x16", "8"] {
        let e = Tuning::parse_mm_workgroup(bad).unwrap_err().to_string();
        assert!(
            e.contains("NTR_MM_WORKGROUP") && e.contains("powers of two"),
            "{e}"
        );
    }
}

#[test]
fn enumerate_adapters_sees_the_chosen_one() {
    let seen = ntr::device::enumerate_adapters(&DeviceOptions::from_env()).unwrap();
    let g = gpu();
    assert!(
        seen.iter().any(|a| a.get_info().name == g.info.name),
        "{} not among {:?}",
        g.info.name,
        seen.iter().map(|a| a.get_info().name).collect::<Vec<_>>()
    );
}

#[test]
fn oversized_buffer_is_a_clear_error() {
    let _guard = counters();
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
    // an allocation past the limit is an error, not a panic
    let e = g.try_alloc(too_big).err().expect("too big").to_string();
    assert!(
        e.contains("a tensor") && e.contains("bytes per binding"),
        "{e}"
    );
    assert!(g.try_alloc(1024).is_ok());
}

#[test]
fn pool_reuses_buffers_of_a_repeated_step() {
    let _guard = counters();
    let g = gpu();
    let step = || {
        let a = Tensor::zeros(&[333, 7]).unwrap();
        let b = ntr::kernels::elementwise::scale(&a, 2.0).unwrap();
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
    let _guard = counters();
    let g = gpu();
    let x = Tensor::zeros(&[64]).unwrap();
    g.sync();
    let (d0, s0) = g.counters();
    let mut y = x.clone();
    for _ in 0..100 {
        y = ntr::kernels::elementwise::scale(&y, 1.0).unwrap();
    }
    assert_eq!(y.to_vec(), vec![0.0; 64]);
    let (d1, s1) = g.counters();
    assert!(d1 - d0 >= 100);
    assert!(s1 - s0 <= 3, "{} submits for 100 dispatches", s1 - s0);
}

#[test]
fn pool_stays_bounded_when_shapes_vary() {
    let _guard = counters();
    let g = gpu();
    // steps whose tensors change size every time (a last batch, eval batches, chunks)
    let step = |i: usize| {
        let rows = 100 + (i * 37) % 200;
        let a = Tensor::zeros(&[rows, 33]).unwrap();
        let b = ntr::kernels::elementwise::scale(&a, 2.0).unwrap();
        b.item()
    };
    for i in 0..8 {
        step(i);
    }
    let before = g.pool_figures();
    for i in 8..48 {
        assert_eq!(step(i), 0.0);
    }
    let after = g.pool_figures();
    // 13.2-39 KB tensors: a handful of size classes, all made in the first steps
    assert!(
        after.allocations - before.allocations <= 4,
        "{} new buffers over 40 steps of varying shapes",
        after.allocations - before.allocations
    );
    // a small idle bound frees buffers as tensors drop, and trim frees the rest
    g.set_pool_idle_limit(64 << 10);
    for i in 0..20 {
        step(i);
        assert!(g.pool_figures().idle_bytes <= 64 << 10);
    }
    g.trim_pool();
    let trimmed = g.pool_figures();
    assert_eq!(trimmed.idle_bytes, 0);
    assert!(trimmed.freed_bytes > after.freed_bytes);
    g.set_pool_idle_limit(ntr::device::DEFAULT_IDLE_LIMIT);
}

#[test]
fn spans_measure_the_gpu_busy_time_of_each_submit() {
    let _guard = counters();
    let g = gpu();
    if !g.has_timestamps() {
        return; // nothing to measure on this adapter
    }
    assert!(
        g.take_spans().is_none(),
        "spans reported without start_spans"
    );
    // a 192^3 matmul a few times: milliseconds of GPU work in two submits
    let a = Tensor::from_slice(&vec![0.5; 192 * 192], &[192, 192]).unwrap();
    assert!(g.start_spans());
    let t = std::time::Instant::now();
    let mut y = a.clone();
    for i in 0..6 {
        y = ntr::kernels::matmul::matmul(&y, &a, false, false).unwrap();
        y = ntr::kernels::elementwise::scale(&y, 1.0 / 96.0).unwrap();
        if i == 2 {
            g.flush();
        }
    }
    let (busy, submits) = g.take_spans().expect("spans were on");
    let wall = t.elapsed().as_secs_f64() * 1e3;
    assert_eq!(submits, 2, "one span per submit");
    assert!(busy > 0.0 && busy <= wall, "busy {busy} ms of {wall} ms");
    assert_eq!(y.to_vec()[0], 0.5); // (0.5 * 0.5 * 192) / 96 = 0.5 each round
                                    // off again: later submits add nothing
    assert!(g.take_spans().is_none());
}

#[test]
fn profiles_sum_gpu_time_per_phase() {
    let _guard = counters();
    let g = gpu();
    if !g.start_profile() {
        return; // no timestamps on this adapter
    }
    let a = Tensor::from_slice(&vec![0.5; 64 * 64], &[64, 64]).unwrap();
    {
        let _p = g.phase("first");
        let _ = ntr::kernels::matmul::matmul(&a, &a, false, false).unwrap();
        {
            let _q = g.phase("second");
            let _ = ntr::kernels::elementwise::scale(&a, 2.0).unwrap();
        }
        // back to "first" once the inner guard is gone
        let _ = ntr::kernels::elementwise::scale(&a, 3.0).unwrap();
    }
    let _ = ntr::kernels::elementwise::scale(&a, 4.0).unwrap();
    let p = g.take_profile();
    let names: Vec<&str> = p.phases.iter().map(|(k, _)| *k).collect();
    assert_eq!(names, ["first", "other", "second"], "{:?}", p.phases);
    let sum: f64 = p.phases.iter().map(|(_, ms)| ms).sum();
    assert!(
        (sum - p.kernels_ms()).abs() < 1e-6 * sum.max(1.0),
        "{sum} vs {}",
        p.kernels_ms()
    );
}

/// `ntr selftest` on this adapter: every check passes, the report names the adapter, and its
/// comparison fails a wrong value, a NaN, an infinity where a number is due, a short result.
#[test]
fn selftest_passes_and_its_comparison_can_fail() {
    use ntr::selftest::{compare, run};
    let _guard = counters();
    gpu();
    let r = run().unwrap();
    assert!(r.ok(), "{}", r.render());
    assert!(r.checks.len() >= 10, "{}", r.render());
    assert!(r.render().contains(&gpu().describe()));
    let want = [1.0, -2.0, f64::NEG_INFINITY];
    assert!(
        compare(
            "same",
            &[1.0, -2.0, f32::NEG_INFINITY],
            &want,
            1e-6,
            0.0,
            0.0
        )
        .ok
    );
    for got in [
        [1.0, -2.1, f32::NEG_INFINITY],
        [f32::NAN, -2.0, f32::NEG_INFINITY],
        [1.0, f32::INFINITY, f32::NEG_INFINITY],
        [1.0, -2.0, 0.0],
    ] {
        assert!(!compare("wrong", &got, &want, 1e-6, 0.0, 0.0).ok, "{got:?}");
    }
    assert!(!compare("short", &[1.0, -2.0], &want, 1e-6, 0.0, 0.0).ok);
}

/// Every way of writing a live tensor makes its cached operand copy stale: an upload, a
/// clear, a copy into it and an in-place kernel, each followed by a read through a texture
/// copy (a matmul) that must see the new contents.
#[test]
fn copy_cache_sees_every_write() {
    use ntr::kernels::{elementwise, matmul::matmul};
    let g = gpu();
    let (m, k, n) = (8, 8, 4);
    let w = ntr::Tensor::from_slice(
        &(0..k * n).map(|i| i as f32 * 0.25).collect::<Vec<_>>(),
        &[k, n],
    )
    .unwrap();
    let wv = w.to_vec();
    let product = |x: &[f32]| -> Vec<f32> {
        (0..m * n)
            .map(|e| (0..k).map(|j| x[e / n * k + j] * wv[j * n + e % n]).sum())
            .collect()
    };
    let x = ntr::Tensor::from_slice(&vec![1.0; m * k], &[m, k]).unwrap();
    let check = |what: &str| {
        let got = matmul(&x, &w, false, false).unwrap().to_vec();
        assert_eq!(
            got,
            product(&x.to_vec()),
            "after {what} (copy cache {:?})",
            g.dispatch_stats()
        );
    };
    check("the first read");
    check("a second read (from the cache)");
    x.write(&(0..m * k).map(|i| i as f32).collect::<Vec<_>>())
        .unwrap();
    check("an upload");
    x.fill_zero();
    check("a clear");
    x.copy_from(&ntr::Tensor::from_slice(&vec![2.0; m * k], &[m, k]).unwrap())
        .unwrap();
    check("a copy into it");
    let ones = ntr::Tensor::from_slice(&vec![1.0; m * k], &[m, k]).unwrap();
    elementwise::axpy_inplace(&x, 3.0, &ones).unwrap();
    check("an in-place kernel");
}

/// The operand copy cache (a texture copy served again until its buffer is written) changes
/// no number: three NTR training steps (teacher, losses, backward, AdamW, EMA: tensors read
/// again after in-place updates, uploads, clears and buffer reuse) give the same bits with
/// it and with a copy at every read, and with it most reads come from the cache.
#[test]
fn copy_cache_changes_no_training_bit() {
    let _guard = counters();
    let g = gpu();
    if !g.tuning.textures {
        return;
    }
    // the cache serves copies, which aliases (device::alias) make rare
    let aliases = g.set_alias_textures(false);
    let run = |bytes: u64| {
        g.set_copy_cache_bytes(bytes);
        three_training_steps()
    };
    let (plain_stats, plain) = run(0);
    let (stats, cached) = run(g.tuning.copy_cache_bytes);
    g.set_alias_textures(aliases);
    assert_eq!(plain_stats.texture_copy_hits, 0, "{plain_stats:?}");
    assert!(
        stats.texture_copy_hits * 4 > stats.texture_copies,
        "few reads from the cache: {stats:?}"
    );
    assert_same_bits("the copy cache", &cached, &plain);
}

/// Operand textures as aliases of their buffers' memory (no copies) change no number: three
/// NTR training steps give the same bits as with a copy at every read (the `in_place`
/// kernels, the scores' softmax and AdamW among them, read what they overwrite through its
/// alias), and most reads go through aliases.
#[test]
fn alias_textures_change_no_training_bit() {
    let _guard = counters();
    let g = gpu();
    if !g.set_alias_textures(true) {
        return;
    }
    let run = |alias: bool| {
        g.set_alias_textures(alias);
        g.set_copy_cache_bytes(0);
        three_training_steps()
    };
    let (copy_stats, copied) = run(false);
    let (stats, aliased) = run(true);
    g.set_copy_cache_bytes(g.tuning.copy_cache_bytes);
    assert_eq!(copy_stats.texture_aliases, 0, "{copy_stats:?}");
    assert!(
        stats.texture_aliases > 4 * stats.texture_copies,
        "few reads through aliases: {stats:?}"
    );
    assert_same_bits("aliased operand textures", &aliased, &copied);
}

/// A kernel that writes a range it also reads through an alias reads a copy taken before
/// it: `acc += x` with acc the view 64 floats after x in one buffer gives the sequential
/// result (x's old values), as with copies, not a cascade of updated values.
#[test]
fn alias_of_a_written_range_reads_the_old_values() {
    let _guard = counters();
    let g = gpu();
    if !g.set_alias_textures(true) {
        return;
    }
    let shift = (g.view_align() / 4).max(64) as usize;
    let n = 4096;
    let init: Vec<f32> = (0..n + shift).map(|i| (i % 7) as f32).collect();
    let t = Tensor::from_slice(&init, &[n + shift]).unwrap();
    let x = t.view(0, &[n]).unwrap();
    let acc = t.view(shift, &[n]).unwrap();
    let before = g.dispatch_stats();
    ntr::kernels::elementwise::axpy_inplace(&acc, 1.0, &x).unwrap();
    let got = t.to_vec();
    let stats = g.dispatch_stats().since(&before);
    let want: Vec<f32> = (0..n + shift)
        .map(|i| match i < shift {
            true => init[i],
            false => init[i] + init[i - shift],
        })
        .collect();
    assert_eq!(stats.texture_copies, 1, "x read through a copy: {stats:?}");
    let differ = got.iter().zip(&want).filter(|(a, b)| a != b).count();
    assert_eq!(differ, 0, "{differ} of {} values differ", want.len());
}

/// Three NTR training steps of a fresh `ntr_training_config` model, each on a new batch
/// (uploads into pooled buffers that held other tensors): what recording them cost, and
/// every loss term, gradient norm and parameter after them as bits.
fn three_training_steps() -> (ntr::device::DispatchStats, Vec<u32>) {
    use ntr::model::Model;
    let g = gpu();
    let cfg = common::ntr_training_config();
    let model = Model::new(&cfg.model, cfg.train.arm, 0).unwrap();
    let mut opt = ntr::train::optimizer::Optimizer::new(&cfg.train, &model.trainable()).unwrap();
    let before = g.dispatch_stats();
    let mut bits = Vec::new();
    for step in 0..3 {
        let hb = ntr::model::data::synthetic_batch(&cfg.model, 2, step as u64 + 1);
        let out = ntr::train::run::train_step(&cfg, &model, &mut opt, &hb, step, 1e-3).unwrap();
        for (_, t) in &out.terms {
            bits.extend(t.to_vec().iter().map(|v| v.to_bits()));
        }
        bits.push(out.grad_norm.item().to_bits());
    }
    for p in model.params() {
        bits.extend(p.value.to_vec().iter().map(|v| v.to_bits()));
    }
    (g.dispatch_stats().since(&before), bits)
}

/// `got` and `want` hold the same values bit for bit (`what` made the difference).
fn assert_same_bits(what: &str, got: &[u32], want: &[u32]) {
    assert_eq!(got.len(), want.len(), "{what}: value counts");
    let differ = got.iter().zip(want).filter(|(a, b)| a != b).count();
    assert_eq!(
        differ,
        0,
        "{differ} of {} values differ with {what}",
        want.len()
    );
}

/// A repeated training step (NTR arm: teacher, losses, backward, AdamW, EMA) creates no bind
/// group and no pipeline: the pool hands it the same buffers, so the cached groups fit. The
/// cache changes no number: the same steps with a group made per dispatch give the same bits.
/// Freeing idle buffers evicts the groups that bind them.
#[test]
fn repeated_training_step_reuses_bind_groups_bit_for_bit() {
    use ntr::model::Model;
    let _guard = counters();
    let g = gpu();
    let cfg = common::ntr_training_config();
    let hb = ntr::model::data::synthetic_batch(&cfg.model, 2, 1);
    // per step: what recording it cost; then every loss term, the gradient norm and the
    // parameters after the steps, as bits
    let run = |cached: bool| {
        g.set_bind_group_cache(cached);
        let model = Model::new(&cfg.model, cfg.train.arm, 0).unwrap();
        let mut opt =
            ntr::train::optimizer::Optimizer::new(&cfg.train, &model.trainable()).unwrap();
        let mut stats = Vec::new();
        let mut bits = Vec::new();
        for step in 0..4 {
            let before = g.dispatch_stats();
            let out = ntr::train::run::train_step(&cfg, &model, &mut opt, &hb, step, 1e-3).unwrap();
            for (_, t) in &out.terms {
                bits.extend(t.to_vec().iter().map(|v| v.to_bits()));
            }
            bits.push(out.grad_norm.item().to_bits());
            stats.push(g.dispatch_stats().since(&before));
        }
        for p in model.params() {
            bits.extend(p.value.to_vec().iter().map(|v| v.to_bits()));
        }
        (stats, bits)
    };
    let (plain_stats, plain) = run(false);
    let (stats, cached) = run(true);
    // without the cache every dispatch makes its group
    assert_eq!(plain_stats[2].bind_groups, plain_stats[2].dispatches);
    // From the third step on every group is cached: the tensors the model keeps (its key
    // masks, padding and zeros) take buffers of their own (`Tensor::kept_u32`), so the idle
    // set each step draws from repeats, and the pool hands out lowest ids first. (The second
    // step differs from the first in the operand copies it finds in the copy cache: those of
    // tensors no step writes, such as frozen weights, made in the first.)
    for (i, s) in stats.iter().enumerate().skip(2) {
        assert!(s.dispatches > 100, "step {i}: {s:?}");
        assert_eq!(s.pipelines, 0, "step {i} compiled pipelines: {s:?}");
        assert_eq!(s.bind_groups, 0, "step {i} created bind groups: {s:?}");
        assert_eq!(s.bind_group_hits, s.dispatches, "step {i}: {s:?}");
        // dispatches share passes (on textures every kernel's operand copy still splits one)
        assert!(s.passes < s.dispatches, "step {i}: {s:?}");
    }
    assert_same_bits("the bind group cache", &cached, &plain);
    // freeing the idle buffers drops the groups that bind them (the cache keeps no
    // freed buffer alive)
    let held = g.dispatch_stats().cached_bind_groups;
    g.trim_pool();
    let left = g.dispatch_stats().cached_bind_groups;
    assert!(
        left < held,
        "{left} of {held} cached bind groups left after trim_pool"
    );
}
