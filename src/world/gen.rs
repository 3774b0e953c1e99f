//! `ntr gen-data` and the embedded default dataset: synthetic scenes written as one MCAP file
//! per scene under `train/`, `val/` and `test/`, plus a `dataset.json` manifest. Output is a
//! function of (seed, scenes, world config) only, whatever the thread count.
use crate::data::mcap::{SampleWriter, WriterOptions};
use crate::data::Sample;
use crate::world::{self, WorldConfig};
use crate::{Error, Result};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

pub const SPLITS: [&str; 3] = ["train", "val", "test"];
/// Bumped whenever generation changes what a seed produces.
pub const DATASET_VERSION: u32 = 4;
/// The embedded dataset: 24 scenes x 4 samples, 4 cameras at 224x128, 10 poses at 0.5 s.
pub const DEFAULT_NAME: &str = "ntr-synth-v1";
pub const DEFAULT_SCENES: usize = 24;
pub const DEFAULT_SEED: u64 = 2024;

/// Scenes, samples per scene and their spacing (s) of the benchmark preset: 20 s logs at 1 Hz
/// (2 Hz, `--samples-per-scene 40 --sample-interval 0.5`, doubles the generation time).
pub const BENCHMARK_SCENES: usize = 420;
pub const BENCHMARK_SAMPLES_PER_SCENE: usize = 20;
pub const BENCHMARK_SAMPLE_INTERVAL: f32 = 1.0;

/// Split of scene `index` out of `scenes`: the last ~10% are test, the ~10% before are val
/// (at least one each from 3 scenes on).
pub fn split_of(index: usize, scenes: usize) -> &'static str {
    let held = if scenes >= 3 { (scenes / 10).max(1) } else { 0 };
    if index + held >= scenes {
        "test"
    } else if index + 2 * held >= scenes {
        "val"
    } else {
        "train"
    }
}

/// World seed of scene `index`.
pub fn scene_seed(seed: u64, index: usize) -> u64 {
    seed.wrapping_mul(1_000_003).wrapping_add(index as u64)
}

/// Write one scene's samples to `path` as MCAP (zstd chunks, PNG images; the layout of
/// `crate::data::mcap`).
pub fn write_scene(path: &Path, samples: &[Sample]) -> Result<()> {
    let mut w = SampleWriter::create(path, &WriterOptions::default())?;
    for s in samples {
        w.write(s)?;
    }
    w.finish()
}

#[derive(Clone, Debug, PartialEq)]
pub struct DatasetSummary {
    pub root: PathBuf,
    pub scenes: usize,
    pub samples: usize,
    pub per_split: [usize; 3],
    /// Worlds re-drawn (infeasible or unclean expert) and scenes that needed any.
    pub redraws: usize,
    pub redrawn_scenes: usize,
    /// What the samples show (`world::shares`).
    pub behaviours: world::shares::Behaviours,
    pub seconds: f64,
}

