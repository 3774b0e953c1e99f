//! What the recorder measures: host time outside recording, per-kernel GPU time by shape,
//! family and phase (`NTR_PROFILE=1`), the GPU's busy time per submit, and the dispatch
//! counts.
use super::{BufSlice, Gpu};

thread_local! {
    /// The work of the calling thread's next dispatch (`Gpu::note_work`).
    pub(super) static NOTE: std::cell::RefCell<Option<Work>> = const { std::cell::RefCell::new(None) };
}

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
pub(super) struct Profile {
    pub(super) set: wgpu::QuerySet,
    pub(super) resolve: wgpu::Buffer,
    pub(super) readback: wgpu::Buffer,
    /// Kernel, phase and work of each pass recorded since the last submit.
    pub(super) labels: Vec<(String, &'static str, Work)>,
    pub(super) totals: std::collections::BTreeMap<String, (u64, f64)>,
    /// Per (kernel, shape): dispatches, ms, FLOPs, bytes.
    pub(super) shapes: std::collections::BTreeMap<(String, String), (u64, f64, f64, f64)>,
    /// GPU ms per phase (`Gpu::phase`).
    pub(super) phases: std::collections::BTreeMap<&'static str, f64>,
    /// Sum over submits of first pass begin to last pass end: the GPU's busy time, gaps
    /// between kernels (copies, barriers, the driver's per-dispatch work) included.
    pub(super) span_ms: f64,
    pub(super) period_ns: f64,
}

pub(super) const PROFILE_PASSES: u32 = 2048;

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
    pub(super) fn new(device: &wgpu::Device, queue: &wgpu::Queue) -> Self {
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
    pub(super) fn collect(&mut self, device: &wgpu::Device) {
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
pub(super) struct Spans {
    pub(super) set: wgpu::QuerySet,
    pub(super) resolve: wgpu::Buffer,
    /// Submits measured so far (slot i's two timestamps resolve at byte 256 i).
    pub(super) n: u32,
    /// The open encoder's first timestamp was written.
    pub(super) open: bool,
    pub(super) period_ns: f64,
}

pub(super) const SPAN_SUBMITS: u32 = 1024;
/// wgpu's QUERY_RESOLVE_BUFFER_ALIGNMENT.
pub(super) const SPAN_STRIDE: u64 = 256;

impl Spans {
    pub(super) fn timestamp_pass(&self, enc: &mut wgpu::CommandEncoder, index: u32, begin: bool) {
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
    /// Operand texture copies (CPU adapters' `Tuning::textures`) and their bytes: the copies
    /// run between the kernels, in the step's gaps.
    pub texture_copies: u64,
    pub texture_copy_bytes: u64,
    /// Operand reads served by the copy cache instead (no copy), and their bytes.
    pub texture_copy_hits: u64,
    pub texture_copy_hit_bytes: u64,
    /// Operand reads through aliases of their buffers (`device::alias`: no copy), and bytes.
    pub texture_aliases: u64,
    pub texture_alias_bytes: u64,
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
            texture_copies: self.texture_copies - earlier.texture_copies,
            texture_copy_bytes: self.texture_copy_bytes - earlier.texture_copy_bytes,
            texture_copy_hits: self.texture_copy_hits - earlier.texture_copy_hits,
            texture_copy_hit_bytes: self.texture_copy_hit_bytes - earlier.texture_copy_hit_bytes,
            texture_aliases: self.texture_aliases - earlier.texture_aliases,
            texture_alias_bytes: self.texture_alias_bytes - earlier.texture_alias_bytes,
        }
    }
}

/// Whether any profile is on (so that wrappers skip describing their work otherwise).
pub(super) static PROFILING: std::sync::atomic::AtomicBool =
    std::sync::atomic::AtomicBool::new(false);

impl Gpu {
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
}
