//! The command recorder: compiled pipelines, the shared compute pass, the parameter arena,
//! submits and readbacks (`Gpu::dispatch`, `Gpu::read`).
use super::kernel::{Access, BufSlice, Kernel, Params, Resource, PARAM_BYTES};
use super::profile::{HostClock, Profile, Spans, NOTE, PROFILE_PASSES, SPAN_STRIDE, SPAN_SUBMITS};
use super::{DispatchStats, Gpu};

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
    /// Operand texture copies recorded (`Gpu::buffer_to_texture`) and their bytes.
    pub(crate) texture_copies: u64,
    pub(crate) texture_copy_bytes: u64,
    /// Operand reads served by the copy cache (`pool::CopyCache`) and their bytes.
    pub(crate) texture_copy_hits: u64,
    pub(crate) texture_copy_hit_bytes: u64,
    /// Operand reads through an alias of the buffer (`device::alias`) and their bytes.
    pub(crate) texture_aliases: u64,
    pub(crate) texture_alias_bytes: u64,
    /// Host time inside `dispatch_resources`, submits it triggers aside.
    record_s: f64,
    /// Host time spent finishing and submitting encoders, and blocked on the GPU.
    clock: HostClock,
    /// Per-kernel GPU times when `NTR_PROFILE=1` and the adapter has timestamps.
    pub(super) profile: Option<Profile>,
    /// GPU busy time per submit (`Gpu::start_spans`).
    pub(super) spans: Option<Spans>,
    /// The part of the work being recorded (`Gpu::phase`), for profiles.
    phase: &'static str,
    api: super::ApiLock,
}

const ARENA_BYTES: u64 = 4 << 20;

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
            texture_copies: 0,
            texture_copy_bytes: 0,
            texture_copy_hits: 0,
            texture_copy_hit_bytes: 0,
            texture_aliases: 0,
            texture_alias_bytes: 0,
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
}

impl Gpu {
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
        // an input aliasing a range this dispatch writes is read from a copy instead
        let copies = self.unalias(k, buffers);
        let swapped: Vec<Resource>;
        let buffers = match &copies {
            Some(c) => {
                swapped = buffers
                    .iter()
                    .enumerate()
                    .map(|(i, r)| match c.iter().find(|(j, _)| *j == i) {
                        Some((_, t)) => Resource::Texture(t.view()),
                        None => *r,
                    })
                    .collect();
                &swapped[..]
            }
            None => buffers,
        };
        // the copies of what this dispatch writes go stale (its inputs' copies were made
        // already, before this call)
        for (r, a) in buffers.iter().zip(k.bindings) {
            if let (Resource::Buffer(b), Access::ReadWrite) = (r, a) {
                self.wrote(b.buffer);
            }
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

    /// Record an arbitrary command (buffer copy, clear, timestamp pass) in order with
    /// dispatches; one that writes a storage buffer calls `Gpu::wrote` on it first.
    pub fn record(&self, f: impl FnOnce(&mut wgpu::CommandEncoder)) {
        let mut rec = self.rec.lock().unwrap();
        f(rec.encoder(&self.device));
        rec.pending += 1;
    }

    /// Copies for the texture bindings of `k` that alias a range it also binds read-write
    /// (binding index, copy): with a copy the kernel reads the values from before it ran.
    fn unalias(
        &self,
        k: &'static Kernel,
        res: &[Resource],
    ) -> Option<Vec<(usize, super::pool::PooledTexture)>> {
        let aliaser = self.aliaser.as_ref().filter(|_| !k.in_place)?;
        let mut out = Vec::new();
        for (r, a) in res.iter().zip(k.bindings) {
            let (Resource::Buffer(b), Access::ReadWrite) = (r, a) else {
                continue;
            };
            for (off, len, tex) in aliaser.aliases_of(b.buffer) {
                if off >= b.offset + b.size || b.offset >= off + len {
                    continue;
                }
                for (i, r) in res.iter().enumerate() {
                    if matches!(r, Resource::Texture(v) if *v == tex.view()) {
                        let src = BufSlice {
                            buffer: b.buffer,
                            offset: off,
                            size: len,
                        };
                        out.push((i, self.copy_to_texture(src, (len / 4) as usize)));
                    }
                }
            }
        }
        (!out.is_empty()).then_some(out)
    }

    /// Count an operand read of `bytes` through an alias of its buffer (`device::alias`).
    pub(crate) fn count_texture_alias(&self, bytes: u64) {
        let mut rec = self.rec.lock().unwrap();
        rec.texture_aliases += 1;
        rec.texture_alias_bytes += bytes;
    }

    /// Count an operand texture copy of `bytes` (`buffer_to_texture`), or a read served by
    /// the copy cache (`hit`).
    pub(crate) fn count_texture_copy(&self, bytes: u64, hit: bool) {
        let mut rec = self.rec.lock().unwrap();
        match hit {
            true => {
                rec.texture_copy_hits += 1;
                rec.texture_copy_hit_bytes += bytes;
            }
            false => {
                rec.texture_copies += 1;
                rec.texture_copy_bytes += bytes;
            }
        }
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
        self.wrote(buffer);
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
        let r = self.rec.lock().unwrap();
        let (dispatches, submits, passes, record_s) =
            (r.dispatches, r.submits, r.passes, r.record_s);
        let (texture_copies, texture_copy_bytes) = (r.texture_copies, r.texture_copy_bytes);
        let (texture_copy_hits, texture_copy_hit_bytes) =
            (r.texture_copy_hits, r.texture_copy_hit_bytes);
        let (texture_aliases, texture_alias_bytes) = (r.texture_aliases, r.texture_alias_bytes);
        drop(r);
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
            texture_copies,
            texture_copy_bytes,
            texture_copy_hits,
            texture_copy_hit_bytes,
            texture_aliases,
            texture_alias_bytes,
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
