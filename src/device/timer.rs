//! Timing recorded work: GPU timestamp queries where the adapter has them (written by empty
//! compute passes between dispatches), else wall-clock time around a full sync.
use super::Gpu;
use std::time::Instant;

pub struct GpuTimer {
    queries: Option<(wgpu::QuerySet, wgpu::Buffer)>,
    marks: u32,
    wall: Vec<Instant>,
}

const MAX_MARKS: u32 = 64;

impl GpuTimer {
    pub fn new(gpu: &Gpu) -> Self {
        let queries = gpu.has_timestamps().then(|| {
            let _api = gpu.api.hold();
            let set = gpu.device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("ntr.timer"),
                ty: wgpu::QueryType::Timestamp,
                count: MAX_MARKS,
            });
            let buf = gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("ntr.timer.resolve"),
                size: MAX_MARKS as u64 * 8,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            (set, buf)
        });
        GpuTimer {
            queries,
            marks: 0,
            wall: Vec::new(),
        }
    }

    /// "gpu timestamps" or "wall clock".
    pub fn method(&self) -> &'static str {
        if self.queries.is_some() {
            "gpu timestamps"
        } else {
            "wall clock"
        }
    }

    /// Record a time mark after everything recorded so far.
    pub fn mark(&mut self, gpu: &Gpu) {
        assert!(
            self.marks < MAX_MARKS,
            "GpuTimer: more than {MAX_MARKS} marks"
        );
        match &self.queries {
            Some((set, _)) => {
                let i = self.marks;
                gpu.record(|enc| {
                    enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some("ntr.timer.mark"),
                        timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                            query_set: set,
                            beginning_of_pass_write_index: Some(i),
                            end_of_pass_write_index: None,
                        }),
                    });
                });
            }
            None => {
                gpu.sync();
                self.wall.push(Instant::now());
            }
        }
        self.marks += 1;
    }

    /// Milliseconds between consecutive marks (waits for the GPU); resets the timer.
    pub fn intervals_ms(&mut self, gpu: &Gpu) -> Vec<f64> {
        let n = self.marks as usize;
        self.marks = 0;
        let out = match &self.queries {
            Some((set, buf)) => {
                gpu.record(|enc| enc.resolve_query_set(set, 0..n as u32, buf, 0));
                let bytes = gpu.read(buf.into(), n as u64 * 8);
                let ticks: &[u64] = bytemuck::cast_slice(&bytes);
                let period_ns = gpu.queue.get_timestamp_period() as f64;
                ticks
                    .windows(2)
                    .map(|w| w[1].saturating_sub(w[0]) as f64 * period_ns / 1e6)
                    .collect()
            }
            None => self
                .wall
                .windows(2)
                .map(|w| (w[1] - w[0]).as_secs_f64() * 1e3)
                .collect(),
        };
        self.wall.clear();
        out
    }
}
