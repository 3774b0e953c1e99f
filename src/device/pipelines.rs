//! Compiled pipelines: one per kernel and set of defines, compiled on first use or ahead of
//! it (the warm start), and the list of those a kind of process used, kept next to the
//! driver's pipeline cache.
//!
//! On lavapipe a pipeline costs 5-500 ms even when Mesa's shader cache has its machine code
//! (naga's WGSL, SPIR-V to NIR and NIR to LLVM IR run every time): the small preset's first
//! training step spent 4.6 s of its 7 s creating 64 pipelines, 4.1 s of it on the 32 x 16
//! matmul tiles. So a process that names its kind (`Gpu::warm_start`: `ntr train`, `eval`,
//! the model bench) compiles the pipelines the last process of that kind used on background
//! threads from the moment the device exists, while it loads data and records its first
//! step, and the dispatches that need one first wait for it instead of compiling it again.
use super::kernel::{shader_source, Access, Kernel, Variant};
use super::Gpu;
use super::PipelineKey;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

pub(crate) struct Pipeline {
    pub(crate) pipeline: wgpu::ComputePipeline,
    pub(crate) layout: wgpu::BindGroupLayout,
}

/// A pipeline, compiled at most once whichever thread asks first (the others wait).
#[derive(Default)]
pub(crate) struct Slot {
    pipeline: OnceLock<Arc<Pipeline>>,
    /// A dispatch asked for it (what the used list records), not only the warm start.
    used: AtomicBool,
}

/// The warm start's state: the used list's file, the pipelines used in first-use order,
/// and the background threads.
#[derive(Default)]
pub(crate) struct WarmStart {
    list: OnceLock<PathBuf>,
    used: Mutex<Vec<String>>,
    /// Entries of `used` already in the file.
    written: AtomicUsize,
    stop: AtomicBool,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
    /// Pipelines the background threads compiled, and how many threads there are.
    ahead: AtomicU64,
    threads: AtomicUsize,
}

/// wgpu's per-access shader bounds checks: on unless `NTR_SHADER_CHECKS=0`.
fn checks_enabled() -> bool {
    std::env::var("NTR_SHADER_CHECKS").map_or(true, |v| v != "0")
}

/// The warm start's list for processes of kind `kind`, beside the pipeline cache file.
fn list_path(cache: &Path, kind: &str) -> PathBuf {
    PathBuf::from(format!("{}.{kind}{LIST_SUFFIX}", cache.display()))
}

const LIST_SUFFIX: &str = ".pipelines";

fn defines_key(defines: &[(&str, u32)]) -> String {
    defines.iter().map(|(n, v)| format!("{n}={v};")).collect()
}

impl Gpu {
    /// The slot of (family, entry, defines key), made on first ask.
    fn slot(&self, key: &PipelineKey) -> Arc<Slot> {
        let mut map = self.pipelines.lock().unwrap();
        if let Some(s) = map.get(key) {
            return s.clone();
        }
        map.entry(key.clone()).or_default().clone()
    }

    /// The pipeline of `k` with `defines` for a dispatch: compiled now, or by the warm start
    /// (waiting for it if it is compiling it now).
    pub(crate) fn pipeline(&self, k: &'static Kernel, defines: &[(&str, u32)]) -> Arc<Pipeline> {
        let key = (k.family, k.entry, defines_key(defines));
        let slot = self.slot(&key);
        if !slot.used.swap(true, Ordering::Relaxed) {
            let name = format!("{}.{} {}", k.family, k.entry, key.2);
            self.warm.used.lock().unwrap().push(name);
        }
        slot.pipeline
            .get_or_init(|| self.compile(k, defines, &key.2, false))
            .clone()
    }

