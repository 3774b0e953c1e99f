//! Storage buffers recycled by exact size: a training step repeats the same shapes, so after
//! the first step every tensor comes from the pool and nothing is allocated.
//!
//! A buffer returned while commands that use it are still only recorded is safe to hand out
//! again: every later use is recorded after them, and wgpu orders dispatches in a queue.
use std::collections::HashMap;

#[derive(Default)]
pub(crate) struct Pool {
    free: HashMap<u64, Vec<wgpu::Buffer>>,
    textures: HashMap<(u32, u32), Vec<(wgpu::Texture, wgpu::TextureView)>>,
    pub(crate) allocated_bytes: u64,
    pub(crate) allocations: u64,
    /// Bytes of tensors alive now, and the most alive at once since `reset_peak_memory`.
    in_use: u64,
    peak: u64,
}

impl Pool {
    fn take(&mut self, bytes: u64) {
        self.in_use += bytes;
        self.peak = self.peak.max(self.in_use);
    }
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
            let mut pool = gpu.pool.lock().unwrap();
            pool.in_use -= self.bytes;
            pool.free.entry(self.bytes).or_default().push(b);
        }
    }
}

pub(crate) const STORAGE_USAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::COPY_SRC)
    .union(wgpu::BufferUsages::COPY_DST);

impl super::Gpu {
    /// A storage buffer of at least `bytes` (rounded up to 16), contents undefined.
    pub fn alloc(&self, bytes: u64) -> PooledBuffer {
        let bytes = bytes.max(16).div_ceil(16) * 16;
        if let Err(e) = self.check_fits("a tensor", bytes) {
            panic!("ntr: {e}");
        }
        let mut pool = self.pool.lock().unwrap();
        pool.take(bytes);
        if let Some(b) = pool.free.get_mut(&bytes).and_then(|v| v.pop()) {
            return PooledBuffer {
                buffer: Some(b),
                bytes,
            };
        }
        pool.allocated_bytes += bytes;
        pool.allocations += 1;
        drop(pool);
        let _api = self.api.hold();
        let b = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("ntr.tensor"),
            size: bytes,
            usage: STORAGE_USAGE,
            mapped_at_creation: false,
        });
        PooledBuffer {
            buffer: Some(b),
            bytes,
        }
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
}

/// Texels per row of a flat operand texture (`Gpu::buffer_to_texture`); shaders get it as the
/// constant TEXW. 1024 texels = 16 KiB rows, within every adapter's texture limits.
pub const FLAT_TEXELS: u32 = 1024;

/// An rgba32float texture (width in texels = 4 floats) that goes back to the pool when dropped.
pub struct PooledTexture {
    tex: Option<(wgpu::Texture, wgpu::TextureView)>,
    key: (u32, u32),
}

impl PooledTexture {
    pub fn view(&self) -> &wgpu::TextureView {
        &self.tex.as_ref().expect("live until drop").1
    }
}

impl Drop for PooledTexture {
    fn drop(&mut self) {
        if let Some(t) = self.tex.take() {
            let gpu = super::gpu();
            gpu.pool
                .lock()
                .unwrap()
                .textures
                .entry(self.key)
                .or_default()
                .push(t);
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
            .and_then(|v| v.pop());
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
                usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
                view_formats: &[],
            });
            let v = t.create_view(&Default::default());
            (t, v)
        });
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
        PooledTexture {
            tex: Some((tex, view)),
            key,
        }
    }
}
