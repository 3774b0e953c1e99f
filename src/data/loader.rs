//! Batches of samples as GPU-ready tensors: images resized to the model's input size,
//! RGB in [0, 1] `[B, V, 3, H, W]` (the model normalises them once, on the GPU), semantic masks pooled to the patch grid as
//! per-category coverage fractions `[B, V, K, Hp, Wp]`, ego features `[B, 11]`, expert
//! trajectories `[B, T, 3]`, plus the `Sample`s themselves (geometry, raters) for the trainer.
//!
//! A background thread reads, decodes and batches ahead of the consumer (bounded channel).
//! Shuffling is deterministic: the same seed and epoch give the same batches.
use crate::data::mcap::{mcap_files, open_samples, ReadOptions};
use crate::data::sample::{Sample, CATEGORIES};
use crate::error::{Error, Result};
use crate::rng::Rng;
use crate::Tensor;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;

#[derive(Clone, Debug)]
pub struct LoaderConfig {
    pub batch_size: usize,
    /// Model input size in pixels; multiples of `patch`.
    pub width: u32,
    pub height: u32,
    pub patch: u32,
    pub shuffle: bool,
    pub seed: u64,
    /// Drop the last, smaller batch of an epoch.
    pub drop_last: bool,
    /// Batches prepared ahead by the background thread.
    pub prefetch: usize,
    /// Streaming (MCAP) sources shuffle file order and then within a buffer of this many
    /// samples; in-memory sources shuffle exactly.
    pub shuffle_buffer: usize,
    /// Threads resizing / pooling the cameras of a batch (0: all cores, up to 8).
    pub workers: usize,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        LoaderConfig {
            batch_size: 4,
            width: 224,
            height: 126,
            patch: 14,
            shuffle: true,
            seed: 0,
            drop_last: false,
            prefetch: 2,
            shuffle_buffer: 256,
            workers: 0,
        }
    }
}

impl LoaderConfig {
    pub fn patch_grid(&self) -> (usize, usize) {
        (
            (self.height / self.patch) as usize,
            (self.width / self.patch) as usize,
        )
    }
    fn validate(&self) -> Result<()> {
        if self.batch_size == 0 || self.patch == 0 || self.width == 0 || self.height == 0 {
            return Err(Error::Config(format!(
                "loader: batch size, patch and image size must be > 0: {self:?}"
            )));
        }
        if !self.width.is_multiple_of(self.patch) || !self.height.is_multiple_of(self.patch) {
            return Err(Error::Config(format!(
                "loader: image size {}x{} is not a multiple of the patch size {}",
                self.width, self.height, self.patch
            )));
        }
        Ok(())
    }
}

/// One batch on the host. Layouts are row-major in the order of the shape comments.
#[derive(Clone, Debug)]
pub struct HostBatch {
    pub batch: usize,
    pub views: usize,
    pub height: usize,
    pub width: usize,
    pub categories: usize,
    /// Patch grid (rows, columns) of the masks.
    pub hp: usize,
    pub wp: usize,
    pub horizon: usize,
    /// [B, V, 3, H, W], RGB in [0, 1] (before ImageNet normalisation, which the model does).
    pub images: Vec<f32>,
    /// [B, V, K, Hp, Wp]: fraction of each patch covered by category k (0 without masks).
    pub masks: Vec<f32>,
    /// [B, V]: 1 where the camera has a mask.
    pub mask_valid: Vec<f32>,
    /// [B, 11]: `EgoState::features`.
    pub ego: Vec<f32>,
    /// [B, T, 3]: expert (x, y, heading) in the ego frame.
    pub expert: Vec<f32>,
    pub samples: Vec<Arc<Sample>>,
}

/// A batch on the GPU: what the model reads. The masks stay on the host, where Omega is
/// drawn from them (`Model::omega_for`).
pub struct Batch {
    /// [B, V, 3, H, W], RGB in [0, 1].
    pub images: Tensor,
    /// [B, 11].
    pub ego: Tensor,
    /// [B, T, 3].
    pub expert: Tensor,
}

impl HostBatch {
    /// Copy to the GPU (no readback; ordered with recorded dispatches).
    pub fn upload(&self) -> Result<Batch> {
        let (b, v) = (self.batch, self.views);
        Ok(Batch {
            images: Tensor::from_slice(&self.images, &[b, v, 3, self.height, self.width])?,
            ego: Tensor::from_slice(&self.ego, &[b, 11])?,
            expert: Tensor::from_slice(&self.expert, &[b, self.horizon, 3])?,
        })
    }
}

