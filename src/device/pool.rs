//! Storage buffers recycled by size class: a training step repeats the same shapes, so after
//! the first step every tensor comes from the pool and nothing is allocated. Sizes are
//! rounded up a geometric ladder (four classes per octave, at most 25% over), so shapes that
//! vary from step to step (a last batch, eval batches, attention chunks) share buffers, and
//! idle buffers beyond `Gpu::set_pool_idle_limit` are freed, largest first, so the pool
//! stays bounded (`Gpu::trim_pool` frees them all).
//!
//! A buffer returned while commands that use it are still only recorded is safe to hand out
//! again: every later use is recorded after them, and wgpu orders dispatches in a queue.
//! Dropping one is safe too: wgpu keeps it alive until the commands that use it complete.
use crate::error::{Error, Result};
use std::collections::{BTreeMap, BTreeSet, HashMap};

/// Idle bytes the pool keeps by default before it frees buffers.
pub const DEFAULT_IDLE_LIMIT: u64 = 1 << 30;

pub(crate) struct Pool {
    /// Idle buffers by size class (ordered, so trimming can take the largest). Within a
    /// class the lowest id goes out first, not the last returned: which buffers a step gets
    /// then depends only on which are idle, not on the order earlier steps returned them,
    /// so a repeated step binds the same buffers and reuses its bind groups.
    free: BTreeMap<u64, BTreeSet<wgpu::Buffer>>,
    /// Idle operand textures by size, lowest id first for the same reason.
    textures: HashMap<(u32, u32), BTreeMap<wgpu::Texture, wgpu::TextureView>>,
    pub(crate) allocated_bytes: u64,
    pub(crate) allocations: u64,
    /// Bytes of tensors alive now, and the most alive at once since `reset_peak_memory`.
    in_use: u64,
    peak: u64,
    /// Bytes of idle buffers, their bound, and the bytes freed so far.
    idle: u64,
    idle_limit: u64,
    freed_bytes: u64,
}

impl Default for Pool {
    fn default() -> Self {
        Pool {
            free: BTreeMap::new(),
            textures: HashMap::new(),
            allocated_bytes: 0,
            allocations: 0,
            in_use: 0,
            peak: 0,
            idle: 0,
            idle_limit: DEFAULT_IDLE_LIMIT,
            freed_bytes: 0,
        }
    }
}

impl Pool {
    fn take(&mut self, bytes: u64) {
        self.in_use += bytes;
        self.peak = self.peak.max(self.in_use);
    }

    /// Take idle buffers out, largest first, until at most `keep` idle bytes remain. The
    /// caller drops them after releasing the pool's lock, under the API lock (`release`).
    fn trim_to(&mut self, keep: u64) -> Vec<wgpu::Buffer> {
        let mut out = Vec::new();
        while self.idle > keep {
            let Some(mut entry) = self.free.last_entry() else {
                break;
            };
            let class = *entry.key();
            if let Some(b) = entry.get_mut().pop_last() {
                self.idle -= class;
                self.freed_bytes += class;
                out.push(b);
            }
            if entry.get().is_empty() {
                entry.remove();
            }
        }
        out
    }
}

/// The size class of a request of `bytes`: 256 bytes at least, else the smallest of
/// 2^k, 1.25 * 2^k, 1.5 * 2^k, 1.75 * 2^k (multiples of 16) that holds it.
pub(crate) fn size_class(bytes: u64) -> u64 {
    if bytes <= 256 {
        return 256;
    }
    let octave = 1u64 << (63 - (bytes - 1).leading_zeros()); // largest power of two < bytes
    let step = octave / 4;
    bytes.div_ceil(step) * step
}

/// What the pool holds, for a step log.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PoolFigures {
    /// Bytes of buffers held by live tensors (their size classes).
    pub live_bytes: u64,
    /// Bytes of idle buffers waiting for reuse.
    pub idle_bytes: u64,
    /// Most live bytes at once since `reset_peak_memory`.
    pub peak_bytes: u64,
    /// Buffers and bytes ever created, and bytes freed by trimming.
    pub allocations: u64,
    pub allocated_bytes: u64,
    pub freed_bytes: u64,
}

