//! Kernels, their compiled pipelines, and the command recorder.
use super::Gpu;
use std::sync::Arc;

/// How a kernel's storage binding is used (binding 0 is always the uniform parameters).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    Read,
    ReadWrite,
    /// A `texture_2d<f32>` read with `textureLoad` (rgba32float operands: on llvmpipe a
    /// texel fetch costs ~1/8 of a storage-buffer load).
    Texture,
    /// A read-only f32 tensor declared with `//@input` (device::unroll): a texture when the
    /// pipeline's define TEX is 1, else a read-only storage buffer.
    Input,
}

/// A byte range of a storage buffer: a whole buffer, or the part a tensor view covers
/// (`Tensor::view`; its offset is a multiple of `Gpu::view_align`).
#[derive(Clone, Copy, Debug)]
pub struct BufSlice<'a> {
    pub buffer: &'a wgpu::Buffer,
    pub offset: u64,
    pub size: u64,
}

impl<'a> BufSlice<'a> {
    pub fn whole(buffer: &'a wgpu::Buffer) -> Self {
        BufSlice {
            buffer,
            offset: 0,
            size: buffer.size(),
        }
    }
}

impl<'a> From<&'a wgpu::Buffer> for BufSlice<'a> {
    fn from(buffer: &'a wgpu::Buffer) -> Self {
        BufSlice::whole(buffer)
    }
}

/// What a binding holds at dispatch time.
#[derive(Clone, Copy)]
pub enum Resource<'a> {
    Buffer(BufSlice<'a>),
    Texture(&'a wgpu::TextureView),
}

/// One WGSL entry point with its bindings: `@binding(0)` uniform params, then one storage
/// buffer per `bindings` entry at `@binding(1..)`, all in `@group(0)`.
pub struct Kernel {
    /// The op family (the WGSL file name), for errors and profiles.
    pub family: &'static str,
    pub source: &'static str,
    pub entry: &'static str,
    pub bindings: &'static [Access],
}

/// Declare a kernel of a WGSL file under `shaders/`:
/// `kernel!(GELU_FWD, "elementwise", "gelu_forward", [Read, ReadWrite])`.
#[macro_export]
macro_rules! kernel {
    ($name:ident, $family:literal, $entry:literal, [$($acc:ident),*]) => {
        pub static $name: $crate::device::Kernel = $crate::device::Kernel {
            family: $family,
            source: include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders/", $family, ".wgsl")),
            entry: $entry,
            bindings: &[$($crate::device::Access::$acc),*],
        };
    };
}

/// Dispatch parameters: up to 32 four-byte words, read in WGSL as a struct of u32/f32.
#[derive(Clone, Default)]
pub struct Params {
    words: Vec<u32>,
}

pub const PARAM_BYTES: u64 = 128;

impl Params {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn u(mut self, v: usize) -> Self {
        self.words
            .push(u32::try_from(v).expect("kernel parameter exceeds u32"));
        self
    }
    pub fn f(mut self, v: f32) -> Self {
        self.words.push(v.to_bits());
        self
    }
}

pub(crate) struct Pipeline {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

pub(crate) struct Recorder {
    /// The compute pass that consecutive dispatches share; ended (dropped) before any other
    /// command, a submit, or a profiled dispatch. Declared before the encoder it records
    /// into, so it is dropped first.
    pass: Option<wgpu::ComputePass<'static>>,
    encoder: Option<wgpu::CommandEncoder>,
    /// Parameter blocks of the dispatches recorded since the last submit.
    params: Vec<u8>,
    arena: wgpu::Buffer,
    stride: u64,
    capacity: u64,
    pending: usize,
    /// Submit once this many commands are pending (0: never early; `Tuning::submit_every`).
    submit_every: usize,
    pub(crate) dispatches: u64,
    pub(crate) submits: u64,
    passes: u64,
    /// Host time inside `dispatch_resources`, submits it triggers aside.
    record_s: f64,
    /// Host time spent finishing and submitting encoders, and blocked on the GPU.
    clock: HostClock,
    /// Per-kernel GPU times when `NTR_PROFILE=1` and the adapter has timestamps.
    profile: Option<Profile>,
    /// GPU busy time per submit (`Gpu::start_spans`).
    spans: Option<Spans>,
    /// The part of the work being recorded (`Gpu::phase`), for profiles.
    phase: &'static str,
    api: super::ApiLock,
}

const ARENA_BYTES: u64 = 4 << 20;

/// Where the host's time goes outside recording (`Gpu::host_clock`), in seconds.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct HostClock {
    /// Finishing command encoders and `queue.submit` (wgpu validation, barriers, the
    /// driver's command building).
    pub submit_s: f64,
    /// Blocked until the GPU finished (readbacks, `sync`).
    pub wait_s: f64,
    pub submits: u64,
}

impl HostClock {
    /// `self - earlier`: the time of the work in between.
    pub fn since(&self, earlier: &HostClock) -> HostClock {
        HostClock {
            submit_s: self.submit_s - earlier.submit_s,
            wait_s: self.wait_s - earlier.wait_s,
            submits: self.submits - earlier.submits,
        }
    }
}

/// Timestamps around every dispatch, summed per kernel (`NTR_PROFILE=1`): a pass per dispatch
/// gets begin/end writes; each submit resolves them and waits, so profiling costs time.
struct Profile {
    set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    readback: wgpu::Buffer,
    /// Kernel, phase and work of each pass recorded since the last submit.
    labels: Vec<(String, &'static str, Work)>,
    totals: std::collections::BTreeMap<String, (u64, f64)>,
    /// Per (kernel, shape): dispatches, ms, FLOPs, bytes.
    shapes: std::collections::BTreeMap<(String, String), (u64, f64, f64, f64)>,
    /// GPU ms per phase (`Gpu::phase`).
    phases: std::collections::BTreeMap<&'static str, f64>,
    /// Sum over submits of first pass begin to last pass end: the GPU's busy time, gaps
    /// between kernels (copies, barriers, the driver's per-dispatch work) included.
    span_ms: f64,
    period_ns: f64,
}

const PROFILE_PASSES: u32 = 2048;

/// What one dispatch computes, for profiles (`Gpu::note_work`): its shape in words, its
/// floating-point operations (0 when it is memory-bound) and the bytes it reads and writes.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Work {
    pub shape: String,
    pub flops: f64,
    pub bytes: f64,
}

/// One row of a profile by shape or by family.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct WorkRow {
    /// The kernel ("family.entry variant") or the family.
    pub kernel: String,
    /// The shape (empty for a family row).
    pub shape: String,
    pub dispatches: u64,
    pub ms: f64,
    pub flops: f64,
    pub bytes: f64,
}

