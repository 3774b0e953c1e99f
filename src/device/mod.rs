//! The GPU: one shared device per process, a pipeline cache, a buffer pool and a command
//! recorder that batches many dispatches into one submit.
//!
//! Ops record compute dispatches into the current command encoder; nothing runs until
//! `flush` (or a download, which flushes). Dispatch parameters go into one uniform arena that
//! is written once per submit, so a training step costs a handful of submits, not hundreds.
//! Consecutive dispatches share one compute pass (split only by copies, clears, readbacks
//! and profiles' per-kernel timestamps) and reuse cached bind groups (`bindings`).
mod adapter;
mod alias;
mod bindings;
mod cache;
mod kernel;
mod pipelines;
mod pool;
mod profile;
mod recorder;
mod timer;
pub mod unroll;

pub use adapter::{choose_adapter, enumerate_adapters, parse_backends, DeviceOptions};
pub use kernel::{
    shader_source, split_groups, Access, BufSlice, Kernel, Params, Resource, Variant,
};
pub use pool::{PoolFigures, PooledBuffer, PooledTexture, DEFAULT_IDLE_LIMIT, FLAT_TEXELS};
pub use profile::{DispatchStats, HostClock, KernelProfile, Work, WorkRow};
pub use recorder::PhaseGuard;
pub use timer::GpuTimer;

use crate::error::{Error, Result};
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

/// Tile choices per adapter class: what is fastest on lavapipe is not what is fastest on a GPU.
#[derive(Clone, Copy, Debug)]
pub struct Tuning {
    /// Outputs per invocation of the register-tiled matmul (rows, columns; columns % 4 == 0).
    pub mm_tile: (u32, u32),
    /// Matmul workgroup (x over columns, y over rows).
    pub mm_workgroup: (u32, u32),
    /// The workgroup-tiled matmul (matmul.wgsl's matmul_tiled: a workgroup computes an
    /// (mm_tile.0 * y) x (mm_tile.1 * x) block, K tiles in workgroup memory) instead of
    /// per-invocation register tiles read straight from memory; storage-buffer operands
    /// only. `NTR_MM_TILED=0|1`.
    pub mm_tiled: bool,
    /// Read kernel inputs (matmul operands, `Access::Input` tensors) through flat rgba32float
    /// texture copies bound as read-only storage textures: on llvmpipe an image load costs a
    /// fraction of a storage-buffer load per float. Off where the adapter cannot bind
    /// rgba32float read-only storage textures. `NTR_TEXTURES=0|1`.
    pub textures: bool,
    /// Attention as matmuls through materialized scores (kernels::attention, the scores path) instead
    /// of the fused kernel: faster where the matmul reads textures. `NTR_ATTN_SCORES=0|1`.
    pub attn_scores: bool,
    /// Most bytes of transient scores one attention call holds on the scores path; a
    /// larger batch is split into chunks. `NTR_ATTN_SCORE_BYTES=N`.
    pub attn_score_bytes: usize,
    /// Tiles of the fused attention kernel (kernels::attention, the fused path).
    pub attn_tiles: AttentionTiles,
    /// The fused path as FlashAttention-2 style kernels: one row per invocation with its
    /// accumulators in registers and the other side's rows in workgroup-memory tiles,
    /// instead of register blocks read from global memory. `NTR_ATTN_FLASH=0|1`.
    pub attn_flash: bool,
    /// LayerNorm's forward and input gradient with one workgroup per row instead of one
    /// invocation per row (`NTR_LN_WORKGROUP=0|1`).
    pub ln_workgroup: bool,
    /// Bias gradients (`matmul::bias_backward`) of more than 256 rows through the two-pass
    /// column sum (`reduce::sum_cols`) instead of one serial sum per column: more workgroups,
    /// which a GPU needs and a 2-core CPU does not. `NTR_BIAS_TWO_PASS=0|1`.
    pub bias_two_pass: bool,
    /// Texture bytes of operand copies kept for later reads of the same unchanged range
    /// (`Gpu::buffer_to_texture`'s copy cache; 0: copy at every read). `NTR_COPY_CACHE_MB=N`.
    pub copy_cache_bytes: u64,
    /// Operand textures as aliases of their buffers' memory instead of copies (lavapipe on
    /// Vulkan, which lays linear images out as the flat copies: `device::alias`).
    /// `NTR_ALIAS_TEXTURES=0|1`.
    pub alias_textures: bool,
    /// Submit after this many recorded commands, so the GPU starts on a step's first
    /// kernels while the host still records the rest (0: only when a readback, an upload
    /// or the parameter arena forces it). `NTR_SUBMIT_EVERY=N`.
    pub submit_every: usize,
}

