//! Loader throughput: samples/s for reading + decoding an MCAP file written by `SampleWriter`
//! (random smooth images, 4 cameras), and for reading + decoding + batching (resize,
//! ImageNet normalisation, mask pooling) through `Loader` with its prefetch thread.
//! Prints a table and appends one JSON line per row to `target/bench/loader.jsonl`.
//! Size with NTR_BENCH_SAMPLES (default 48), NTR_BENCH_WIDTH x NTR_BENCH_HEIGHT (640x360).
#[path = "../kernels_tests/data/synth.rs"]
mod synth;
use ntr::data::loader::{Loader, LoaderConfig};
use ntr::data::mcap::*;
use std::io::Write;
use std::time::Instant;

fn env(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() {
    let n = env("NTR_BENCH_SAMPLES", 48);
    let (w, h) = (
        env("NTR_BENCH_WIDTH", 640) as u32,
        env("NTR_BENCH_HEIGHT", 360) as u32,
    );
    let dir = std::env::temp_dir().join(format!("ntr-bench-loader-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let samples = synth::samples(1, n, &[(w, h); 4], true);
    let mut rows = Vec::new();
    for (bw, bh) in [(224u32, 126u32), (518, 294)] {
        let cfg = LoaderConfig {
            batch_size: 8,
            width: bw,
            height: bh,
            ..Default::default()
        };
        let loader = Loader::from_samples(samples.clone(), &cfg).unwrap();
        let t = Instant::now();
        let count: usize = loader.epoch(0).map(|b| b.unwrap().batch).sum();
        assert_eq!(count, n);
        rows.push((
            "batch (in memory)".to_string(),
            n as f64 / t.elapsed().as_secs_f64(),
            8,
            format!("{w}x{h}x4 -> {bw}x{bh}"),
        ));
    }
    for (fmt_name, fmt) in [
        ("png", ImageFormat::Png),
        ("jpeg90", ImageFormat::Jpeg { quality: 90 }),
    ] {
        let path = dir.join(format!("bench-{fmt_name}.mcap"));
        let t = Instant::now();
        let mut wr = SampleWriter::create(&path, &WriterOptions::default())
            .unwrap()
            .with_image_format(fmt);
        for s in &samples {
            wr.write(s).unwrap();
        }
        wr.finish().unwrap();
        let write_s = t.elapsed().as_secs_f64();
        let mb = std::fs::metadata(&path).unwrap().len() as f64 / (1 << 20) as f64;
        rows.push((
            format!("write {fmt_name}"),
            n as f64 / write_s,
            0usize,
            format!("{w}x{h}x4 -> {mb:.1} MiB"),
        ));

        let t = Instant::now();
        let got = open_samples(&path, &ReadOptions::default())
            .unwrap()
            .inspect(|s| assert!(s.is_ok(), "{:?}", s.as_ref().err()))
            .count();
        assert_eq!(got, n);
        rows.push((
            format!("read+decode {fmt_name}"),
            n as f64 / t.elapsed().as_secs_f64(),
            0,
            format!("{w}x{h}x4"),
        ));

        for (bw, bh) in [(224u32, 126u32), (518, 294)] {
            let cfg = LoaderConfig {
                batch_size: 8,
                width: bw,
                height: bh,
                shuffle: true,
                ..Default::default()
            };
            let loader = Loader::from_mcap(&path, &ReadOptions::default(), &cfg).unwrap();
            let t = Instant::now();
            let mut count = 0;
            for b in loader.epoch(0) {
                count += b.unwrap().batch;
            }
            assert_eq!(count, n);
            rows.push((
                format!("read+decode+batch {fmt_name}"),
                n as f64 / t.elapsed().as_secs_f64(),
                8,
                format!("{w}x{h}x4 -> {bw}x{bh}"),
            ));
        }
    }
    println!("{:<28} {:>12} {:>6}  image", "name", "samples/s", "batch");
    let out_dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench");
    std::fs::create_dir_all(&out_dir).unwrap();
    let mut jsonl = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(out_dir.join("loader.jsonl"))
        .unwrap();
    for (name, sps, batch, image) in &rows {
        println!("{name:<28} {sps:>12.1} {batch:>6}  {image}");
        let line = serde_json::json!({ "name": name, "samples_per_s": sps, "batch": batch, "image": image });
        writeln!(jsonl, "{line}").unwrap();
    }
    let _ = std::fs::remove_dir_all(&dir);
}
