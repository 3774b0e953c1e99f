//! GPU tensors: a pooled storage buffer (or an aligned range of one), a shape and an element
//! type. Cloning shares the buffer; `reshape` and `view` are free. Ops never write into their
//! inputs unless their name ends in `_inplace`.
//!
//! `Packed` lays many tensors out in one buffer (each part a view) so that one dispatch can
//! update all of them: a model's parameters, their gradients and optimizer moments.
use crate::device::{gpu, BufSlice, PooledBuffer};
use crate::error::{shape_err, Error, Result};
use std::sync::Arc;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    F32,
    U32,
}

#[derive(Clone)]
pub struct Tensor {
    buf: Arc<PooledBuffer>,
    /// Byte offset of element 0 in the buffer (0 unless a view).
    offset: u64,
    shape: Vec<usize>,
    dtype: DType,
}

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Tensor({:?}, {:?})", self.dtype, self.shape)
    }
}

pub fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}

impl Tensor {
    /// A pooled buffer for `shape`; an error names the shape when the adapter's binding
    /// limit or its memory cannot hold it.
    fn alloc(shape: &[usize], dtype: DType) -> Result<Tensor> {
        Self::alloc_from(shape, dtype, true)
    }

    fn alloc_from(shape: &[usize], dtype: DType, reuse: bool) -> Result<Tensor> {
        let bytes = (numel(shape) * 4) as u64;
        let g = gpu();
        let buf = if reuse {
            g.try_alloc(bytes)
        } else {
            g.try_alloc_kept(bytes)
        };
        let buf = buf.map_err(|e| match e {
            Error::Limits(m) => Error::Limits(format!("{dtype:?} tensor {shape:?}: {m}")),
            Error::Gpu(m) => Error::Gpu(format!("{dtype:?} tensor {shape:?}: {m}")),
            e => e,
        })?;
        Ok(Tensor {
            buf: Arc::new(buf),
            offset: 0,
            shape: shape.to_vec(),
            dtype,
        })
    }

    /// Uninitialised f32 tensor (from the pool): for outputs a kernel writes completely.
    pub fn empty(shape: &[usize]) -> Result<Tensor> {
        Self::alloc(shape, DType::F32)
    }

    /// A u32 tensor of `data` in a buffer of its own, never an idle one of the pool: for a
    /// tensor a model caches across steps (`Gpu::try_alloc_kept`).
    pub fn kept_u32(data: &[u32], shape: &[usize]) -> Result<Tensor> {
        Self::upload_u32("Tensor::kept_u32", data, shape, false)
    }

    /// A u32 tensor of `data`, from an idle buffer where `reuse` allows.
    fn upload_u32(op: &'static str, data: &[u32], shape: &[usize], reuse: bool) -> Result<Tensor> {
        if data.len() != numel(shape) {
            return shape_err(op, format!("{} values for shape {shape:?}", data.len()));
        }
        let t = Self::alloc_from(shape, DType::U32, reuse)?;
        t.write_u32(data)?;
        Ok(t)
    }

    /// Zeros in a buffer of its own (see `kept_u32`).
    pub fn kept_zeros(shape: &[usize]) -> Result<Tensor> {
        let t = Self::alloc_from(shape, DType::F32, false)?;
        t.fill_zero();
        Ok(t)
    }

    /// Uninitialised u32 tensor (indices, flags, winners) without an upload.
    pub fn empty_u32(shape: &[usize]) -> Result<Tensor> {
        Self::alloc(shape, DType::U32)
    }

    pub fn zeros(shape: &[usize]) -> Result<Tensor> {
        let t = Self::empty(shape)?;
        t.fill_zero();
        Ok(t)
    }

    /// Zero every element, ordered with recorded dispatches.
    pub fn fill_zero(&self) {
        let bytes = (self.numel() * 4) as u64;
        if bytes > 0 {
            let (b, offset) = (self.buf.buffer().clone(), self.offset);
            gpu().wrote(&b);
            gpu().record(move |enc| enc.clear_buffer(&b, offset, Some(bytes)));
        }
    }