/// Generate `scenes` scenes into `root` with `threads` workers (0: all cores), writing each
/// with `write` (the MCAP writer for the CLI; tests can pass an in-memory sink).
pub fn generate_dataset(
    root: &Path,
    scenes: usize,
    seed: u64,
    cfg: &WorldConfig,
    threads: usize,
    progress: bool,
    write: &(dyn Fn(&Path, &[Sample]) -> Result<()> + Sync),
) -> Result<DatasetSummary> {
    let t0 = std::time::Instant::now();
    for split in SPLITS {
        let dir = root.join(split);
        std::fs::create_dir_all(&dir).map_err(Error::io(&dir))?;
    }
    let threads = if threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        threads
    }
    .min(scenes.max(1));
    let bar = if progress {
        crate::progress::bar(Some(scenes as u64), "gen-data scenes")
    } else {
        indicatif::ProgressBar::hidden()
    };
    let next = AtomicUsize::new(0);
    let counts = Mutex::new((
        [0usize; 3],
        0usize,
        0usize,
        0usize,
        world::shares::Behaviours::default(),
    ));
    let first_err: Mutex<Option<Error>> = Mutex::new(None);
    std::thread::scope(|sc| {
        for _ in 0..threads {
            sc.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= scenes || first_err.lock().unwrap().is_some() {
                    break;
                }
                let split = split_of(i, scenes);
                let path = root.join(split).join(format!("scene_{i:05}.mcap"));
                let s_seed = scene_seed(seed, i);
                let r =
                    world::generate_scene_counted(s_seed, cfg).and_then(|(s, redrawn, seen)| {
                        write(&path, &s).map(|_| (s.len(), redrawn, seen))
                    });
                match r {
                    Ok((n, redrawn, seen)) => {
                        let mut c = counts.lock().unwrap();
                        c.4.add(&seen);
                        c.0[SPLITS.iter().position(|&s| s == split).unwrap()] += n;
                        c.1 += n;
                        c.2 += redrawn;
                        c.3 += (redrawn > 0) as usize;
                        bar.inc(1);
                    }
                    Err(e) => {
                        let e = Error::Data(format!("scene {i} (seed {s_seed}): {e}"));
                        first_err.lock().unwrap().get_or_insert(e);
                    }
                }
            });
        }
    });
    bar.finish_and_clear();
    if let Some(e) = first_err.into_inner().unwrap() {
        return Err(e);
    }
    let (per_split, samples, redraws, redrawn_scenes, behaviours) = counts.into_inner().unwrap();
    let summary = DatasetSummary {
        root: root.to_path_buf(),
        scenes,
        samples,
        per_split,
        redraws,
        redrawn_scenes,
        behaviours,
        seconds: t0.elapsed().as_secs_f64(),
    };
    let manifest = serde_json::json!({
        "format": "ntr-synthetic",
        "version": DATASET_VERSION,
        "complete": true,
        "seed": seed,
        "scenes": scenes,
        "samples": samples,
        "samples_per_split": { "train": per_split[0], "val": per_split[1], "test": per_split[2] },
        "redrawn_worlds": redraws,
        "redrawn_scenes": redrawn_scenes,
        "behaviour_samples": behaviours.to_json(),
        "world": {
            "cameras": cfg.cameras, "width": cfg.width, "height": cfg.height,
            "horizon": cfg.horizon, "dt": cfg.dt, "samples_per_scene": cfg.samples_per_scene,
            "sample_interval": cfg.sample_interval, "hfov_deg": cfg.hfov_deg,
        },
    });
    let text = serde_json::to_string_pretty(&manifest).map_err(|e| Error::Misuse(e.to_string()))?;
    let manifest_file = root.join("dataset.json");
    std::fs::write(&manifest_file, text).map_err(Error::io(&manifest_file))?;
    Ok(summary)
}

fn is_complete(root: &Path) -> bool {
    std::fs::read_to_string(root.join("dataset.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .is_some_and(|m| m["complete"] == true && m["version"] == DATASET_VERSION)
}

/// The small embedded dataset under `dir/ntr-synth-v1` (train/val/test), generated on first
/// use (into a temporary directory, then renamed, so an interrupted run leaves nothing
/// half-written behind). Returns its root.
pub fn ensure_default_dataset(dir: &Path) -> Result<PathBuf> {
    ensure_dataset_with(dir, &write_scene)
}

/// `ensure_default_dataset` with a custom scene writer.
pub fn ensure_dataset_with(
    dir: &Path,
    write: &(dyn Fn(&Path, &[Sample]) -> Result<()> + Sync),
) -> Result<PathBuf> {
    let root = dir.join(DEFAULT_NAME);
    if is_complete(&root) {
        return Ok(root);
    }
    let tmp = dir.join(format!(".{DEFAULT_NAME}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    generate_dataset(
        &tmp,
        DEFAULT_SCENES,
        DEFAULT_SEED,
        &WorldConfig::default(),
        0,
        true,
        write,
    )?;
    if root.exists() && !is_complete(&root) {
        let _ = std::fs::remove_dir_all(&root);
    }
    if let Err(e) = std::fs::rename(&tmp, &root) {
        let _ = std::fs::remove_dir_all(&tmp);
        if !is_complete(&root) {
            return Err(Error::Data(format!("{}: {e}", root.display())));
        }
    }
    Ok(root)
}
