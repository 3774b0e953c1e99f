//! The driver's pipeline cache on disk (Vulkan's VkPipelineCache through wgpu): loaded when
//! the device is created, passed to every compute pipeline, and written back after new
//! pipelines were compiled, so a later process skips the driver's compile of the pipelines it
//! has seen. Where: `NTR_PIPELINE_CACHE_DIR`, else `$XDG_CACHE_HOME/ntr`, else
//! `$HOME/.cache/ntr`; the file is named by `wgpu::util::pipeline_cache_key` (vendor and
//! device) and wgpu checks the driver version in the data. `NTR_PIPELINE_CACHE=0` turns it
//! off.
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Mutex;

pub(crate) struct PipelineDiskCache {
    pub(crate) cache: wgpu::PipelineCache,
    pub(crate) path: PathBuf,
    pub(crate) loaded_bytes: usize,
    /// Pipelines created with the cache since the last save.
    dirty: AtomicU64,
    warned: AtomicBool,
    saving: Mutex<()>,
}

fn cache_dir() -> Option<PathBuf> {
    let var = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    var("NTR_PIPELINE_CACHE_DIR")
        .or_else(|| var("XDG_CACHE_HOME").map(|d| d.join("ntr")))
        .or_else(|| var("HOME").map(|d| d.join(".cache").join("ntr")))
}

impl PipelineDiskCache {
    pub(crate) fn open(device: &wgpu::Device, info: &wgpu::AdapterInfo) -> Option<Self> {
        if std::env::var("NTR_PIPELINE_CACHE").is_ok_and(|v| v.trim() == "0") {
            return None;
        }
        let name = wgpu::util::pipeline_cache_key(info)?;
        let path = cache_dir()?.join(name);
        let data = std::fs::read(&path).ok();
        // SAFETY: the data is what `PipelineCache::get_data` wrote for an adapter with this
        // key (or anything else at that path: wgpu validates its header, the driver its own,
        // and `fallback` gives an empty cache when either rejects it).
        let cache = unsafe {
            device.create_pipeline_cache(&wgpu::PipelineCacheDescriptor {
                label: Some("ntr.pipelines"),
                data: data.as_deref(),
                fallback: true,
            })
        };
        Some(PipelineDiskCache {
            cache,
            path,
            loaded_bytes: data.map_or(0, |d| d.len()),
            dirty: AtomicU64::new(0),
            warned: AtomicBool::new(false),
            saving: Mutex::new(()),
        })
    }

    pub(crate) fn mark_dirty(&self) {
        self.dirty.fetch_add(1, Ordering::Relaxed);
    }

    pub(crate) fn save_if_dirty(&self) {
        if self.dirty.load(Ordering::Relaxed) == 0 {
            return;
        }
        let _one = self.saving.lock().unwrap_or_else(|e| e.into_inner());
        if self.dirty.swap(0, Ordering::Relaxed) == 0 {
            return;
        }
        let Some(data) = self.cache.get_data() else {
            return;
        };
        let written = write_atomic(&self.path, &data);
        if let Err(e) = written {
            if !self.warned.swap(true, Ordering::Relaxed) {
                eprintln!(
                    "ntr: could not write the pipeline cache {}: {e} (NTR_PIPELINE_CACHE_DIR \
                     moves it, NTR_PIPELINE_CACHE=0 turns it off)",
                    self.path.display()
                );
            }
        }
    }
}

/// Write `data` to `path` through a temporary file renamed over it, so that a reader sees
/// the old file or the new one, never a part.
pub(crate) fn write_atomic(path: &std::path::Path, data: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    let written = path
        .parent()
        .map_or(Ok(()), std::fs::create_dir_all)
        .and_then(|_| std::fs::write(&tmp, data))
        .and_then(|_| std::fs::rename(&tmp, path));
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}