/// Tile sizes of the fused attention kernel, prepended to its shader as constants.
#[derive(Clone, Copy, Debug)]
pub struct AttentionTiles {
    /// Invocations per workgroup.
    pub wg: u32,
    /// Query rows per invocation and keys per block (forward, dQ).
    pub tq: u32,
    pub bk: u32,
    /// Key rows per invocation and queries per block (dK, dV).
    pub tk: u32,
    pub bq: u32,
}

/// Recorded commands per submit by default (`Tuning::submit_every`).
const SUBMIT_EVERY: usize = 256;

/// "AxB" as two numbers.
fn parse_pair(v: &str) -> Option<(u32, u32)> {
    let (a, b) = v.trim().split_once('x')?;
    Some((a.trim().parse().ok()?, b.trim().parse().ok()?))
}

impl Tuning {
    /// The defaults for this adapter class, overridable with `NTR_MM_TILE=RxC`,
    /// `NTR_MM_WORKGROUP=XxY`, `NTR_MM_TILED`, `NTR_TEXTURES`, `NTR_ATTN_SCORES`,
    /// `NTR_ATTN_FLASH`, `NTR_LN_WORKGROUP`, `NTR_BIAS_TWO_PASS`, `NTR_SUBMIT_EVERY` and
    /// `NTR_ATTN_SCORE_BYTES` for tuning on new hardware; a value that does not parse is an error naming the form.
    /// `NTR_TUNING=cpu|gpu` starts from that class's defaults on any adapter (so the GPU
    /// kernels' variants run in CI on lavapipe too).
    fn for_adapter(info: &wgpu::AdapterInfo) -> Result<Self> {
        let var = |k: &str| std::env::var(k).ok().filter(|v| !v.trim().is_empty());
        let mut t = match var("NTR_TUNING").as_deref().map(str::trim) {
            None => Self::default_for(info),
            Some("cpu") => Self::cpu(),
            Some("gpu") => Self::gpu(),
            Some(v) => {
                return Err(Error::Config(format!(
                    "NTR_TUNING={v:?}: expected cpu or gpu (the tuning class to start from)"
                )))
            }
        };
        if let Some(v) = var("NTR_MM_TILE") {
            t.mm_tile = Self::parse_mm_tile(&v)?;
        }
        if let Some(v) = var("NTR_MM_WORKGROUP") {
            t.mm_workgroup = Self::parse_mm_workgroup(&v)?;
        }
        if let Some(v) = var("NTR_TEXTURES") {
            t.textures = v != "0";
        }
        if let Some(v) = var("NTR_ATTN_SCORES") {
            t.attn_scores = v != "0";
        }
        if let Some(v) = var("NTR_MM_TILED") {
            t.mm_tiled = v != "0";
        }
        if let Some(v) = var("NTR_ATTN_FLASH") {
            t.attn_flash = v != "0";
        }
        if let Some(v) = var("NTR_LN_WORKGROUP") {
            t.ln_workgroup = v != "0";
        }
        if let Some(v) = var("NTR_BIAS_TWO_PASS") {
            t.bias_two_pass = v != "0";
        }
        if let Some(v) = var("NTR_SUBMIT_EVERY") {
            t.submit_every = v.trim().parse().map_err(|_| {
                Error::Config(format!(
                    "NTR_SUBMIT_EVERY={v:?}: expected a number of commands per submit, e.g. 256 (0: none)"
                ))
            })?;
        }
        if let Some(v) = var("NTR_ALIAS_TEXTURES") {
            t.alias_textures = v != "0";
        }
        if let Some(v) = var("NTR_COPY_CACHE_MB") {
            let mb: u64 = v.trim().parse().map_err(|_| {
                Error::Config(format!(
                    "NTR_COPY_CACHE_MB={v:?}: expected a number of MiB, e.g. 768 (0: no cache)"
                ))
            })?;
            t.copy_cache_bytes = mb << 20;
        }
        if let Some(v) = var("NTR_ATTN_SCORE_BYTES") {
            t.attn_score_bytes = v.trim().parse().map_err(|_| {
                Error::Config(format!(
                    "NTR_ATTN_SCORE_BYTES={v:?}: expected a number of bytes, e.g. 134217728"
                ))
            })?;
        }
        Ok(t)
    }