impl WorkRow {
    /// GFLOP/s when the row counted FLOPs, else GB/s, with its unit.
    pub fn rate(&self) -> (f64, &'static str) {
        if self.ms <= 0.0 {
            (0.0, "")
        } else if self.flops > 0.0 {
            (self.flops / self.ms / 1e6, "GFLOP/s")
        } else {
            (self.bytes / self.ms / 1e6, "GB/s")
        }
    }

    /// A JSON object for bench logs.
    pub fn json(&self) -> serde_json::Value {
        let (rate, unit) = self.rate();
        serde_json::json!({
            "kernel": self.kernel, "shape": self.shape, "count": self.dispatches,
            "ms": (self.ms * 1000.0).round() / 1000.0, "rate": (rate * 100.0).round() / 100.0, "unit": unit,
        })
    }
}

/// What `Gpu::take_profile` returns.
pub struct KernelProfile {
    /// (kernel, dispatches, total ms), by descending time.
    pub rows: Vec<(String, u64, f64)>,
    /// The same time per (kernel, shape) with FLOPs and bytes, by descending time.
    pub shapes: Vec<WorkRow>,
    /// Per op family (the WGSL file), by descending time.
    pub families: Vec<WorkRow>,
    /// (phase, total ms) of the kernels recorded under each `Gpu::phase`, in name order.
    pub phases: Vec<(&'static str, f64)>,
    /// Sum over submits of first kernel start to last kernel end: the rows' sum plus the
    /// GPU-side gaps between kernels (texture copies, clears, barriers, per-dispatch setup).
    pub span_ms: f64,
}

impl KernelProfile {
    /// The kernels' summed GPU time.
    pub fn kernels_ms(&self) -> f64 {
        self.rows.iter().map(|r| r.2).sum()
    }