/// Taps of a separable resampling filter: for each output index, (first input index, weights).
/// Triangle filter with support `max(scale, 1)`: bilinear when enlarging, area-like (anti-aliased)
/// when shrinking. Pixel centres at `i + 0.5`.
fn filter_taps(n_in: usize, n_out: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = n_in as f64 / n_out as f64;
    let support = scale.max(1.0);
    (0..n_out)
        .map(|o| {
            let c = (o as f64 + 0.5) * scale;
            let lo = ((c - support).floor().max(0.0)) as usize;
            let hi = ((c + support).ceil() as usize).min(n_in);
            let mut w: Vec<f64> = (lo..hi)
                .map(|i| (1.0 - ((i as f64 + 0.5 - c) / support).abs()).max(0.0))
                .collect();
            let sum: f64 = w.iter().sum();
            if sum <= 0.0 {
                // Degenerate (n_in == 1 and far outside): nearest pixel.
                w = (lo..hi).map(|i| if i == lo { 1.0 } else { 0.0 }).collect();
            } else {
                w.iter_mut().for_each(|x| *x /= sum);
            }
            (lo, w.into_iter().map(|x| x as f32).collect())
        })
        .collect()
}

/// Resize RGB8 (`w x h`) to `ow x oh` into `out` = [3, oh, ow] with values in [0, 1] (the
/// model normalises on the GPU, once).
pub fn resize_image(rgb: &[u8], w: usize, h: usize, ow: usize, oh: usize, out: &mut [f32]) {
    assert_eq!(rgb.len(), w * h * 3);
    assert_eq!(out.len(), 3 * ow * oh);
    let (tx, ty) = (filter_taps(w, ow), filter_taps(h, oh));
    // Horizontal pass into [h, ow, 3], in 0..1.
    let mut tmp = vec![0f32; h * ow * 3];
    for y in 0..h {
        let row = &rgb[y * w * 3..(y + 1) * w * 3];
        for (x, (lo, ws)) in tx.iter().enumerate() {
            let mut acc = [0f32; 3];
            for (j, &wt) in ws.iter().enumerate() {
                let p = &row[(lo + j) * 3..(lo + j) * 3 + 3];
                for c in 0..3 {
                    acc[c] += wt * p[c] as f32;
                }
            }
            let o = (y * ow + x) * 3;
            for c in 0..3 {
                tmp[o + c] = acc[c] / 255.0;
            }
        }
    }
    // Vertical pass into planar [3, oh, ow].
    for (y, (lo, ws)) in ty.iter().enumerate() {
        for x in 0..ow {
            let mut acc = [0f32; 3];
            for (j, &wt) in ws.iter().enumerate() {
                let o = ((lo + j) * ow + x) * 3;
                for c in 0..3 {
                    acc[c] += wt * tmp[o + c];
                }
            }
            for c in 0..3 {
                out[(c * oh + y) * ow + x] = acc[c];
            }
        }
    }
}

/// Overlap of source pixels with each of `n_out` equal cells spanning `n_in` pixels:
/// (first pixel, overlap length in pixels) per cell.
fn cell_overlaps(n_in: usize, n_out: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|o| {
            let (a, b) = (o as f64 * scale, (o + 1) as f64 * scale);
            let lo = a.floor() as usize;
            let hi = (b.ceil() as usize).min(n_in);
            let w = (lo..hi)
                .map(|i| ((b.min(i as f64 + 1.0) - a.max(i as f64)).max(0.0) / scale) as f32)
                .collect();
            (lo, w)
        })
        .collect()
}

/// Per-category coverage of each patch: `out` = [K, hp, wp], the area fraction of the patch
/// (in source pixels, fractional overlaps counted exactly) whose mask has bit k set.
pub fn mask_coverage(bits: &[u8], w: usize, h: usize, hp: usize, wp: usize, out: &mut [f32]) {
    let k = CATEGORIES.len();
    assert_eq!(bits.len(), w * h);
    assert_eq!(out.len(), k * hp * wp);
    out.fill(0.0);
    let (cx, cy) = (cell_overlaps(w, wp), cell_overlaps(h, hp));
    // Horizontal: per source row and patch column, weighted bit counts [h, wp, K].
    let mut tmp = vec![0f32; h * wp * k];
    for y in 0..h {
        for (px, (lo, ws)) in cx.iter().enumerate() {
            let acc = &mut tmp[(y * wp + px) * k..][..k];
            for (j, &wt) in ws.iter().enumerate() {
                let m = bits[y * w + lo + j];
                for (c, a) in acc.iter_mut().enumerate() {
                    if m >> c & 1 == 1 {
                        *a += wt;
                    }
                }
            }
        }
    }
    for (py, (lo, ws)) in cy.iter().enumerate() {
        for px in 0..wp {
            for (j, &wt) in ws.iter().enumerate() {
                let src = &tmp[((lo + j) * wp + px) * k..][..k];
                for c in 0..k {
                    out[(c * hp + py) * wp + px] += wt * src[c];
                }
            }
        }
    }
}