/// A storage buffer that goes back to the device's pool when dropped.
pub struct PooledBuffer {
    buffer: Option<wgpu::Buffer>,
    bytes: u64,
}

impl PooledBuffer {
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buffer.as_ref().expect("live until drop")
    }
    pub fn bytes(&self) -> u64 {
        self.bytes
    }
}

impl Drop for PooledBuffer {
    fn drop(&mut self) {
        if let Some(b) = self.buffer.take() {
            let gpu = super::gpu();
            // its next tensor starts with other contents
            gpu.wrote(&b);
            let mut pool = gpu.pool.lock().unwrap();
            pool.in_use -= self.bytes;
            pool.idle += self.bytes;
            pool.free.entry(self.bytes).or_default().insert(b);
            // past the bound, down to half of it, so that trimming does not run on every drop
            let keep = pool.idle_limit / 2;
            let evicted = if pool.idle > pool.idle_limit {
                pool.trim_to(keep)
            } else {
                Vec::new()
            };
            drop(pool);
            gpu.release(evicted);
        }
    }
}

pub(crate) const STORAGE_USAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::COPY_SRC)
    .union(wgpu::BufferUsages::COPY_DST);

impl super::Gpu {
    /// A storage buffer of at least `bytes` (rounded up to its size class), contents
    /// undefined; an error when the buffer passes the adapter's binding limit or the device
    /// is out of memory (caught with a wgpu error scope, after one retry with the pool's idle
    /// buffers freed).
    pub fn try_alloc(&self, bytes: u64) -> Result<PooledBuffer> {
        self.alloc_buffer(bytes, true)
    }

    /// `try_alloc` that never takes an idle buffer: for tensors a model keeps across steps
    /// (its caches), so that the steps' temporaries get the same buffers every step and their
    /// cached bind groups fit from the second step on.
    pub fn try_alloc_kept(&self, bytes: u64) -> Result<PooledBuffer> {
        self.alloc_buffer(bytes, false)
    }