    /// Print the op families, then the `top` kernels by shape (dispatches, ms, GFLOP/s or
    /// GB/s, share of the kernels' time), indented, for benches and `ntr train`.
    pub fn print_summary(&self, top: usize) {
        let total = self.kernels_ms();
        let n: u64 = self.rows.iter().map(|r| r.1).sum();
        println!("    {n} dispatches, {total:.1} ms of kernels; by op family:");
        let line = |r: &WorkRow, name: &str| {
            let (rate, unit) = r.rate();
            println!(
                "    {name:<78} {:>5} x {:>8.3} ms {:>9.2} ms {:>5.1}% {rate:>7.2} {unit}",
                r.dispatches,
                r.ms / r.dispatches.max(1) as f64,
                r.ms,
                100.0 * r.ms / total
            );
        };
        for r in &self.families {
            line(r, &r.kernel);
        }
        println!("    top {top} kernels by shape:");
        for r in self.shapes.iter().take(top) {
            line(r, &format!("{} {}", r.kernel, r.shape));
        }
    }

    /// Print the rows (kernel, dispatches x ms each, total, share), indented, for benches.
    pub fn print_rows(&self) {
        let total = self.kernels_ms();
        for (kernel, n, ms) in &self.rows {
            println!(
                "    {kernel:<60} {n:>5} x {:>9.3} ms {ms:>9.3} ms {:>5.1}%",
                ms / *n as f64,
                100.0 * ms / total
            );
        }
    }
}

impl Profile {
    fn new(device: &wgpu::Device, queue: &wgpu::Queue) -> Self {
        let bytes = PROFILE_PASSES as u64 * 16;
        let buf = |label, usage| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: bytes,
                usage,
                mapped_at_creation: false,
            })
        };
        Profile {
            set: device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("ntr.profile"),
                ty: wgpu::QueryType::Timestamp,
                count: PROFILE_PASSES * 2,
            }),
            resolve: buf(
                "ntr.profile.resolve",
                wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            ),
            readback: buf(
                "ntr.profile.readback",
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            ),
            labels: Vec::new(),
            totals: Default::default(),
            shapes: Default::default(),
            phases: Default::default(),
            span_ms: 0.0,
            period_ns: queue.get_timestamp_period() as f64,
        }
    }

    /// Read the timestamps of the submit just made and add them to the totals.
    fn collect(&mut self, device: &wgpu::Device) {
        let n = self.labels.len() as u64 * 16;
        let slice = self.readback.slice(..n);
        slice.map_async(wgpu::MapMode::Read, |_| {});
        let _ = device.poll(wgpu::PollType::wait_indefinitely());
        {
            let data = slice.get_mapped_range().expect("profile readback");
            let ticks: &[u64] = bytemuck::cast_slice(&data);
            if let (Some(first), Some(last)) = (ticks.first(), ticks.last()) {
                self.span_ms += last.saturating_sub(*first) as f64 * self.period_ns / 1e6;
            }
            for ((label, phase, work), t) in self.labels.drain(..).zip(ticks.chunks(2)) {
                let ms = t[1].saturating_sub(t[0]) as f64 * self.period_ns / 1e6;
                let e = self.shapes.entry((label.clone(), work.shape)).or_default();
                e.0 += 1;
                e.1 += ms;
                e.2 += work.flops;
                e.3 += work.bytes;
                let e = self.totals.entry(label).or_default();
                e.0 += 1;
                e.1 += ms;
                *self.phases.entry(phase).or_default() += ms;
            }
        }
        self.readback.unmap();
    }
}

/// A timestamp at the start and the end of every submit (two empty passes, no wait), so a
/// measured piece of work yields the GPU's busy time in the same run: the wall time minus it
/// is what the host added. Up to `SPAN_SUBMITS` submits are measured.
struct Spans {
    set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    /// Submits measured so far (slot i's two timestamps resolve at byte 256 i).
    n: u32,
    /// The open encoder's first timestamp was written.
    open: bool,
    period_ns: f64,
}

const SPAN_SUBMITS: u32 = 1024;
/// wgpu's QUERY_RESOLVE_BUFFER_ALIGNMENT.
const SPAN_STRIDE: u64 = 256;

impl Spans {
    fn timestamp_pass(&self, enc: &mut wgpu::CommandEncoder, index: u32, begin: bool) {
        let _ = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("ntr.span"),
            timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                query_set: &self.set,
                beginning_of_pass_write_index: begin.then_some(index),
                end_of_pass_write_index: (!begin).then_some(index),
            }),
        });
    }
}

/// The open encoder, created (with the span's first timestamp when measuring) if none is.
fn open_encoder<'a>(
    encoder: &'a mut Option<wgpu::CommandEncoder>,
    spans: &mut Option<Spans>,
    device: &wgpu::Device,
) -> &'a mut wgpu::CommandEncoder {
    let enc = encoder.get_or_insert_with(|| {
        device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("ntr") })
    });
    if let Some(sp) = spans.as_mut().filter(|sp| !sp.open && sp.n < SPAN_SUBMITS) {
        sp.timestamp_pass(enc, 2 * sp.n, true);
        sp.open = true;
    }
    enc
}

