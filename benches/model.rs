//! The whole model: `cargo bench --bench model [-- FILTER]` (FILTER: a substring of
//! "NAME bBATCH", e.g. "small b8"). For the `small` preset and `vit-s14` at a reduced
//! resolution, on synthetic inputs: the eval-mode forward, the teacher forward, and a full
//! training step (NTR arm). For the timed steps themselves: the GPU's busy time (a timestamp
//! at each submit's start and end), how long the GPU waited for the host ("idle") and the
//! host thread's own CPU time; then one profiled step (a timestamp around every dispatch):
//! the kernels' sum, the GPU-side gaps between them, and the GPU time per part of the step
//! (`Gpu::phase`); and the peak tensor memory. One JSON line per case goes to
//! target/bench/model.jsonl; NTR_PROFILE=1 also prints the profiled step's kernels.
#![recursion_limit = "256"] // the JSON line's serde_json::json! literal
use ntr::autodiff::Graph;
use ntr::device::gpu;
use ntr::model::{Arm, Config, Model};
use ntr::train::optimizer::Optimizer;
use ntr::train::run::train_step;
use std::io::Write;
use std::time::Instant;

/// CPU time of the calling thread (Linux's schedstat; NaN elsewhere): the host's own work,
/// not the time it waits on the GPU.
fn thread_cpu_ms() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(f64::NAN, |ns| ns / 1e6)
}

