//! The data a config trains on: the directory from `--data` or the config, or the embedded
//! synthetic dataset (generated on first use under `runs/data`), read with the model's
//! cameras, horizon and image size.
use super::{Config, ModelConfig};
use crate::data::loader::{HostBatch, Loader, LoaderConfig};
use crate::data::mcap::ReadOptions;
use crate::rng::Rng;
use crate::world::gen::ensure_default_dataset;
use crate::Result;
use std::path::{Path, PathBuf};

/// Where the embedded dataset is generated when no data directory is given.
pub const DEFAULT_DATA_DIR: &str = "runs/data";

/// The dataset root: `data`, else the config's `train.data`, else the embedded dataset.
pub fn data_root(cfg: &Config, data: Option<&Path>) -> Result<PathBuf> {
    match data
        .map(Path::to_path_buf)
        .or(cfg.train.data.as_ref().map(PathBuf::from))
    {
        Some(p) => Ok(p),
        None => ensure_default_dataset(Path::new(DEFAULT_DATA_DIR)),
    }
}

pub fn read_options(cfg: &Config) -> ReadOptions {
    ReadOptions {
        horizon: cfg.model.poses,
        dt: cfg.model.pose_dt,
        cameras: cfg.model.cameras.clone(),
        ..ReadOptions::default()
    }
}

/// A loader over `root/split` (or `root` itself when it has no such folder).
pub fn loader(
    cfg: &Config,
    root: &Path,
    split: &str,
    batch: usize,
    shuffle: bool,
) -> Result<Loader> {
    let dir = root.join(split);
    let path = if dir.exists() {
        dir
    } else {
        root.to_path_buf()
    };
    Loader::from_mcap(
        &path,
        &read_options(cfg),
        &loader_config(cfg, batch, shuffle),
    )
}

/// Batches of `batch` samples at the model's image size and patch grid.
pub fn loader_config(cfg: &Config, batch: usize, shuffle: bool) -> LoaderConfig {
    LoaderConfig {
        batch_size: batch,
        width: cfg.model.image_width as u32,
        height: cfg.model.image_height as u32,
        patch: cfg.model.patch as u32,
        shuffle,
        seed: cfg.train.seed,
        drop_last: false,
        ..LoaderConfig::default()
    }
}

/// A host batch of `b` random images and masks, an ego at 8 m/s, a straight expert and no scene
/// geometry (so the score targets cost nothing): what the model bench and `ntr selftest` step on.
pub fn synthetic_batch(m: &ModelConfig, b: usize, seed: u64) -> HostBatch {
    let (v, k) = (m.views(), crate::data::CATEGORIES.len());
    let (hp, wp) = m.grid();
    let mut rng = Rng::new(seed);
    HostBatch {
        batch: b,
        views: v,
        height: m.image_height,
        width: m.image_width,
        categories: k,
        hp,
        wp,
        horizon: m.poses,
        images: (0..b * v * 3 * m.image_height * m.image_width)
            .map(|_| rng.uniform())
            .collect(),
        masks: (0..b * v * k * hp * wp).map(|_| rng.uniform()).collect(),
        mask_valid: vec![1.0; b * v],
        ego: (0..b * 11)
            .map(|i| if i % 11 == 3 { 8.0 } else { 0.0 })
            .collect(),
        expert: (0..b * m.poses)
            .flat_map(|i| [4.0 * ((i % m.poses) + 1) as f32 * m.pose_dt, 0.0, 0.0])
            .collect(),
        samples: Vec::new(),
    }
}