    /// `NTR_MM_TILE`: "RxC", outputs per invocation, both positive multiples of 4 (e.g. 16x16).
    pub fn parse_mm_tile(v: &str) -> Result<(u32, u32)> {
        parse_pair(v)
            .filter(|(r, c)| r % 4 == 0 && c % 4 == 0 && *r > 0 && *c > 0)
            .ok_or_else(|| {
                Error::Config(format!(
                    "NTR_MM_TILE={v:?}: expected RxC with R and C positive multiples of 4, \
                     e.g. 16x16"
                ))
            })
    }

    /// `NTR_MM_WORKGROUP`: "XxY", powers of two with X * Y <= 256 (e.g. 8x4), so that narrow
    /// products can regroup the lanes (see matmul.wgsl).
    pub fn parse_mm_workgroup(v: &str) -> Result<(u32, u32)> {
        parse_pair(v)
            .filter(|(x, y)| x.is_power_of_two() && y.is_power_of_two() && x * y <= 256)
            .ok_or_else(|| {
                Error::Config(format!(
                    "NTR_MM_WORKGROUP={v:?}: expected XxY with X and Y powers of two and \
                     X * Y <= 256, e.g. 8x4"
                ))
            })
    }

    fn default_for(info: &wgpu::AdapterInfo) -> Self {
        match info.device_type {
            wgpu::DeviceType::Cpu => Self::cpu(),
            _ => Self::gpu(),
        }
    }

    /// CPU adapters (llvmpipe): big per-invocation tiles, small workgroups, no shared memory,
    /// inputs through textures. The matmul is texel-fetch bound, so the biggest tile that
    /// still compiles in seconds: 32x16 (~5 s per layout, 19.5 GFLOP/s at 512^3 on the CI
    /// machine), against 16x16 (~2 s, 16) and 32x32 (~18 s, 22.7).
    pub fn cpu() -> Self {
        Tuning {
            mm_tile: (32, 16),
            mm_workgroup: (8, 4),
            mm_tiled: false,
            textures: true,
            attn_scores: true,
            attn_score_bytes: 128 << 20,
            // every per-lane value costs a gather, so big register blocks; past ~128
            // scores per invocation the blocks stop being unrolled and speed collapses
            attn_tiles: AttentionTiles {
                wg: 16,
                tq: 16,
                bk: 8,
                tk: 8,
                bq: 8,
            },
            attn_flash: false,
            ln_workgroup: false,
            bias_two_pass: false,
            copy_cache_bytes: pool::DEFAULT_COPY_CACHE_BYTES,
            alias_textures: true,
            submit_every: SUBMIT_EVERY,
        }
    }

    /// GPUs: small register tiles in big workgroups, storage-buffer reads, fused attention.
    pub fn gpu() -> Self {
        Tuning {
            mm_tile: (4, 8),
            mm_workgroup: (16, 16),
            mm_tiled: true,
            textures: false,
            attn_scores: false,
            attn_score_bytes: 128 << 20,
            attn_tiles: AttentionTiles {
                wg: 64,
                tq: 2,
                bk: 8,
                tk: 2,
                bq: 8,
            },
            attn_flash: true,
            ln_workgroup: true,
            bias_two_pass: true,
            copy_cache_bytes: 0,
            alias_textures: false,
            submit_every: SUBMIT_EVERY,
        }
    }
}

pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pub features: wgpu::Features,
    pub tuning: Tuning,
    /// A 16-byte storage buffer bound where a kernel's optional input is absent.
    pub dummy: wgpu::Buffer,
    /// Compiled pipelines by (family, entry point, defines).
    pipelines: Mutex<HashMap<PipelineKey, Arc<pipelines::Slot>>>,
    /// The background compiles of the last run's pipelines (`Gpu::warm_start`).
    warm: pipelines::WarmStart,
    /// Pipelines compiled in this process and the host seconds that took.
    compiles: Mutex<(u64, f64)>,
    /// The driver's pipeline cache, kept on disk across runs (`cache::PipelineDiskCache`).
    pipeline_cache: Option<cache::PipelineDiskCache>,
    pool: Mutex<pool::Pool>,
    rec: Mutex<recorder::Recorder>,
    /// Bind groups by what they bind (taken after `rec` when both are held).
    bind_groups: Mutex<bindings::BindGroupCache>,
    /// Aliases of pool buffers as textures, where the adapter allows (`alias::Aliaser`).
    aliaser: Option<alias::Aliaser>,
    /// Operand texture copies still current (see `pool::CopyCache`; taken alone).
    copies: Mutex<pool::CopyCache>,
    /// Mappable readback buffers by size (see `Gpu::read`).
    staging: Mutex<HashMap<u64, wgpu::Buffer>>,
    /// On GL, held around every wgpu call that takes the GL context (see `ApiLock`).
    api: ApiLock,
}