impl Recorder {
    pub(crate) fn new(
        device: &wgpu::Device,
        limits: &wgpu::Limits,
        api: super::ApiLock,
        submit_every: usize,
    ) -> Self {
        let stride = PARAM_BYTES.max(limits.min_uniform_buffer_offset_alignment as u64);
        let arena = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("ntr.params"),
            size: ARENA_BYTES,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Recorder {
            pass: None,
            passes: 0,
            record_s: 0.0,
            profile: None,
            spans: None,
            phase: "other",
            encoder: None,
            params: Vec::new(),
            arena,
            stride,
            capacity: ARENA_BYTES / stride,
            pending: 0,
            submit_every,
            dispatches: 0,
            submits: 0,
            clock: HostClock::default(),
            api,
        }
    }

    /// The open encoder for a command other than a dispatch: the shared pass ends first.
    fn encoder(&mut self, device: &wgpu::Device) -> &mut wgpu::CommandEncoder {
        self.pass = None;
        open_encoder(&mut self.encoder, &mut self.spans, device)
    }

    fn submit(&mut self, device: &wgpu::Device, queue: &wgpu::Queue) {
        let api = self.api.clone();
        let _api = api.hold();
        self.pass = None;
        if let Some(mut enc) = self.encoder.take() {
            let t = std::time::Instant::now();
            if !self.params.is_empty() {
                queue.write_buffer(&self.arena, 0, &self.params);
                self.params.clear();
            }
            let profiled = match &self.profile {
                Some(p) if !p.labels.is_empty() => {
                    let n = p.labels.len() as u32 * 2;
                    enc.resolve_query_set(&p.set, 0..n, &p.resolve, 0);
                    enc.copy_buffer_to_buffer(&p.resolve, 0, &p.readback, 0, n as u64 * 8);
                    true
                }
                _ => false,
            };
            if let Some(sp) = self.spans.as_mut().filter(|sp| sp.open) {
                let i = 2 * sp.n;
                sp.timestamp_pass(&mut enc, i + 1, false);
                enc.resolve_query_set(&sp.set, i..i + 2, &sp.resolve, sp.n as u64 * SPAN_STRIDE);
                sp.n += 1;
                sp.open = false;
            }
            queue.submit(Some(enc.finish()));
            self.submits += 1;
            self.pending = 0;
            self.clock.submit_s += t.elapsed().as_secs_f64();
            self.clock.submits += 1;
            if profiled {
                self.profile.as_mut().unwrap().collect(device);
            }
        }
    }
}

/// Counts of the recorder's work (`Gpu::dispatch_stats`): what a step costs the host per
/// dispatch besides its kernels.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DispatchStats {
    pub dispatches: u64,
    /// Compute passes holding dispatches (the spans' empty timestamp passes aside).
    pub passes: u64,
    /// Bind groups created, and dispatches that reused a cached one.
    pub bind_groups: u64,
    pub bind_group_hits: u64,
    /// Bind groups in the cache now (a level, not a count: `since` keeps the later one).
    pub cached_bind_groups: u64,
    /// Pipelines compiled.
    pub pipelines: u64,
    pub submits: u64,
    /// Host seconds inside `Gpu::dispatch` (pipeline lookup or compile, parameters, bind
    /// group, pass recording), the submits it triggers aside.
    pub record_s: f64,
}

impl DispatchStats {
    /// `self - earlier`: the work in between.
    pub fn since(&self, earlier: &DispatchStats) -> DispatchStats {
        DispatchStats {
            dispatches: self.dispatches - earlier.dispatches,
            passes: self.passes - earlier.passes,
            bind_groups: self.bind_groups - earlier.bind_groups,
            bind_group_hits: self.bind_group_hits - earlier.bind_group_hits,
            cached_bind_groups: self.cached_bind_groups,
            pipelines: self.pipelines - earlier.pipelines,
            submits: self.submits - earlier.submits,
            record_s: self.record_s - earlier.record_s,
        }
    }
}

/// Restores the previous phase on drop (`Gpu::phase`).
pub struct PhaseGuard<'a> {
    gpu: &'a Gpu,
    previous: &'static str,
}

impl Drop for PhaseGuard<'_> {
    fn drop(&mut self) {
        self.gpu.rec.lock().unwrap().phase = self.previous;
    }
}