/// Kernels by shape printed (`NTR_PROFILE_TOP=N` for more) and kept in the JSON per case.
const TOP: usize = 15;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let filter = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    let started = Instant::now();
    let g = gpu();
    // as `ntr train` does: the pipelines the last model bench used compile in the background
    ntr::kernels::variants::warm_start(g, "bench-model");
    println!("adapter: {}", g.describe());
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench");
    std::fs::create_dir_all(&dir).expect("target/bench");
    let mut out = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.join("model.jsonl"))
        .expect("model.jsonl");
    let mut reduced = Config::load("vit-s14").expect("preset");
    // a reduced resolution: 224 x 126 -> 9 x 16 patches per camera
    reduced.model.image_width = 224;
    reduced.model.image_height = 126;
    let small = Config::load("small").expect("preset");
    let views = |v: usize| {
        let mut c = small.clone();
        c.model.cameras.truncate(v);
        c
    };
    // the presets, then how the step grows with the batch and with the cameras
    let cases = [
        ("small".to_string(), small.clone(), 8),
        ("vit-s14 224x126".to_string(), reduced, 1),
        ("small".to_string(), small.clone(), 2),
        ("small".to_string(), small.clone(), 4),
        ("small 1 camera".to_string(), views(1), 8),
        ("small 2 cameras".to_string(), views(2), 8),
    ];
    println!(
        "{:<18} {:>5} {:>8} {:>8} {:>8} {:>8} {:>7} {:>7} {:>8} {:>7} {:>7} {:>8} {:>8}  fwd/targets/bwd/opt ms",
        "case", "batch", "eval ms", "teach ms", "step ms", "busy ms", "idle %", "host %", "kernels",
        "gaps %", "submit", "peak MiB", "first ms"
    );
    // compile figures counted from the bench's start for the first case (the warm start
    // compiles while the model is built), from the end of the one before for the others
    let (mut compiled_before, mut ahead_before) = ((0, 0.0), 0);
    for (name, cfg, b) in cases {
        let name = name.as_str();
        // the filter matches "NAME bBATCH": `-- "small b8"` selects the preset's step alone
        let label = format!("{name} b{b}");
        if filter.as_ref().is_some_and(|f| !label.contains(f.as_str())) {
            continue;
        }
        let model = Model::new(&cfg.model, Arm::EmaSemantic, 0).expect("model");
        let mut opt = Optimizer::new(&cfg.train, &model.trainable()).expect("optimizer");
        let count =
            |ps: Vec<&ntr::autodiff::Param>| ps.iter().map(|p| p.value.numel()).sum::<usize>();
        let (params, trainable) = (count(model.params()), count(model.trainable()));
        let hb = ntr::model::data::synthetic_batch(&cfg.model, b, 1);
        let gb = hb.upload().expect("upload");
        let mut split = Default::default();
        let mut clock = Default::default();
        let counts = std::cell::Cell::new(ntr::device::DispatchStats::default());
        let mut step = 0;
        g.reset_peak_memory();
        let mut one_step = || {
            let before = g.host_clock();
            let stats = g.dispatch_stats();
            let out = train_step(&cfg, &model, &mut opt, &hb, step, 1e-4).expect("step");
            let _ = (out.terms[0].1.item(), out.grad_norm.item());
            clock = g.host_clock().since(&before);
            counts.set(g.dispatch_stats().since(&stats));
            split = out.times;
            step += 1;
        };
        // the first training step of the case, before anything else of it ran: in the first
        // case this is the cold start (every pipeline compiled; the driver's and ntr's
        // pipeline caches as this machine has them)
        let (compiled0, compile_s0) = compiled_before;
        let t = Instant::now();
        one_step();
        g.sync();
        let first_step_ms = t.elapsed().as_secs_f64() * 1e3;
        let since_start_ms = started.elapsed().as_secs_f64() * 1e3;
        let (compiled, compile_s) = g.compile_stats();
        let (compiled, compile_ms) = (compiled - compiled0, (compile_s - compile_s0) * 1e3);
        let first_counts = counts.get();
        let (ahead, warm_threads) = g.warm_start_stats();
        let ahead = ahead - ahead_before;
        let time = |f: &mut dyn FnMut()| {
            f(); // warm-up (pipeline compilation)
            let v: Vec<f64> = (0..3)
                .map(|_| {
                    g.sync();
                    let t = Instant::now();
                    f();
                    g.sync();
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            median(v)
        };
        let eval_ms = time(&mut || {
            let out = model
                .plan(&Graph::new(), &gb.images, &gb.ego)
                .expect("plan");
            let _ = model.select(&out);
        });
        let teacher = model.teacher.as_ref().expect("teacher");
        let teacher_ms = time(&mut || {
            let z = teacher
                .forward(&Graph::new(), &gb.images, None)
                .expect("teacher");
            drop(z);
        });
        // (wall, GPU busy, host thread CPU) ms of each timed step, busy from per-submit
        // timestamps of that same step
        let runs: Vec<(f64, f64, f64)> = (0..3)
            .map(|_| {
                g.sync();
                let spans = g.start_spans();
                let cpu = thread_cpu_ms();
                let t = Instant::now();
                one_step();
                g.sync();
                let wall = t.elapsed().as_secs_f64() * 1e3;
                let cpu = thread_cpu_ms() - cpu;
                let busy = g.take_spans().filter(|_| spans).map_or(f64::NAN, |b| b.0);
                (wall, busy, cpu)
            })
            .collect();
        let step_ms = median(runs.iter().map(|r| r.0).collect());
        let busy_ms = median(runs.iter().map(|r| r.1).collect());
        // what the host adds to the GPU's work: the step's wall time the GPU was idle
        let idle_pct = median(
            runs.iter()
                .map(|r| 100.0 * (r.0 - r.1).max(0.0) / r.1)
                .collect(),
        );
        let cpu_pct = median(runs.iter().map(|r| 100.0 * r.2 / r.1).collect());
        // the last timed step's recording (the first step's when it made the bind groups)
        let step_counts = counts.get();
        let (_, peak) = g.tensor_memory();
        // one more step with per-kernel GPU timestamps: the kernels' share of the step
        let mut phases: Vec<(&'static str, f64)> = Vec::new();
        let mut top: Vec<serde_json::Value> = Vec::new();
        let mut families: Vec<serde_json::Value> = Vec::new();
        let (kernels_ms, span_ms) = if g.start_profile() {
            let out = train_step(&cfg, &model, &mut opt, &hb, step, 1e-4).expect("step");
            let _ = out.terms[0].1.item();
            let p = g.take_profile();
            // the profiled step by op family and its top kernels by shape; NTR_PROFILE=1 also
            // every kernel variant by descending time
            let top_n = std::env::var("NTR_PROFILE_TOP")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(TOP);
            p.print_summary(top_n);
            if std::env::var("NTR_PROFILE").is_ok_and(|v| v != "0") {
                println!("    every kernel variant:");
                p.print_rows();
            }
            top = p.shapes.iter().take(TOP).map(|r| r.json()).collect();
            families = p.families.iter().map(|r| r.json()).collect();
            phases = p.phases.clone();
            (p.kernels_ms(), p.span_ms)
        } else {
            (f64::NAN, f64::NAN)
        };
        let gaps_pct = 100.0 * (span_ms - kernels_ms).max(0.0) / kernels_ms;
        let submit_ms = clock.submit_s * 1e3;
        let peak_mib = peak as f64 / (1 << 20) as f64;
        println!(
            "{name:<18} {b:>5} {eval_ms:>8.1} {teacher_ms:>8.1} {step_ms:>8.1} {busy_ms:>8.1} {idle_pct:>6.1}% {cpu_pct:>6.1}% {kernels_ms:>8.1} {gaps_pct:>6.1}% {submit_ms:>7.1} {peak_mib:>8.1} {first_step_ms:>8.0}  {:.0}/{:.1}/{:.0}/{:.0} ({} submits)",
            split.forward_ms, split.targets_ms, split.backward_ms, split.optimizer_ms, clock.submits
        );
        let line = serde_json::json!({
            "name": name, "batch": b, "adapter": g.describe(), "eval_ms": eval_ms,
            "teacher_ms": teacher_ms, "step_ms": step_ms, "kernels_ms": kernels_ms,
            "gpu_span_ms": span_ms, "gpu_busy_ms": busy_ms, "gpu_idle_percent": idle_pct,
            "host_cpu_percent": cpu_pct, "gpu_gaps_percent": gaps_pct,
            "submit_ms": submit_ms, "wait_ms": clock.wait_s * 1e3, "submits": clock.submits,
            "peak_tensor_mib": peak_mib, "parameters": params, "trainable": trainable,
            "forward_ms": split.forward_ms, "targets_ms": split.targets_ms, "backward_ms": split.backward_ms, "optimizer_ms": split.optimizer_ms,
            "first_step_ms": first_step_ms, "first_step_pipelines": compiled, "first_step_compile_ms": compile_ms,
            "first_step_end_since_start_ms": since_start_ms, "warm_start_ahead": ahead,
            "dispatches": step_counts.dispatches, "passes": step_counts.passes,
            "bind_groups_created": step_counts.bind_groups, "pipelines_created": step_counts.pipelines,
            "record_ms": step_counts.record_s * 1e3, "bind_groups_cached": step_counts.cached_bind_groups,
            "first_step_bind_groups_created": first_counts.bind_groups,
            "texture_copies": step_counts.texture_copies, "texture_copy_bytes": step_counts.texture_copy_bytes,
            "texture_copy_hits": step_counts.texture_copy_hits, "texture_copy_hit_bytes": step_counts.texture_copy_hit_bytes,
            "texture_aliases": step_counts.texture_aliases, "texture_alias_bytes": step_counts.texture_alias_bytes,
            "top_kernels": top, "families": families,
            "phases_ms": phases.iter().map(|(k, v)| (k.to_string(), *v)).collect::<std::collections::BTreeMap<_, _>>(),
        });
        // the profiled step's kernel time by part, and the host's score targets
        let parts: Vec<String> = phases
            .iter()
            .map(|(k, ms)| format!("{k} {ms:.0}"))
            .collect();
        println!(
            "{:<18} GPU ms by part: {}; score targets (host) {:.1}",
            "",
            parts.join(", "),
            split.targets_ms
        );
        println!(
            "{:<18} parameters: {params} online, {trainable} trainable; first step {first_step_ms:.0} ms, ended {since_start_ms:.0} ms after the bench started; {compiled} pipelines compiled by then in {compile_ms:.0} ms of host time, {ahead} of them ahead of use on {warm_threads} warm-start threads (pipeline cache: {})",
            "",
            g.pipeline_cache_file().map_or("off".to_string(), |(p, n)| format!("{}, {n} bytes read", p.display()))
        );
        println!(
            "{:<18} per step: {} dispatches in {} passes, {} bind groups and {} pipelines created, {:.1} ms recording them (first step: {} bind groups; {} cached); {} operand texture copies, {:.0} MB ({} more reads, {:.0} MB, from the copy cache; {} reads, {:.0} MB, through aliases)",
            "",
            step_counts.dispatches,
            step_counts.passes,
            step_counts.bind_groups,
            step_counts.pipelines,
            step_counts.record_s * 1e3,
            first_counts.bind_groups,
            step_counts.cached_bind_groups,
            step_counts.texture_copies,
            step_counts.texture_copy_bytes as f64 / 1e6,
            step_counts.texture_copy_hits,
            step_counts.texture_copy_hit_bytes as f64 / 1e6,
            step_counts.texture_aliases,
            step_counts.texture_alias_bytes as f64 / 1e6
        );
        writeln!(out, "{line}").expect("model.jsonl");
        compiled_before = g.compile_stats();
        ahead_before = g.warm_start_stats().0;
    }
    ntr::device::stop_warm_start();
}