/// wgpu's GL backend shares one context between threads and panics when a thread waits more
/// than 1 s for it ("Could not lock adapter context"), which a shader compile or a wait on
/// the GPU easily exceeds. On GL, ntr takes this lock (always after the recorder's, never
/// before) around every call that uses the context, so threads queue here instead; on other
/// backends it is absent and costs nothing.
#[derive(Clone, Default)]
pub(crate) struct ApiLock(Option<Arc<Mutex<()>>>);

impl ApiLock {
    fn for_backend(backend: wgpu::Backend) -> Self {
        ApiLock((backend == wgpu::Backend::Gl).then(|| Arc::new(Mutex::new(()))))
    }

    pub(crate) fn hold(&self) -> Option<std::sync::MutexGuard<'_, ()>> {
        self.0
            .as_ref()
            .map(|m| m.lock().unwrap_or_else(|e| e.into_inner()))
    }
}

pub(crate) type PipelineKey = (&'static str, &'static str, String);

static GPU: OnceLock<Gpu> = OnceLock::new();

/// Create the process-wide device with `opts`. Errors if it already exists with other options
/// is not checked: the first call wins, later calls return the existing device.
pub fn init(opts: &DeviceOptions) -> Result<&'static Gpu> {
    if let Some(g) = GPU.get() {
        return Ok(g);
    }
    let gpu = Gpu::new(opts)?;
    if !opts.quiet {
        eprintln!("ntr: adapter {}", gpu.describe());
    }
    let _ = GPU.set(gpu);
    Ok(GPU.get().expect("set above"))
}

/// Stop the process-wide device's warm start, if there is a device (`Gpu::stop_warm_start`):
/// call it before the process exits.
pub fn stop_warm_start() {
    if let Some(g) = GPU.get() {
        g.stop_warm_start();
    }
}

/// The process-wide device, created from the environment on first use. Without a usable
/// adapter it panics with the error (it never exits the process); call `try_gpu` or `init`
/// first to handle that case as an error.
pub fn gpu() -> &'static Gpu {
    match GPU.get() {
        Some(g) => g,
        None => match init(&DeviceOptions::from_env()) {
            Ok(g) => g,
            Err(e) => panic!("ntr: {e}"),
        },
    }
}

/// Like `gpu()` but returns the error instead of exiting (for the CLI and tests).
pub fn try_gpu() -> Result<&'static Gpu> {
    match GPU.get() {
        Some(g) => Ok(g),
        None => init(&DeviceOptions::from_env()),
    }
}