thread_local! {
    static THREAD_DISPATCHES: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
    /// The work of the calling thread's next dispatch (`Gpu::note_work`).
    static NOTE: std::cell::RefCell<Option<Work>> = const { std::cell::RefCell::new(None) };
}

/// Whether any profile is on (so that wrappers skip describing their work otherwise).
static PROFILING: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Split `n` workgroups over x and y so that neither exceeds the per-dimension limit.
/// Kernels recover the linear index as `wg.x + wg.y * num_workgroups.x`.
pub fn split_groups(n: u32) -> [u32; 3] {
    const MAX: u32 = 65535;
    if n <= MAX {
        [n.max(1), 1, 1]
    } else {
        let y = n.div_ceil(MAX);
        [n.div_ceil(y), y, 1]
    }
}

/// The WGSL that `k` compiles to with `defines`: one `const NAME: u32` per define, then the
/// shader file expanded by `unroll::expand`. The pipeline cache and the shader-variant test
/// (kernels_tests/shader_variants.rs) both take it from here.
pub fn shader_source(k: &Kernel, defines: &[(&str, u32)]) -> Result<String, String> {
    let body = super::unroll::expand(k.source, defines)
        .map_err(|e| format!("shaders/{}.wgsl: {e}", k.family))?;
    let header: String = defines
        .iter()
        .map(|(n, v)| format!("const {n}: u32 = {v}u;\n"))
        .collect();
    Ok(header + &body)
}

/// wgpu's per-access shader bounds checks: on unless `NTR_SHADER_CHECKS=0`.
fn checks_enabled() -> bool {
    std::env::var("NTR_SHADER_CHECKS").map_or(true, |v| v != "0")
}