    fn alloc_buffer(&self, bytes: u64, reuse: bool) -> Result<PooledBuffer> {
        let bytes = bytes.max(16).div_ceil(16) * 16;
        self.check_fits("a tensor", bytes)?;
        // the class, unless it would pass the binding limit that the request fits
        let class = size_class(bytes);
        let bytes = if self.check_fits("a tensor", class).is_ok() {
            class
        } else {
            bytes
        };
        if reuse {
            let mut pool = self.pool.lock().unwrap();
            if let Some(b) = pool.free.get_mut(&bytes).and_then(|v| v.pop_first()) {
                pool.idle -= bytes;
                pool.take(bytes);
                return Ok(PooledBuffer {
                    buffer: Some(b),
                    bytes,
                });
            }
        }
        let create = || {
            let aliased = self
                .aliaser
                .as_ref()
                .and_then(|a| a.create_buffer(&self.device, bytes, STORAGE_USAGE));
            if let Some(b) = aliased {
                return Ok(b);
            }
            let _api = self.api.hold();
            let scope = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
            let b = self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("ntr.tensor"),
                size: bytes,
                usage: STORAGE_USAGE,
                mapped_at_creation: false,
            });
            match pollster::block_on(scope.pop()) {
                None => Ok(b),
                Some(e) => Err(e),
            }
        };
        let b = match create() {
            Ok(b) => b,
            Err(_) if self.trim_pool() > 0 => create().map_err(|e| self.oom(bytes, e))?,
            Err(e) => return Err(self.oom(bytes, e)),
        };
        let mut pool = self.pool.lock().unwrap();
        pool.take(bytes);
        pool.allocated_bytes += bytes;
        pool.allocations += 1;
        Ok(PooledBuffer {
            buffer: Some(b),
            bytes,
        })
    }

    fn oom(&self, bytes: u64, e: wgpu::Error) -> Error {
        let f = self.pool_figures();
        Error::Gpu(format!(
            "out of GPU memory allocating a {bytes}-byte tensor ({} bytes live): {e}",
            f.live_bytes
        ))
    }

    /// (buffers ever created, bytes ever created): a step that allocates shows up here.
    pub fn pool_stats(&self) -> (u64, u64) {
        let p = self.pool.lock().unwrap();
        (p.allocations, p.allocated_bytes)
    }

    /// (bytes of live tensors now, the most live at once since `reset_peak_memory`).
    pub fn tensor_memory(&self) -> (u64, u64) {
        let p = self.pool.lock().unwrap();
        (p.in_use, p.peak)
    }

    pub fn reset_peak_memory(&self) {
        let mut p = self.pool.lock().unwrap();
        p.peak = p.in_use;
    }

    /// Live, idle and peak bytes and the allocation totals (for a step log).
    pub fn pool_figures(&self) -> PoolFigures {
        let p = self.pool.lock().unwrap();
        PoolFigures {
            live_bytes: p.in_use,
            idle_bytes: p.idle,
            peak_bytes: p.peak,
            allocations: p.allocations,
            allocated_bytes: p.allocated_bytes,
            freed_bytes: p.freed_bytes,
        }
    }

    /// Free every idle buffer and operand texture; returns the buffer bytes freed. Live
    /// tensors are untouched.
    pub fn trim_pool(&self) -> u64 {
        let (buffers, textures) = {
            let mut p = self.pool.lock().unwrap();
            (p.trim_to(0), std::mem::take(&mut p.textures))
        };
        let bytes = buffers.iter().map(|b| b.size()).sum();
        let aliases = self.forget_aliases(&buffers);
        let mut views: Vec<&wgpu::TextureView> =
            textures.values().flat_map(|t| t.values()).collect();
        views.extend(aliases.iter().map(PooledTexture::view));
        self.bind_groups.lock().unwrap().evict(&buffers, &views);
        let _api = self.api.hold();
        drop(aliases);
        drop(textures);
        drop(buffers);
        bytes
    }

    /// Drop buffers taken out of the pool, under the API lock (GL frees them in its context),
    /// after the cached bind groups that would keep them alive.
    fn release(&self, buffers: Vec<wgpu::Buffer>) {
        if !buffers.is_empty() {
            let aliases = self.forget_aliases(&buffers);
            let views: Vec<&wgpu::TextureView> = aliases.iter().map(PooledTexture::view).collect();
            self.bind_groups.lock().unwrap().evict(&buffers, &views);
            let _api = self.api.hold();
            drop(aliases);
            drop(buffers);
        }
    }

    /// The alias textures of `buffers` (about to be freed), taken out of the aliaser.
    fn forget_aliases(&self, buffers: &[wgpu::Buffer]) -> Vec<PooledTexture> {
        self.aliaser
            .as_ref()
            .map_or_else(Vec::new, |a| a.forget(buffers))
    }

    /// Most idle bytes the pool keeps; past it, dropping a tensor frees idle buffers (largest
    /// first) down to half of it. Default `DEFAULT_IDLE_LIMIT` (1 GiB).
    pub fn set_pool_idle_limit(&self, bytes: u64) {
        let evicted = {
            let mut p = self.pool.lock().unwrap();
            p.idle_limit = bytes;
            if p.idle > bytes {
                p.trim_to(bytes / 2)
            } else {
                Vec::new()
            }
        };
        self.release(evicted);
    }
}

/// Texels per row of a flat operand texture (`Gpu::buffer_to_texture`); shaders get it as the
/// constant TEXW. 1024 texels = 16 KiB rows, within every adapter's texture limits.
pub const FLAT_TEXELS: u32 = 1024;

/// An rgba32float texture (width in texels = 4 floats) that goes back to the pool when its
/// last clone is dropped (the copy cache holds one while the copy is current).
#[derive(Clone)]
pub struct PooledTexture(std::sync::Arc<TextureInner>);

struct TextureInner {
    tex: Option<(wgpu::Texture, wgpu::TextureView)>,
    key: (u32, u32),
    /// Back to the pool on drop (a copy's texture), or freed (an alias, `device::alias`).
    pooled: bool,
}

impl PooledTexture {
    pub fn view(&self) -> &wgpu::TextureView {
        &self.0.tex.as_ref().expect("live until drop").1
    }