impl Gpu {
    fn new(opts: &DeviceOptions) -> Result<Gpu> {
        let adapter = choose_adapter(opts)?;
        let info = adapter.get_info();
        // Everything the adapter offers (big storage bindings matter for 4 x 3957-token
        // batches), or the WebGPU defaults under NTR_LIMITS=webgpu.
        let webgpu = match std::env::var("NTR_LIMITS").ok().as_deref().map(str::trim) {
            None | Some("") | Some("adapter") => false,
            Some("webgpu") => true,
            Some(v) => {
                return Err(Error::Config(format!(
                    "NTR_LIMITS={v:?}: expected adapter or webgpu (the limits the device requests)"
                )))
            }
        };
        let limits = if webgpu {
            wgpu::Limits::default()
        } else {
            adapter.limits()
        };
        if limits.max_storage_buffers_per_shader_stage < 8 {
            return Err(Error::Limits(format!(
                "{} offers {} storage buffers per shader stage; ntr kernels need 8",
                info.name, limits.max_storage_buffers_per_shader_stage
            )));
        }
        let features =
            adapter.features() & (wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::PIPELINE_CACHE);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("ntr"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| {
            let what = if webgpu {
                " with the WebGPU default limits (NTR_LIMITS=webgpu)"
            } else {
                ""
            };
            Error::Gpu(format!("request_device on {}{what}: {e}", info.name))
        })?;
        let api = ApiLock::for_backend(info.backend);
        let mut tuning = Tuning::for_adapter(&info)?;
        // operand textures are bound as read-only storage textures (an image load, which
        // llvmpipe inlines, where a sampled texel fetch is a call with per-lane mip handling)
        let rgba32 = adapter.get_texture_format_features(wgpu::TextureFormat::Rgba32Float);
        if tuning.textures
            && !(rgba32
                .allowed_usages
                .contains(wgpu::TextureUsages::STORAGE_BINDING)
                && rgba32
                    .flags
                    .contains(wgpu::TextureFormatFeatureFlags::STORAGE_READ_ONLY))
        {
            tuning.textures = false;
        }
        let rec = recorder::Recorder::new(&device, &limits, api.clone(), tuning.submit_every);
        let pipeline_cache = features
            .contains(wgpu::Features::PIPELINE_CACHE)
            .then(|| cache::PipelineDiskCache::open(&device, &info))
            .flatten();
        let dummy = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("ntr.dummy"),
            size: 16,
            usage: pool::STORAGE_USAGE,
            mapped_at_creation: false,
        });
        let copies = Mutex::new(pool::CopyCache::new(tuning.copy_cache_bytes));
        // lavapipe only: it runs each dispatch to its end before the next, so reads through
        // an alias need no barrier after the buffer's writes (a driver that overlaps
        // dispatches, as SwiftShader may, would)
        let lavapipe = info.driver.contains("llvmpipe") || info.name.contains("llvmpipe");
        let aliaser = (tuning.textures && tuning.alias_textures && lavapipe)
            .then(|| alias::Aliaser::probe(&device, &limits))
            .flatten();
        tuning.alias_textures = aliaser.is_some();
        Ok(Gpu {
            aliaser,
            dummy,
            tuning,
            device,
            queue,
            info,
            limits,
            features,
            pipelines: Mutex::new(HashMap::new()),
            warm: Default::default(),
            compiles: Mutex::new((0, 0.0)),
            pipeline_cache,
            pool: Mutex::new(pool::Pool::default()),
            rec: Mutex::new(rec),
            bind_groups: Mutex::new(Default::default()),
            copies,
            staging: Mutex::new(HashMap::new()),
            api,
        })
    }

    /// "name (backend, device type)", as printed once at start-up.
    pub fn describe(&self) -> String {
        format!(
            "{} ({:?}, {:?})",
            self.info.name, self.info.backend, self.info.device_type
        )
    }

    /// (pipelines compiled in this process, host seconds spent compiling them).
    pub fn compile_stats(&self) -> (u64, f64) {
        *self.compiles.lock().unwrap()
    }

    /// Where the driver's pipeline cache is kept across runs and its size when it was read,
    /// None when it is off (`NTR_PIPELINE_CACHE=0`, or the adapter has no pipeline cache).
    pub fn pipeline_cache_file(&self) -> Option<(std::path::PathBuf, usize)> {
        self.pipeline_cache
            .as_ref()
            .map(|c| (c.path.clone(), c.loaded_bytes))
    }

    /// Write the pipeline cache to disk if pipelines were compiled since the last write
    /// (atomically: a temporary file renamed over the old one). Readbacks call it, so a
    /// training run saves after its first step's compiles; errors are reported once, not
    /// raised (a missing cache only costs compile time).
    pub fn save_pipeline_cache(&self) {
        if let Some(c) = &self.pipeline_cache {
            c.save_if_dirty();
        }
        self.save_used_pipelines();
    }

    pub fn has_timestamps(&self) -> bool {
        self.features.contains(wgpu::Features::TIMESTAMP_QUERY)
    }

    /// Byte alignment of a tensor view's start (`Tensor::view`): the adapter's storage-binding
    /// offset alignment, and at least one texel (16 bytes) so views copy into textures.
    pub fn view_align(&self) -> u64 {
        (self.limits.min_storage_buffer_offset_alignment as u64).max(16)
    }

    /// Check that one buffer of `bytes` fits the adapter's binding limit.
    pub fn check_fits(&self, what: &str, bytes: u64) -> Result<()> {
        let max = self.limits.max_storage_buffer_binding_size;
        if bytes > max || bytes > self.limits.max_buffer_size {
            return Err(Error::Limits(format!(
                "{what} needs a {bytes}-byte buffer; {} allows {max} bytes per binding \
                 (use a smaller batch, image size or model)",
                self.info.name
            )));
        }
        Ok(())
    }
}