impl Gpu {
    fn pipeline(&self, k: &'static Kernel, defines: &[(&str, u32)]) -> Arc<Pipeline> {
        let key_defs: String = defines.iter().map(|(n, v)| format!("{n}={v};")).collect();
        let key = (k.family, k.entry, key_defs);
        if let Some(p) = self.pipelines.lock().unwrap().get(&key) {
            return p.clone();
        }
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
                true => wgpu::BindingType::Texture {
                    sample_type: wgpu::TextureSampleType::Float { filterable: false },
                    view_dimension: wgpu::TextureViewDimension::D2,
                    multisampled: false,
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
        // the device's per-stage binding limits (NTR_LIMITS=webgpu: 8 storage buffers, 16
        // textures), named here rather than as a wgpu validation error; no kernel exceeds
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
                && textures <= l.max_sampled_textures_per_shader_stage,
            "{}.{}: binds {storage} storage buffers and {textures} textures; the device allows \
             {} and {} per shader stage",
            k.family,
            k.entry,
            l.max_storage_buffers_per_shader_stage,
            l.max_sampled_textures_per_shader_stage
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
                    "ntr: compiled {}.{} {} in {:.0} ms (shader module {:.0} ms)",
                    k.family,
                    k.entry,
                    key.2,
                    total * 1e3,
                    module_s * 1e3
                );
            }
        }
        let p = Arc::new(Pipeline { pipeline, layout });
        self.pipelines.lock().unwrap().insert(key, p.clone());
        p
    }

    /// Record one dispatch of `k` over `groups` workgroups. `buffers` match `k.bindings`.
    pub fn dispatch(
        &self,
        k: &'static Kernel,
        defines: &[(&str, u32)],
        params: &Params,
        buffers: &[BufSlice],
        groups: [u32; 3],
    ) {
        let res: Vec<Resource> = buffers.iter().map(|b| Resource::Buffer(*b)).collect();
        self.dispatch_resources(k, defines, params, &res, groups);
    }

    /// `dispatch` for kernels that also bind textures.
    pub fn dispatch_resources(
        &self,
        k: &'static Kernel,
        defines: &[(&str, u32)],
        params: &Params,
        buffers: &[Resource],
        groups: [u32; 3],
    ) {
        assert_eq!(
            buffers.len(),
            k.bindings.len(),
            "{}.{}: {} buffers for {} bindings",
            k.family,
            k.entry,
            buffers.len(),
            k.bindings.len()
        );
        assert!(params.words.len() as u64 * 4 <= PARAM_BYTES);
        if groups.contains(&0) {
            return;
        }
        let started = std::time::Instant::now();
        let p = self.pipeline(k, defines);
        let mut rec = self.rec.lock().unwrap();
        let profile_full = rec
            .profile
            .as_ref()
            .is_some_and(|p| p.labels.len() as u32 >= PROFILE_PASSES);
        if rec.pending as u64 >= rec.capacity || profile_full {
            rec.submit(&self.device, &self.queue);
        }
        let offset = rec.params.len() as u32;
        let mut block = vec![0u8; rec.stride as usize];
        for (i, w) in params.words.iter().enumerate() {
            block[i * 4..i * 4 + 4].copy_from_slice(&w.to_le_bytes());
        }
        rec.params.extend_from_slice(&block);
        let bg = self
            .bind_groups
            .lock()
            .unwrap()
            .get(&self.device, &p.layout, &rec.arena, buffers);
        let phase = rec.phase;
        let timestamps = rec.profile.as_mut().map(|prof| {
            let i = prof.labels.len() as u32 * 2;
            // variants apart (layouts, textures), tile sizes aside
            let variant: String = defines
                .iter()
                .filter(|(n, _)| !matches!(*n, "TM" | "TN" | "WGX" | "WGY" | "WG"))
                .map(|(n, v)| format!(" {n}={v}"))
                .collect();
            let work = NOTE.with(|n| n.borrow_mut().take()).unwrap_or_default();
            prof.labels
                .push((format!("{}.{}{variant}", k.family, k.entry), phase, work));
            i
        });
        let Recorder {
            encoder,
            profile,
            spans,
            pass,
            passes,
            ..
        } = &mut *rec;
        match (profile.as_ref(), timestamps) {
            // timestamps around one dispatch take a pass of its own (writes inside a pass
            // would need TIMESTAMP_QUERY_INSIDE_PASSES), so only profiles split every pass
            (Some(prof), Some(i)) => {
                *pass = None;
                let enc = open_encoder(encoder, spans, &self.device);
                let mut own = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some(k.entry),
                    timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                        query_set: &prof.set,
                        beginning_of_pass_write_index: Some(i),
                        end_of_pass_write_index: Some(i + 1),
                    }),
                });
                own.set_pipeline(&p.pipeline);
                own.set_bind_group(0, &bg, &[offset]);
                own.dispatch_workgroups(groups[0], groups[1], groups[2]);
                *passes += 1;
            }
            _ => {
                if pass.is_none() {
                    *passes += 1;
                    let enc = open_encoder(encoder, spans, &self.device);
                    let desc = wgpu::ComputePassDescriptor {
                        label: Some("ntr"),
                        timestamp_writes: None,
                    };
                    *pass = Some(enc.begin_compute_pass(&desc).forget_lifetime());
                }
                let shared = pass.as_mut().expect("opened above");
                shared.set_pipeline(&p.pipeline);
                shared.set_bind_group(0, &bg, &[offset]);
                shared.dispatch_workgroups(groups[0], groups[1], groups[2]);
            }
        }
        rec.pending += 1;
        rec.dispatches += 1;
        rec.record_s += started.elapsed().as_secs_f64();
        THREAD_DISPATCHES.with(|c| c.set(c.get() + 1));
        // the GPU starts on what is recorded while the host records the rest
        if rec.submit_every > 0 && rec.pending >= rec.submit_every {
            rec.submit(&self.device, &self.queue);
        }
    }

    /// Record an arbitrary command (buffer copy, clear, timestamp pass) in order with dispatches.
    pub fn record(&self, f: impl FnOnce(&mut wgpu::CommandEncoder)) {
        let mut rec = self.rec.lock().unwrap();
        f(rec.encoder(&self.device));
        rec.pending += 1;
    }

    /// Submit everything recorded so far.
    pub fn flush(&self) {
        self.rec.lock().unwrap().submit(&self.device, &self.queue);
    }

    /// Submit and wait until the GPU is idle.
    pub fn sync(&self) {
        self.flush();
        let t = std::time::Instant::now();
        {
            let _api = self.api.hold();
            let _ = self.device.poll(wgpu::PollType::wait_indefinitely());
        }
        self.rec.lock().unwrap().clock.wait_s += t.elapsed().as_secs_f64();
    }

    /// Name the part of the work recorded from now until the guard drops (then the previous
    /// name is back): profiles (`start_profile`) sum GPU time per phase.
    pub fn phase(&self, name: &'static str) -> PhaseGuard<'_> {
        let previous = std::mem::replace(&mut self.rec.lock().unwrap().phase, name);
        PhaseGuard {
            gpu: self,
            previous,
        }
    }

    /// Host time in submits and in waits on the GPU since start (take two and `since`).
    pub fn host_clock(&self) -> HostClock {
        self.rec.lock().unwrap().clock
    }

    /// Write bytes into a buffer, ordered after everything recorded so far.
    pub fn write(&self, buffer: &wgpu::Buffer, offset: u64, data: &[u8]) {
        let mut rec = self.rec.lock().unwrap();
        // queue.write_buffer runs before the next submit's commands, so pending commands
        // that still read the old contents must go first.
        if rec.encoder.is_some() {
            rec.submit(&self.device, &self.queue);
        }
        let _api = self.api.hold();
        self.queue.write_buffer(buffer, offset, data);
    }

    /// Read the first `bytes` bytes of a buffer range back to the host (submits and waits).
    pub fn read(&self, src: BufSlice, bytes: u64) -> Vec<u8> {
        let size = bytes.div_ceil(4) * 4;
        // Readback buffers are kept per power-of-two size: a step's logged scalars reuse one.
        let cap = size.max(256).next_power_of_two();
        let reused = self.staging.lock().unwrap().remove(&cap);
        let staging = reused.unwrap_or_else(|| {
            let _api = self.api.hold();
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("ntr.readback"),
                size: cap,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        });
        {
            let mut rec = self.rec.lock().unwrap();
            rec.encoder(&self.device)
                .copy_buffer_to_buffer(src.buffer, src.offset, &staging, 0, size);
            rec.submit(&self.device, &self.queue);
        }
        let api = self.api.hold();
        let slice = staging.slice(..size.max(4));
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        let t = std::time::Instant::now();
        let _ = self.device.poll(wgpu::PollType::wait_indefinitely());
        let waited = t.elapsed().as_secs_f64();
        rx.recv()
            .expect("map callback")
            .expect("mapping a readback buffer");
        let out = slice.get_mapped_range().expect("mapped")[..bytes as usize].to_vec();
        staging.unmap();
        drop(api);
        self.rec.lock().unwrap().clock.wait_s += waited;
        self.staging.lock().unwrap().insert(cap, staging);
        // pipelines compiled since the last readback go to the disk cache
        self.save_pipeline_cache();
        out
    }

    /// Describe the calling thread's next dispatch for the profile (`start_profile`): `f`
    /// runs only while a profile is on, so describing costs nothing otherwise. A second
    /// note before that dispatch replaces the first; `keep_note` leaves one in place.
    pub fn note_work(&self, f: impl FnOnce() -> Work) {
        if PROFILING.load(std::sync::atomic::Ordering::Relaxed) {
            let w = f();
            NOTE.with(|n| *n.borrow_mut() = Some(w));
        }
    }

    /// Like `note_work`, but only when no note is pending (a generic default a caller's
    /// more precise note overrides).
    pub fn note_default(&self, f: impl FnOnce() -> Work) {
        if PROFILING.load(std::sync::atomic::Ordering::Relaxed) {
            NOTE.with(|n| {
                let mut n = n.borrow_mut();
                if n.is_none() {
                    *n = Some(f());
                }
            });
        }
    }

    /// Start summing GPU time per kernel (needs timestamp queries; false without them).
    pub fn start_profile(&self) -> bool {
        if !self.has_timestamps() {
            return false;
        }
        self.sync();
        let profile = {
            let _api = self.api.hold();
            Profile::new(&self.device, &self.queue)
        };
        self.rec.lock().unwrap().profile = Some(profile);
        PROFILING.store(true, std::sync::atomic::Ordering::Relaxed);
        true
    }

    /// Start measuring the GPU's busy time per submit (needs timestamp queries; false
    /// without them or while `start_profile` is on). Costs two empty passes per submit.
    pub fn start_spans(&self) -> bool {
        if !self.has_timestamps() || self.rec.lock().unwrap().profile.is_some() {
            return false;
        }
        self.sync();
        let _api = self.api.hold();
        let spans = Spans {
            set: self.device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("ntr.spans"),
                ty: wgpu::QueryType::Timestamp,
                count: 2 * SPAN_SUBMITS,
            }),
            resolve: self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("ntr.spans.resolve"),
                size: SPAN_SUBMITS as u64 * SPAN_STRIDE,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            }),
            n: 0,
            open: false,
            period_ns: self.queue.get_timestamp_period() as f64,
        };
        self.rec.lock().unwrap().spans = Some(spans);
        true
    }

    /// Stop measuring: the GPU's busy time in ms (the sum over submits of first to last
    /// timestamp) and the number of submits, None when `start_spans` was not on.
    pub fn take_spans(&self) -> Option<(f64, u32)> {
        self.flush();
        let sp = self.rec.lock().unwrap().spans.take()?;
        if sp.n == 0 {
            return Some((0.0, 0));
        }
        let bytes = sp.n as u64 * SPAN_STRIDE;
        let raw = self.read(
            BufSlice {
                buffer: &sp.resolve,
                offset: 0,
                size: bytes,
            },
            bytes,
        );
        let tick = |i: usize| u64::from_le_bytes(raw[8 * i..8 * i + 8].try_into().unwrap());
        let per_slot = (SPAN_STRIDE / 8) as usize;
        let busy: f64 = (0..sp.n as usize)
            .map(|i| {
                let (a, b) = (tick(i * per_slot), tick(i * per_slot + 1));
                b.saturating_sub(a) as f64 * sp.period_ns / 1e6
            })
            .sum();
        Some((busy, sp.n))
    }

    /// Stop profiling: per-kernel times by descending time, and the GPU's busy span.
    pub fn take_profile(&self) -> KernelProfile {
        self.sync();
        let prof = self.rec.lock().unwrap().profile.take();
        PROFILING.store(false, std::sync::atomic::Ordering::Relaxed);
        NOTE.with(|n| n.borrow_mut().take());
        let span_ms = prof.as_ref().map_or(0.0, |p| p.span_ms);
        let mut shapes: Vec<WorkRow> = prof
            .as_ref()
            .map(|p| {
                p.shapes
                    .iter()
                    .map(|((k, s), &(n, ms, flops, bytes))| WorkRow {
                        kernel: k.clone(),
                        shape: s.clone(),
                        dispatches: n,
                        ms,
                        flops,
                        bytes,
                    })
                    .collect()
            })
            .unwrap_or_default();
        shapes.sort_by(|a, b| b.ms.total_cmp(&a.ms));
        let mut fams: std::collections::BTreeMap<String, WorkRow> = Default::default();
        for r in &shapes {
            let fam = r.kernel.split('.').next().unwrap_or("").to_string();
            let e = fams.entry(fam.clone()).or_insert_with(|| WorkRow {
                kernel: fam,
                ..Default::default()
            });
            e.dispatches += r.dispatches;
            e.ms += r.ms;
            e.bytes += r.bytes;
            e.flops += r.flops;
        }
        let mut families: Vec<WorkRow> = fams.into_values().collect();
        // a family with any FLOP-counting kernel reports GFLOP/s over all its time (matmul's
        // bias gradient included), so it is a lower bound
        families.sort_by(|a, b| b.ms.total_cmp(&a.ms));
        let phases = prof
            .as_ref()
            .map(|p| p.phases.iter().map(|(k, v)| (*k, *v)).collect())
            .unwrap_or_default();
        let mut rows: Vec<_> = prof
            .map(|p| {
                p.totals
                    .into_iter()
                    .map(|(k, (n, ms))| (k, n, ms))
                    .collect()
            })
            .unwrap_or_default();
        rows.sort_by(|a, b| b.2.total_cmp(&a.2));
        KernelProfile {
            rows,
            shapes,
            families,
            phases,
            span_ms,
        }
    }

    /// Dispatches recorded by the calling thread since it started: unlike `counters`, other
    /// threads' work (parallel tests) does not show up, so a test can count an op's kernels.
    pub fn thread_dispatches(&self) -> u64 {
        THREAD_DISPATCHES.with(|c| c.get())
    }

    /// (dispatches, submits) since start: a training step should add few submits.
    pub fn counters(&self) -> (u64, u64) {
        let r = self.rec.lock().unwrap();
        (r.dispatches, r.submits)
    }

    /// What recording cost since start, process-wide (take two and `since`).
    pub fn dispatch_stats(&self) -> DispatchStats {
        let (dispatches, submits, passes, record_s) = {
            let r = self.rec.lock().unwrap();
            (r.dispatches, r.submits, r.passes, r.record_s)
        };
        let (bind_groups, bind_group_hits, cached_bind_groups) = {
            let c = self.bind_groups.lock().unwrap();
            (c.created, c.hits, c.len() as u64)
        };
        DispatchStats {
            dispatches,
            passes,
            bind_groups,
            bind_group_hits,
            cached_bind_groups,
            pipelines: self.compile_stats().0,
            submits,
            record_s,
        }
    }

    /// Cache bind groups (the default) or create one per dispatch, as a reference for tests:
    /// the results must not depend on it. Off also empties the cache.
    pub fn set_bind_group_cache(&self, on: bool) {
        let mut c = self.bind_groups.lock().unwrap();
        c.enabled = on;
        if !on {
            c.clear();
        }
    }
}