    /// A texture that is freed with its last clone instead of pooled.
    pub(crate) fn unpooled(tex: wgpu::Texture, view: wgpu::TextureView) -> PooledTexture {
        let key = (tex.width(), tex.height());
        PooledTexture(std::sync::Arc::new(TextureInner {
            tex: Some((tex, view)),
            key,
            pooled: false,
        }))
    }

    /// Bytes of the texture (its power-of-two height counted).
    fn bytes(&self) -> u64 {
        self.0.key.0 as u64 * self.0.key.1 as u64 * 16
    }
}

/// Operand texture copies of live buffer ranges, served again to later reads of the same
/// range until the buffer is written (a dispatch binding it read-write, an upload, a clear or
/// a copy into it: `Gpu::wrote`) or goes back to the pool: a step reads most tensors more
/// than once (qkv by the scores and by P V, a weight in the forward and the backward, an
/// activation by its consumer and by a weight gradient), and on lavapipe every copy is a
/// memcpy on the queue's one thread while the other core waits. Over `budget` texture bytes
/// the cache starts over.
pub(crate) struct CopyCache {
    by_buffer: HashMap<wgpu::Buffer, Vec<(u64, usize, PooledTexture)>>,
    bytes: u64,
    budget: u64,
}

/// Texture bytes the copy cache holds at most by default (`NTR_COPY_CACHE_MB`; 0 is off).
pub const DEFAULT_COPY_CACHE_BYTES: u64 = 768 << 20;

impl CopyCache {
    pub(crate) fn new(budget: u64) -> CopyCache {
        CopyCache {
            by_buffer: HashMap::new(),
            bytes: 0,
            budget,
        }
    }

    fn get(&self, buffer: &wgpu::Buffer, offset: u64, floats: usize) -> Option<PooledTexture> {
        let copies = self.by_buffer.get(buffer)?;
        let hit = copies.iter().find(|c| c.0 == offset && c.1 == floats);
        hit.map(|c| c.2.clone())
    }

    /// Keep `tex` as the copy of that range; what the cache let go of comes back, to be
    /// dropped outside its lock (a texture's drop takes the pool's).
    fn insert(
        &mut self,
        buffer: &wgpu::Buffer,
        offset: u64,
        floats: usize,
        tex: &PooledTexture,
    ) -> Vec<PooledTexture> {
        let mut out = Vec::new();
        if tex.bytes() > self.budget {
            return out;
        }
        if self.bytes + tex.bytes() > self.budget {
            out = self.clear();
        }
        self.bytes += tex.bytes();
        let copies = self.by_buffer.entry(buffer.clone()).or_default();
        copies.push((offset, floats, tex.clone()));
        out
    }

    /// Forget every copy of `buffer` (it was written).
    fn forget(&mut self, buffer: &wgpu::Buffer) -> Vec<PooledTexture> {
        let gone: Vec<PooledTexture> = self
            .by_buffer
            .remove(buffer)
            .into_iter()
            .flatten()
            .map(|c| c.2)
            .collect();
        self.bytes -= gone.iter().map(PooledTexture::bytes).sum::<u64>();
        gone
    }

    fn clear(&mut self) -> Vec<PooledTexture> {
        self.bytes = 0;
        self.by_buffer
            .drain()
            .flat_map(|(_, c)| c)
            .map(|c| c.2)
            .collect()
    }
}

impl Drop for TextureInner {
    fn drop(&mut self) {
        if let Some(t) = self.tex.take().filter(|_| self.pooled) {
            let gpu = super::gpu();
            gpu.pool
                .lock()
                .unwrap()
                .textures
                .entry(self.key)
                .or_default()
                .insert(t.0, t.1);
        }
    }
}