/// Convert samples to one host batch (all must share the camera count and horizon).
pub fn make_batch(samples: Vec<Arc<Sample>>, cfg: &LoaderConfig) -> Result<HostBatch> {
    cfg.validate()?;
    let first = samples
        .first()
        .ok_or_else(|| Error::Data("loader: empty batch".into()))?;
    let (b, v, t, k) = (
        samples.len(),
        first.cameras.len(),
        first.expert.poses.len(),
        CATEGORIES.len(),
    );
    let (oh, ow) = (cfg.height as usize, cfg.width as usize);
    let (hp, wp) = cfg.patch_grid();
    for s in &samples {
        if s.cameras.len() != v || s.expert.poses.len() != t {
            return Err(Error::Data(format!(
                "loader: sample {} at log time {} has {} cameras and {} expert poses, the batch's first ({} at {}) {v} and {t}",
                s.scene, s.timestamp_ns, s.cameras.len(), s.expert.poses.len(), first.scene, first.timestamp_ns
            )));
        }
    }
    let mut hb = HostBatch {
        batch: b,
        views: v,
        height: oh,
        width: ow,
        categories: k,
        hp,
        wp,
        horizon: t,
        images: vec![0.0; b * v * 3 * oh * ow],
        masks: vec![0.0; b * v * k * hp * wp],
        mask_valid: vec![0.0; b * v],
        ego: Vec::with_capacity(b * 11),
        expert: Vec::with_capacity(b * t * 3),
        samples: Vec::new(),
    };
    let (img_n, mask_n) = (3 * oh * ow, k * hp * wp);
    for s in &samples {
        for c in &s.cameras {
            let (w, h) = (c.calib.width as usize, c.calib.height as usize);
            if c.rgb.len() != w * h * 3 || (!c.mask_bits.is_empty() && c.mask_bits.len() != w * h) {
                return Err(Error::Data(format!(
                    "loader: sample {} at log time {}: camera {} pixel buffers do not match {w}x{h}",
                    s.scene, s.timestamp_ns, c.calib.name
                )));
            }
        }
        hb.ego.extend_from_slice(&s.ego.features());
        for p in &s.expert.poses {
            hb.expert.extend_from_slice(&[p.x, p.y, p.heading]);
        }
    }
    // One job per (sample, camera), writing disjoint slices: the result does not depend on
    // the number of threads.
    let mut jobs: Vec<_> = samples
        .iter()
        .flat_map(|s| s.cameras.iter())
        .zip(hb.images.chunks_mut(img_n))
        .zip(hb.masks.chunks_mut(mask_n))
        .zip(hb.mask_valid.iter_mut())
        .collect();
    let workers = match cfg.workers {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get().min(8)),
        n => n,
    }
    .min(jobs.len())
    .max(1);
    let per = jobs.len().div_ceil(workers);
    std::thread::scope(|scope| {
        for part in jobs.chunks_mut(per) {
            scope.spawn(move || {
                for (((c, img), mask), valid) in part.iter_mut() {
                    let (w, h) = (c.calib.width as usize, c.calib.height as usize);
                    resize_image(&c.rgb, w, h, ow, oh, img);
                    if !c.mask_bits.is_empty() {
                        mask_coverage(&c.mask_bits, w, h, hp, wp, mask);
                        **valid = 1.0;
                    }
                }
            });
        }
    });
    hb.samples = samples;
    Ok(hb)
}

/// SplitMix64, seeded per epoch, for shuffling.
/// The shuffle stream of one epoch (the crate's SplitMix64).
fn epoch_rng(seed: u64, epoch: usize) -> Rng {
    Rng::new(seed ^ (epoch as u64).wrapping_mul(0xD1B5_4A32_D192_ED03))
}

/// Where a loader's samples come from: held in memory, or read from MCAP files each epoch.
enum SampleSource {
    Memory(Arc<Vec<Arc<Sample>>>),
    Mcap {
        files: Vec<PathBuf>,
        opts: ReadOptions,
    },
}

pub struct Loader {
    source: SampleSource,
    cfg: LoaderConfig,
}