    /// Copy `src` (same dtype and element count) into this tensor, ordered with recorded
    /// dispatches.
    pub fn copy_from(&self, src: &Tensor) -> Result<()> {
        if src.dtype != self.dtype || src.numel() != self.numel() {
            return shape_err(
                "Tensor::copy_from",
                format!(
                    "{:?} {:?} into {:?} {:?}",
                    src.dtype, src.shape, self.dtype, self.shape
                ),
            );
        }
        let bytes = (self.numel() * 4) as u64;
        if bytes > 0 {
            let (from, to) = (src.slice(), self.slice());
            let (fb, tb) = (from.buffer.clone(), to.buffer.clone());
            let (fo, to) = (from.offset, to.offset);
            gpu().wrote(&tb);
            gpu().record(move |enc| enc.copy_buffer_to_buffer(&fb, fo, &tb, to, bytes));
        }
        Ok(())
    }

    pub fn from_slice(data: &[f32], shape: &[usize]) -> Result<Tensor> {
        if data.len() != numel(shape) {
            return shape_err(
                "Tensor::from_slice",
                format!("{} values for shape {shape:?}", data.len()),
            );
        }
        let t = Self::empty(shape)?;
        t.write(data)?;
        Ok(t)
    }

    pub fn from_u32(data: &[u32], shape: &[usize]) -> Result<Tensor> {
        Self::upload_u32("Tensor::from_u32", data, shape, true)
    }

    /// Overwrite the contents (same number of elements).
    pub fn write(&self, data: &[f32]) -> Result<()> {
        self.write_words("Tensor::write", data.len(), bytemuck::cast_slice(data))
    }

    /// Overwrite the contents of a u32 tensor (same number of elements).
    pub fn write_u32(&self, data: &[u32]) -> Result<()> {
        self.write_words("Tensor::write_u32", data.len(), bytemuck::cast_slice(data))
    }

    fn write_words(&self, op: &'static str, len: usize, bytes: &[u8]) -> Result<()> {
        if len != self.numel() {
            return shape_err(op, format!("{len} values into {:?}", self.shape));
        }
        if len > 0 {
            gpu().write(self.slice().buffer, self.offset, bytes);
        }
        Ok(())
    }

    pub fn to_vec(&self) -> Vec<f32> {
        assert_eq!(
            self.dtype,
            DType::F32,
            "to_vec on a {:?} tensor",
            self.dtype
        );
        if self.numel() == 0 {
            return Vec::new();
        }
        bytemuck::cast_slice(&gpu().read(self.slice(), (self.numel() * 4) as u64)).to_vec()
    }

    pub fn to_u32(&self) -> Vec<u32> {
        assert_eq!(self.dtype, DType::U32);
        bytemuck::cast_slice(&gpu().read(self.slice(), (self.numel() * 4) as u64)).to_vec()
    }

    /// First element, read back (for logged scalars).
    pub fn item(&self) -> f32 {
        bytemuck::cast_slice::<u8, f32>(&gpu().read(self.slice(), 4))[0]
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    pub fn numel(&self) -> usize {
        numel(&self.shape)
    }
    pub fn rank(&self) -> usize {
        self.shape.len()
    }
    /// Size of the last axis.
    pub fn last_dim(&self) -> usize {
        *self.shape.last().unwrap_or(&1)
    }
    /// Number of rows when viewed as (rows, last_dim).
    pub fn rows(&self) -> usize {
        self.numel() / self.last_dim().max(1)
    }
    /// The buffer range to bind: this tensor's elements, rounded up to 16 bytes (a pooled
    /// buffer is exactly that, and views start 16-byte aligned inside buffers of whole
    /// 16-byte units, so the range never leaves the buffer).
    pub fn slice(&self) -> BufSlice<'_> {
        BufSlice {
            buffer: self.buf.buffer(),
            offset: self.offset,
            size: ((self.numel() * 4) as u64).max(16).div_ceil(16) * 16,
        }
    }
    /// True when both are the same elements of one buffer.
    pub fn same_storage(&self, other: &Tensor) -> bool {
        Arc::ptr_eq(&self.buf, &other.buf) && self.offset == other.offset
    }