impl super::Gpu {
    /// Copy the first `floats` floats (a multiple of 4) of a buffer range into a pooled
    /// rgba32float texture laid out flat: float 4 t .. 4 t + 3 is texel
    /// (t % FLAT_TEXELS, t / FLAT_TEXELS), so any vec4-aligned view of the buffer can be read
    /// through it; the height is rounded up to a power of two. Ordered with recorded work.
    pub fn buffer_to_texture(&self, src: super::BufSlice, floats: usize) -> PooledTexture {
        assert!(
            floats.is_multiple_of(4) && floats > 0,
            "buffer_to_texture: {floats} floats"
        );
        let alias = self
            .aliaser
            .as_ref()
            .and_then(|a| a.texture(&self.device, src.buffer, src.offset, floats));
        if let Some(tex) = alias {
            self.count_texture_alias(4 * floats as u64);
            return tex;
        }
        let cached = self
            .copies
            .lock()
            .unwrap()
            .get(src.buffer, src.offset, floats);
        if let Some(tex) = cached {
            self.count_texture_copy(4 * floats as u64, true);
            return tex;
        }
        let tex = self.copy_to_texture(src, floats);
        let evicted = {
            let mut c = self.copies.lock().unwrap();
            c.insert(src.buffer, src.offset, floats, &tex)
        };
        drop(evicted);
        tex
    }

    /// `buffer` was (or is about to be, in recorded order) written: later reads copy it
    /// anew. Every command that writes a storage buffer calls this.
    pub(crate) fn wrote(&self, buffer: &wgpu::Buffer) {
        let gone = self.copies.lock().unwrap().forget(buffer);
        drop(gone);
    }

    /// Read operands through aliases of their buffers (`device::alias`) or through copies;
    /// false where the adapter has no aliases.
    pub fn set_alias_textures(&self, on: bool) -> bool {
        let Some(a) = &self.aliaser else {
            return false;
        };
        a.enabled.store(on, std::sync::atomic::Ordering::Relaxed);
        true
    }

    /// Cache operand texture copies in at most `bytes` of textures (0: copy every time);
    /// drops the copies held now.
    pub fn set_copy_cache_bytes(&self, bytes: u64) {
        let gone = {
            let mut c = self.copies.lock().unwrap();
            c.budget = bytes;
            c.clear()
        };
        drop(gone);
    }

    pub(super) fn copy_to_texture(&self, src: super::BufSlice, floats: usize) -> PooledTexture {
        let texels = (floats / 4) as u32;
        let w = FLAT_TEXELS;
        // Power-of-two heights: llvmpipe compiles a shader variant per bound texture's
        // "power of two" flags, so varying heights would recompile kernels many times.
        let key = (w, texels.div_ceil(w).next_power_of_two());
        let reused = self
            .pool
            .lock()
            .unwrap()
            .textures
            .get_mut(&key)
            .and_then(|v| v.pop_first());
        let (tex, view) = reused.unwrap_or_else(|| {
            let _api = self.api.hold();
            let t = self.device.create_texture(&wgpu::TextureDescriptor {
                label: Some("ntr.operand"),
                size: wgpu::Extent3d {
                    width: key.0,
                    height: key.1,
                    depth_or_array_layers: 1,
                },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: wgpu::TextureFormat::Rgba32Float,
                usage: wgpu::TextureUsages::STORAGE_BINDING | wgpu::TextureUsages::COPY_DST,
                view_formats: &[],
            });
            let v = t.create_view(&Default::default());
            (t, v)
        });
        self.count_texture_copy(4 * floats as u64, false);
        // whole rows, then the partial last row (the buffer may end inside it)
        let (full, tail) = (texels / w, texels % w);
        self.record(|enc| {
            let mut copy = |row: u32, width: u32, height: u32| {
                enc.copy_buffer_to_texture(
                    wgpu::TexelCopyBufferInfo {
                        buffer: src.buffer,
                        layout: wgpu::TexelCopyBufferLayout {
                            offset: src.offset + row as u64 * w as u64 * 16,
                            bytes_per_row: Some(w * 16),
                            rows_per_image: Some(height),
                        },
                    },
                    wgpu::TexelCopyTextureInfo {
                        texture: &tex,
                        mip_level: 0,
                        origin: wgpu::Origin3d { x: 0, y: row, z: 0 },
                        aspect: wgpu::TextureAspect::All,
                    },
                    wgpu::Extent3d {
                        width,
                        height,
                        depth_or_array_layers: 1,
                    },
                )
            };
            if full > 0 {
                copy(0, w, full);
            }
            if tail > 0 {
                copy(full, tail, 1);
            }
        });
        PooledTexture(std::sync::Arc::new(TextureInner {
            tex: Some((tex, view)),
            key,
            pooled: true,
        }))
    }
}