impl Loader {
    /// From samples in memory (tests, small datasets): exact shuffling per epoch.
    pub fn from_samples(samples: Vec<Sample>, cfg: &LoaderConfig) -> Result<Self> {
        cfg.validate()?;
        if samples.is_empty() {
            return Err(Error::Data("loader: no samples".into()));
        }
        Ok(Loader {
            source: SampleSource::Memory(Arc::new(samples.into_iter().map(Arc::new).collect())),
            cfg: cfg.clone(),
        })
    }

    /// Streaming from an MCAP file or a directory of them.
    pub fn from_mcap(path: &Path, opts: &ReadOptions, cfg: &LoaderConfig) -> Result<Self> {
        cfg.validate()?;
        let files = mcap_files(path)?;
        Ok(Loader {
            source: SampleSource::Mcap {
                files,
                opts: opts.clone(),
            },
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &LoaderConfig {
        &self.cfg
    }

    /// Batches per epoch, when known without reading (in-memory sources).
    pub fn batches_per_epoch(&self) -> Option<usize> {
        match &self.source {
            SampleSource::Memory(s) => Some(if self.cfg.drop_last {
                s.len() / self.cfg.batch_size
            } else {
                s.len().div_ceil(self.cfg.batch_size)
            }),
            SampleSource::Mcap { .. } => None,
        }
    }

    /// The batches of one epoch, prepared by a background thread.
    pub fn epoch(&self, epoch: usize) -> EpochIter {
        let (tx, rx) = sync_channel::<Result<HostBatch>>(self.cfg.prefetch.max(1));
        let cfg = self.cfg.clone();
        let mut rng = epoch_rng(cfg.seed, epoch);
        let source = match &self.source {
            SampleSource::Memory(s) => SampleSource::Memory(s.clone()),
            SampleSource::Mcap { files, opts } => SampleSource::Mcap {
                files: files.clone(),
                opts: opts.clone(),
            },
        };
        let worker = std::thread::spawn(move || {
            let mut pending: Vec<Arc<Sample>> = Vec::with_capacity(cfg.batch_size);
            // Returns false when the consumer has gone.
            let emit = |s: Arc<Sample>, pending: &mut Vec<Arc<Sample>>| -> bool {
                pending.push(s);
                if pending.len() < cfg.batch_size {
                    return true;
                }
                tx.send(make_batch(std::mem::take(pending), &cfg)).is_ok()
            };
            match source {
                SampleSource::Memory(all) => {
                    let mut order: Vec<usize> = (0..all.len()).collect();
                    if cfg.shuffle {
                        rng.shuffle(&mut order);
                    }
                    for i in order {
                        if !emit(all[i].clone(), &mut pending) {
                            return;
                        }
                    }
                }
                SampleSource::Mcap { mut files, opts } => {
                    if cfg.shuffle {
                        rng.shuffle(&mut files);
                    }
                    let cap = if cfg.shuffle {
                        cfg.shuffle_buffer.max(1)
                    } else {
                        1
                    };
                    let mut buf: Vec<Arc<Sample>> = Vec::with_capacity(cap);
                    for f in files {
                        let stream = match open_samples(&f, &opts) {
                            Ok(s) => s,
                            Err(e) => {
                                let _ = tx.send(Err(e));
                                return;
                            }
                        };
                        for s in stream {
                            let s = match s {
                                Ok(s) => Arc::new(s),
                                Err(e) => {
                                    let _ = tx.send(Err(e));
                                    return;
                                }
                            };
                            if buf.len() < cap {
                                buf.push(s);
                                continue;
                            }
                            let i = rng.below(cap);
                            let out = std::mem::replace(&mut buf[i], s);
                            if !emit(out, &mut pending) {
                                return;
                            }
                        }
                    }
                    if cfg.shuffle {
                        rng.shuffle(&mut buf);
                    }
                    for s in buf {
                        if !emit(s, &mut pending) {
                            return;
                        }
                    }
                }
            }
            if !pending.is_empty() && !cfg.drop_last {
                let _ = tx.send(make_batch(pending, &cfg));
            }
        });
        EpochIter {
            rx: Some(rx),
            worker: Some(worker),
        }
    }
}

/// Iterator over one epoch's batches; dropping it stops the background thread.
pub struct EpochIter {
    rx: Option<Receiver<Result<HostBatch>>>,
    worker: Option<std::thread::JoinHandle<()>>,
}

impl Iterator for EpochIter {
    type Item = Result<HostBatch>;
    fn next(&mut self) -> Option<Result<HostBatch>> {
        self.rx.as_ref()?.recv().ok()
    }
}

impl Drop for EpochIter {
    fn drop(&mut self) {
        self.rx = None; // the worker's next send fails and it returns
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}
