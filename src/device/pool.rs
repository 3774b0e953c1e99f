//! Storage buffers recycled by exact size: a training step repeats the same shapes, so after
//! the first step every tensor comes from the pool and nothing is allocated.
//!
//! A buffer returned while commands that use it are still only recorded is safe to hand out
//! again: every later use is recorded after them, and wgpu orders dispatches in a queue.
use std::collections::HashMap;

#[derive(Default)]
pub(crate) struct Pool {
    free: HashMap<u64, Vec<wgpu::Buffer>>,
    pub(crate) allocated_bytes: u64,
    pub(crate) allocations: u64,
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
            gpu.pool
                .lock()
                .unwrap()
                .free
                .entry(self.bytes)
                .or_default()
                .push(b);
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
        if let Some(b) = pool.free.get_mut(&bytes).and_then(|v| v.pop()) {
            return PooledBuffer {
                buffer: Some(b),
                bytes,
            };
        }
        pool.allocated_bytes += bytes;
        pool.allocations += 1;
        drop(pool);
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
}