    /// Elements `start ..` of this tensor seen as `shape`, sharing its storage. `start` must
    /// be a multiple of `Gpu::view_align` / 4 elements (`Packed` aligns its parts so).
    pub fn view(&self, start: usize, shape: &[usize]) -> Result<Tensor> {
        let align = (gpu().view_align() / 4) as usize;
        if !start.is_multiple_of(align) || start + numel(shape) > self.numel() {
            return shape_err(
                "Tensor::view",
                format!(
                    "elements {start}..{} as {shape:?} of {:?} (starts must be multiples of {align})",
                    start + numel(shape),
                    self.shape
                ),
            );
        }
        Ok(Tensor {
            buf: self.buf.clone(),
            offset: self.offset + (start * 4) as u64,
            shape: shape.to_vec(),
            dtype: self.dtype,
        })
    }

    /// The same storage seen with another shape of equal size.
    pub fn reshape(&self, shape: &[usize]) -> Result<Tensor> {
        if numel(shape) != self.numel() {
            return shape_err(
                "reshape",
                format!("cannot view {:?} as {shape:?}", self.shape),
            );
        }
        Ok(Tensor {
            buf: self.buf.clone(),
            offset: self.offset,
            shape: shape.to_vec(),
            dtype: self.dtype,
        })
    }

    /// Error unless this tensor is f32 with exactly `shape`.
    pub fn expect(&self, op: &'static str, what: &str, shape: &[usize]) -> Result<()> {
        if self.dtype != DType::F32 {
            return shape_err(op, format!("{what} must be f32, got {:?}", self.dtype));
        }
        if self.shape != shape {
            return shape_err(
                op,
                format!("{what} has shape {:?}, expected {shape:?}", self.shape),
            );
        }
        Ok(())
    }

    pub fn expect_dtype(&self, op: &'static str, what: &str, dtype: DType) -> Result<()> {
        if self.dtype != dtype {
            return shape_err(
                op,
                format!("{what} must be {dtype:?}, got {:?}", self.dtype),
            );
        }
        Ok(())
    }
}

/// Tensors laid out in one zero-initialised buffer, each part starting `Gpu::view_align`
/// aligned, the padding between them zero: a model's parameters, their gradients or optimizer
/// moments, so that AdamW, the EMA and the gradient norm take one dispatch over `whole`
/// instead of one per tensor (padding stays zero under all three).
#[derive(Clone, Debug)]
pub struct Packed {
    /// Every element of the buffer, padding included.
    pub whole: Tensor,
    /// The tensors, as views of `whole`.
    pub parts: Vec<Tensor>,
}

impl Packed {
    pub fn zeros(shapes: &[&[usize]]) -> Result<Packed> {
        let align = (gpu().view_align() / 4) as usize;
        let mut starts = Vec::with_capacity(shapes.len());
        let mut total = 0;
        for s in shapes {
            starts.push(total);
            total += numel(s).max(1).div_ceil(align) * align;
        }
        Self::zeros_at(total.max(align), shapes, &starts)
    }

    /// A zeroed buffer of `total` elements with parts of `shapes` at element `starts`.
    fn zeros_at(total: usize, shapes: &[&[usize]], starts: &[usize]) -> Result<Packed> {
        let whole = Tensor::zeros(&[total])?;
        let parts = shapes
            .iter()
            .zip(starts)
            .map(|(s, &start)| whole.view(start, s))
            .collect::<Result<_>>()?;
        Ok(Packed { whole, parts })
    }

    /// Each part's first element within `whole`.
    fn starts(&self) -> Vec<usize> {
        let o = self.whole.offset;
        self.parts
            .iter()
            .map(|p| ((p.offset - o) / 4) as usize)
            .collect()
    }

    /// A zeroed `Packed` with the same layout (gradients, moments).
    pub fn zeros_like(&self) -> Result<Packed> {
        let shapes: Vec<&[usize]> = self.parts.iter().map(|p| p.shape()).collect();
        Self::zeros_at(self.whole.numel(), &shapes, &self.starts())
    }

    /// True when `other` has the same parts (shapes) at the same places.
    pub fn same_layout(&self, other: &Packed) -> bool {
        self.whole.numel() == other.whole.numel()
            && self.parts.len() == other.parts.len()
            && self
                .parts
                .iter()
                .zip(&other.parts)
                .all(|(a, b)| a.shape == b.shape)
            && self.starts() == other.starts()
    }

