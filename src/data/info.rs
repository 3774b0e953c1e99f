//! `ntr data-info PATH`: what a file or directory of MCAP logs holds as driving samples
//! (like `mcap info`, but after grouping and decoding): samples, cameras and resolutions,
//! topics used and ignored, time span, and every problem found. Exit status 1 when the data
//! cannot be used as it is (no samples, or a file with errors).
use crate::data::mcap::{open_samples, ReadOptions, ReadReport};
use crate::error::Result;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// What `inspect` found.
#[derive(Debug, Default)]
pub struct DataInfo {
    pub samples: u64,
    pub per_file: BTreeMap<PathBuf, u64>,
    pub first_ns: Option<u64>,
    pub last_ns: Option<u64>,
    /// camera name -> resolution -> samples.
    pub cameras: BTreeMap<String, BTreeMap<(u32, u32), u64>>,
    pub with_masks: u64,
    pub with_raters: u64,
    pub with_geometry: u64,
    /// (poses, dt) -> samples.
    pub expert: BTreeMap<(usize, String), u64>,
    pub scenes: BTreeMap<String, u64>,
    /// Errors: the data cannot be used as it is.
    pub problems: Vec<String>,
    pub report: ReadReport,
}

impl DataInfo {
    pub fn usable(&self) -> bool {
        self.samples > 0 && self.problems.is_empty()
    }
}

/// Read everything with `opts` (bad files are skipped and listed as problems).
pub fn inspect(path: &Path, opts: &ReadOptions) -> Result<DataInfo> {
    let opts = ReadOptions {
        skip_bad_files: true,
        quiet: true, // problems are printed in the summary instead
        ..opts.clone()
    };
    let mut stream = open_samples(path, &opts)?;
    let mut info = DataInfo::default();
    while let Some(s) = stream.next() {
        let s = match s {
            Ok(s) => s,
            Err(e) => {
                info.problems.push(e.to_string());
                continue;
            }
        };
        info.samples += 1;
        if let Some(f) = stream.report().files.last() {
            *info.per_file.entry(f.clone()).or_default() += 1;
        }
        info.first_ns = Some(
            info.first_ns
                .map_or(s.timestamp_ns, |t| t.min(s.timestamp_ns)),
        );
        info.last_ns = Some(
            info.last_ns
                .map_or(s.timestamp_ns, |t| t.max(s.timestamp_ns)),
        );
        for c in &s.cameras {
            *info
                .cameras
                .entry(c.calib.name.clone())
                .or_default()
                .entry((c.calib.width, c.calib.height))
                .or_default() += 1;
        }
        info.with_masks += s.cameras.iter().any(|c| !c.mask_bits.is_empty()) as u64;
        info.with_raters += !s.raters.is_empty() as u64;
        info.with_geometry += s.geometry.is_some() as u64;
        *info
            .expert
            .entry((s.expert.poses.len(), format!("{}", s.expert.dt)))
            .or_default() += 1;
        *info.scenes.entry(s.scene.clone()).or_default() += 1;
    }
    info.report = stream.into_report();
    for (f, why) in &info.report.skipped_files {
        let line = if why.contains(&f.display().to_string()) {
            why.clone()
        } else {
            format!("{}: {why}", f.display())
        };
        if !info.problems.contains(&line) {
            info.problems.push(line);
        }
    }
    for f in &info.report.files {
        info.per_file.entry(f.clone()).or_default();
    }
    if info.samples == 0 && info.problems.is_empty() {
        info.problems.push(
            "no samples: no group of messages had every camera image, calibration and an ego pose"
                .into(),
        );
    }
    Ok(info)
}

/// The behaviour shares `gen-data` counted into `dataset.json` (at PATH, or its parent for a
/// split directory), as "name n (p%), ..." over the whole dataset.
fn behaviour_line(path: &std::path::Path) -> Option<String> {
    let manifest = [
        path.join("dataset.json"),
        path.parent()?.join("dataset.json"),
    ]
    .into_iter()
    .find_map(|p| std::fs::read_to_string(p).ok())?;
    let m: serde_json::Value = serde_json::from_str(&manifest).ok()?;
    let b = m.get("behaviour_samples")?.as_object()?;
    let total = b.get("samples")?.as_f64()?.max(1.0);
    let parts: Vec<String> = b
        .iter()
        .filter(|(k, _)| *k != "samples")
        .filter_map(|(k, v)| {
            v.as_f64()
                .map(|n| format!("{k} {n} ({:.1}%)", 100.0 * n / total))
        })
        .collect();
    Some(format!(
        "{} (of {total} samples in dataset.json)",
        parts.join(", ")
    ))
}

fn fmt_time(ns: u64) -> String {
    format!("{}.{:09}", ns / 1_000_000_000, ns % 1_000_000_000)
}

pub fn print(info: &DataInfo, path: &Path) {
    let r = &info.report;
    println!(
        "path:      {} ({} file{})",
        path.display(),
        r.files.len(),
        if r.files.len() == 1 { "" } else { "s" }
    );
    println!("samples:   {}", info.samples);
    if r.files.len() > 1 {
        for (f, n) in &info.per_file {
            println!("  {:>8}  {}", n, f.display());
        }
    }
    if let (Some(a), Some(b)) = (info.first_ns, info.last_ns) {
        println!(
            "time span: {} .. {} ({:.3} s)",
            fmt_time(a),
            fmt_time(b),
            (b - a) as f64 * 1e-9
        );
    }
    println!("scenes:    {}", info.scenes.len());
    println!("cameras:");
    for (name, res) in &info.cameras {
        let r: Vec<String> = res
            .iter()
            .map(|((w, h), n)| format!("{w}x{h} ({n})"))
            .collect();
        println!("  {name:<12} {}", r.join(", "));
    }
    let expert: Vec<String> = info
        .expert
        .iter()
        .map(|((n, dt), c)| format!("{n} poses at {dt} s ({c})"))
        .collect();
    println!("expert:    {}", expert.join(", "));
    println!(
        "masks:     {} samples; raters: {}; scene geometry: {}",
        info.with_masks, info.with_raters, info.with_geometry
    );
    let (used, ignored): (Vec<_>, Vec<_>) = r.topics.iter().partition(|(_, s)| s.used);
    println!("topics used:");
    for (t, s) in used {
        println!("  {t:<40} {:<30} {:>8}", s.schema, s.messages);
    }
    println!("topics ignored:");
    for (t, s) in ignored {
        println!("  {t:<40} {:<30} {:>8}", s.schema, s.messages);
    }
    if !r.dropped.is_empty() {
        println!("message groups that are not samples:");
        for (why, n) in &r.dropped {
            println!("  {n:>8}  {why}");
        }
    }
    if !r.warnings.is_empty() {
        println!("warnings:");
        for w in &r.warnings {
            println!("  {w}");
        }
    }
    if let Some(line) = behaviour_line(path) {
        println!("behaviour: {line}");
    }
    if info.problems.is_empty() {
        println!("problems:  none");
    } else {
        println!("problems:");
        for p in &info.problems {
            println!("  {p}");
        }
    }
    println!(
        "verdict:   {}",
        if info.usable() {
            "usable"
        } else if info.samples > 0 {
            "NOT usable as it is (train with skip_bad_files to use the good files)"
        } else {
            "NOT usable"
        }
    );
}