    fn compile(
        &self,
        k: &'static Kernel,
        defines: &[(&str, u32)],
        key_defs: &str,
        ahead: bool,
    ) -> Arc<Pipeline> {
        let started = std::time::Instant::now();
        let source = shader_source(k, defines).unwrap_or_else(|e| panic!("{e}"));
        let _api = self.api.hold();
        let desc = wgpu::ShaderModuleDescriptor {
            label: Some(k.family),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        };
        // Bounds checks are on by default: on lavapipe they cost nothing measurable, and on a
        // real GPU a host-side size bug would otherwise corrupt memory.
        // SAFETY (NTR_SHADER_CHECKS=0): every kernel clamps its indices or guards its stores
        // (verified by kernels_tests/), so without the checks they only cost time.
        let module = if checks_enabled() {
            self.device.create_shader_module(desc)
        } else {
            unsafe {
                self.device
                    .create_shader_module_trusted(desc, wgpu::ShaderRuntimeChecks::unchecked())
            }
        };
        let module_s = started.elapsed().as_secs_f64();
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            // each dispatch's parameters are a block of one arena: a dynamic offset, so that
            // the bind group does not depend on it (device::bindings)
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: true,
                min_binding_size: None,
            },
            count: None,
        }];
        let tex_inputs = defines.iter().any(|&(n, v)| n == "TEX" && v != 0);
        for (i, a) in k.bindings.iter().enumerate() {
            let texture = *a == Access::Texture || (*a == Access::Input && tex_inputs);
            let ty = match texture {
                true => wgpu::BindingType::StorageTexture {
                    access: wgpu::StorageTextureAccess::ReadOnly,
                    format: wgpu::TextureFormat::Rgba32Float,
                    view_dimension: wgpu::TextureViewDimension::D2,
                },
                false => wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage {
                        read_only: *a != Access::ReadWrite,
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
            };
            entries.push(wgpu::BindGroupLayoutEntry {
                binding: i as u32 + 1,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty,
                count: None,
            });
        }
        // the device's per-stage binding limits (NTR_LIMITS=webgpu: 8 storage buffers, 4
        // storage textures), named here rather than as a wgpu validation error; no kernel exceeds
        // them (kernels_tests/shader_variants.rs checks the WebGPU defaults)
        let storage = entries
            .iter()
            .filter(|e| {
                matches!(
                    e.ty,
                    wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Storage { .. },
                        ..
                    }
                )
            })
            .count() as u32;
        let textures = entries.len() as u32 - 1 - storage;
        let l = &self.limits;
        assert!(
            storage <= l.max_storage_buffers_per_shader_stage
                && textures <= l.max_storage_textures_per_shader_stage,
            "{}.{}: binds {storage} storage buffers and {textures} storage textures; the device \
             allows {} and {} per shader stage",
            k.family,
            k.entry,
            l.max_storage_buffers_per_shader_stage,
            l.max_storage_textures_per_shader_stage
        );
        let layout = self
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some(k.entry),
                entries: &entries,
            });
        let pl = self
            .device
            .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(k.entry),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            });
        let pipeline = self
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(k.entry),
                layout: Some(&pl),
                module: &module,
                entry_point: Some(k.entry),
                compilation_options: Default::default(),
                cache: self.pipeline_cache.as_ref().map(|c| &c.cache),
            });
        if let Some(c) = &self.pipeline_cache {
            c.mark_dirty();
        }
        {
            let total = started.elapsed().as_secs_f64();
            let mut c = self.compiles.lock().unwrap();
            c.0 += 1;
            c.1 += total;
            if std::env::var("NTR_COMPILE_LOG").is_ok_and(|v| v != "0") {
                eprintln!(
                    "ntr: compiled {}.{} {key_defs} in {:.0} ms (shader module {:.0} ms){}",
                    k.family,
                    k.entry,
                    total * 1e3,
                    module_s * 1e3,
                    if ahead { ", ahead of use" } else { "" }
                );
            }
        }
        Arc::new(Pipeline { pipeline, layout })
    }

    /// Start the warm start for processes of kind `kind` ("train", "eval", ...): compile the
    /// pipelines the last such process used on background threads (one per core, at most
    /// four) in the order it first used them, and record this process's for the next. A
    /// dispatch whose pipeline no thread has started compiles it itself; one that a thread
    /// is compiling waits for it (on 2 cores, two threads from the front of the list did
    /// better than one from the back: docs/engine.md#execution-model). `variants` lists
    /// every variant the host can request (`kernels::variants`); a listed name outside it (a
    /// list from another version) is skipped. Off with the pipeline cache (`NTR_PIPELINE_CACHE=0`, or no cache) and with
    /// `NTR_WARM_START=0`; a second call does nothing.
    pub fn warm_start(
        &'static self,
        kind: &str,
        variants: impl FnOnce() -> Vec<Variant> + Send + 'static,
    ) {
        if std::env::var("NTR_WARM_START").is_ok_and(|v| v.trim() == "0") {
            return;
        }
        let Some(cache) = &self.pipeline_cache else {
            return;
        };
        let path = list_path(&cache.path, kind);
        let listed: Vec<String> = std::fs::read_to_string(&path)
            .map(|t| t.lines().map(str::to_string).collect())
            .unwrap_or_default();
        if self.warm.list.set(path).is_err() {
            return;
        }
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .clamp(1, 4);
        self.warm.threads.store(threads, Ordering::Relaxed);
        let spawned = std::thread::Builder::new()
            .name("ntr-warm".into())
            .spawn(move || {
                let mut known: std::collections::HashMap<String, Variant> =
                    variants().into_iter().map(|v| (v.name(), v)).collect();
                let todo: Vec<Variant> = listed.iter().filter_map(|n| known.remove(n)).collect();
                let next = AtomicUsize::new(0);
                let work = || {
                    while !self.warm.stop.load(Ordering::Relaxed) {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(v) = todo.get(i) else {
                            break;
                        };
                        let key = (v.kernel.family, v.kernel.entry, defines_key(&v.defines));
                        self.slot(&key).pipeline.get_or_init(|| {
                            let p = self.compile(v.kernel, &v.defines, &key.2, true);
                            self.warm.ahead.fetch_add(1, Ordering::Relaxed);
                            p
                        });
                    }
                };
                std::thread::scope(|s| {
                    for _ in 1..threads {
                        s.spawn(work);
                    }
                    work();
                });
            });
        if let Ok(t) = spawned {
            *self.warm.thread.lock().unwrap() = Some(t);
        }
    }

    /// Stop the warm start's threads after the pipelines they are compiling, and wait for
    /// them (before the process exits: a driver's compiler may not survive its own exit
    /// handlers running beside it).
    pub fn stop_warm_start(&self) {
        self.warm.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.warm.thread.lock().unwrap().take() {
            let _ = t.join();
        }
    }

    /// The pipelines dispatches used, in first-use order, as "family.entry NAME=V;..."
    /// (`Variant::name`): what the warm start's list records.
    pub fn used_pipelines(&self) -> Vec<String> {
        self.warm.used.lock().unwrap().clone()
    }

    /// The warm start's lists beside the pipeline cache: (kind, pipelines listed), by kind;
    /// empty without the cache.
    pub fn warm_start_lists(&self) -> Vec<(String, usize)> {
        let Some(cache) = &self.pipeline_cache else {
            return Vec::new();
        };
        let (Some(dir), Some(file)) = (cache.path.parent(), cache.path.file_name()) else {
            return Vec::new();
        };
        let prefix = format!("{}.", file.to_string_lossy());
        let mut lists: Vec<(String, usize)> = std::fs::read_dir(dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                let kind = name.strip_prefix(&prefix)?.strip_suffix(LIST_SUFFIX)?;
                let n = std::fs::read_to_string(e.path()).ok()?.lines().count();
                Some((kind.to_string(), n))
            })
            .collect();
        lists.sort();
        lists
    }

    /// (pipelines the warm start compiled ahead of use, its threads).
    pub fn warm_start_stats(&self) -> (u64, usize) {
        (
            self.warm.ahead.load(Ordering::Relaxed),
            self.warm.threads.load(Ordering::Relaxed),
        )
    }

    /// Write the used list if dispatches used pipelines since the last write (with the
    /// pipeline cache, `save_pipeline_cache`).
    pub(crate) fn save_used_pipelines(&self) {
        let Some(path) = self.warm.list.get() else {
            return;
        };
        let used = self.warm.used.lock().unwrap();
        if used.len() == self.warm.written.swap(used.len(), Ordering::Relaxed) {
            return;
        }
        let text: String = used.iter().map(|n| format!("{n}\n")).collect();
        let _ = super::cache::write_atomic(path, text.as_bytes());
    }
}