    /// `parts` as a `Packed` when they already tile one range of one buffer the way
    /// `Packed::zeros` lays tensors out (in any order): f32 views, each aligned part followed
    /// only by its padding, nothing else in the range. None otherwise (separate buffers,
    /// gaps, overlaps), so callers fall back to one dispatch per tensor.
    pub fn of(parts: &[&Tensor]) -> Option<Packed> {
        let first = parts.first()?;
        let align = (gpu().view_align() / 4) as usize;
        if parts
            .iter()
            .any(|p| p.dtype != DType::F32 || !Arc::ptr_eq(&p.buf, &first.buf))
        {
            return None;
        }
        let mut order: Vec<&Tensor> = parts.to_vec();
        order.sort_by_key(|p| p.offset);
        let base = order[0].offset;
        let mut total = 0usize;
        for p in &order {
            if p.offset != base + (total * 4) as u64 {
                return None;
            }
            total += p.numel().max(1).div_ceil(align) * align;
        }
        if base + (total * 4) as u64 > first.buf.bytes() {
            return None;
        }
        let whole = Tensor {
            buf: first.buf.clone(),
            offset: base,
            shape: vec![total],
            dtype: DType::F32,
        };
        Some(Packed {
            whole,
            parts: parts.iter().map(|&p| p.clone()).collect(),
        })
    }

    /// `parts` cut into runs of consecutive tensors that share a buffer, each with its index
    /// range in `parts` and, where the run is packed (`Packed::of`), its `Packed`: a model too
    /// big for one binding keeps its parameters in a few packed buffers.
    pub fn segments(parts: &[&Tensor]) -> Vec<(std::ops::Range<usize>, Option<Packed>)> {
        let mut out = Vec::new();
        let mut start = 0;
        for i in 1..=parts.len() {
            if i == parts.len() || !Arc::ptr_eq(&parts[i].buf, &parts[start].buf) {
                out.push((start..i, Packed::of(&parts[start..i])));
                start = i;
            }
        }
        out
    }

    /// Maximal element ranges of `whole` covering the parts where `live[i]` and the padding
    /// between them (zero, so an elementwise update leaves it zero): one dispatch per range
    /// updates every live part and no other part. A range ends where its last part ends,
    /// rounded up to a multiple of 4 elements inside `whole` (whole texels for a texture
    /// copy; parts start `view_align` aligned, so this stays in that part's padding), not
    /// after the rest of the padding, which a view of someone else's buffer may not own.
    pub fn live_ranges(&self, live: &[bool]) -> Vec<std::ops::Range<usize>> {
        let align = (gpu().view_align() / 4) as usize;
        let mut parts: Vec<(usize, usize, bool)> = self
            .starts()
            .into_iter()
            .zip(&self.parts)
            .zip(live)
            .map(|((s, p), &l)| (s, p.numel(), l))
            .collect();
        parts.sort_by_key(|p| p.0);
        let mut ranges: Vec<std::ops::Range<usize>> = Vec::new();
        for (start, n, live) in parts {
            let end = start + n;
            match ranges.last_mut() {
                // the previous live part ends in the padding just before this one
                Some(r) if live && r.end.div_ceil(align) * align == start => r.end = end,
                _ if live => ranges.push(start..end),
                _ => {}
            }
        }
        ranges.retain(|r| !r.is_empty());
        let total = self.whole.numel();
        for r in ranges.iter_mut().filter(|_| align.is_multiple_of(4)) {
            r.end = r.end.div_ceil(4).saturating_mul(4).min(total).max(r.end);
        }
        ranges
    }

    /// Copy each source into its part; `None` zeroes the part (a parameter that got no
    /// gradient this step).
    pub fn gather(&self, sources: &[Option<&Tensor>]) -> Result<()> {
        if sources.len() != self.parts.len() {
            return shape_err(
                "Packed::gather",
                format!("{} sources for {} parts", sources.len(), self.parts.len()),
            );
        }
        for (part, src) in self.parts.iter().zip(sources) {
            match src {
                Some(s) => part.copy_from(s)?,
                None => part.fill_zero(),
            }
        }
        Ok(())
    }
}
