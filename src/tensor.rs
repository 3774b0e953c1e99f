//! GPU tensors: a pooled storage buffer, a shape and an element type. Cloning shares the
//! buffer; `reshape` is a free view. Ops never write into their inputs unless their name
//! ends in `_inplace`.
use crate::device::{gpu, PooledBuffer};
use crate::error::{shape_err, Result};
use std::sync::Arc;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    F32,
    U32,
}

#[derive(Clone)]
pub struct Tensor {
    buf: Arc<PooledBuffer>,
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
    fn alloc(shape: &[usize], dtype: DType) -> Tensor {
        let bytes = (numel(shape) * 4) as u64;
        Tensor {
            buf: Arc::new(gpu().alloc(bytes)),
            shape: shape.to_vec(),
            dtype,
        }
    }

    /// Uninitialised f32 tensor (from the pool): for outputs a kernel writes completely.
    pub fn empty(shape: &[usize]) -> Tensor {
        Self::alloc(shape, DType::F32)
    }

    /// Uninitialised u32 tensor (indices, flags, winners) without an upload.
    pub fn empty_u32(shape: &[usize]) -> Tensor {
        Self::alloc(shape, DType::U32)
    }

    pub fn zeros(shape: &[usize]) -> Tensor {
        let t = Self::empty(shape);
        t.fill_zero();
        t
    }

    /// Zero the whole buffer, ordered with recorded dispatches.
    pub fn fill_zero(&self) {
        let b = self.buffer().clone();
        gpu().record(move |enc| enc.clear_buffer(&b, 0, None));
    }

    pub fn from_slice(data: &[f32], shape: &[usize]) -> Result<Tensor> {
        if data.len() != numel(shape) {
            return shape_err(
                "Tensor::from_slice",
                format!("{} values for shape {shape:?}", data.len()),
            );
        }
        let t = Self::empty(shape);
        t.write(data)?;
        Ok(t)
    }

    pub fn from_u32(data: &[u32], shape: &[usize]) -> Result<Tensor> {
        if data.len() != numel(shape) {
            return shape_err(
                "Tensor::from_u32",
                format!("{} values for shape {shape:?}", data.len()),
            );
        }
        let t = Self::alloc(shape, DType::U32);
        gpu().write(t.buffer(), 0, bytemuck::cast_slice(data));
        Ok(t)
    }

    /// Overwrite the contents (same number of elements).
    pub fn write(&self, data: &[f32]) -> Result<()> {
        if data.len() != self.numel() {
            return shape_err(
                "Tensor::write",
                format!("{} values into {:?}", data.len(), self.shape),
            );
        }
        if !data.is_empty() {
            gpu().write(self.buffer(), 0, bytemuck::cast_slice(data));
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
        bytemuck::cast_slice(&gpu().read(self.buffer(), (self.numel() * 4) as u64)).to_vec()
    }

    pub fn to_u32(&self) -> Vec<u32> {
        assert_eq!(self.dtype, DType::U32);
        bytemuck::cast_slice(&gpu().read(self.buffer(), (self.numel() * 4) as u64)).to_vec()
    }

    /// First element, read back (for logged scalars).
    pub fn item(&self) -> f32 {
        bytemuck::cast_slice::<u8, f32>(&gpu().read(self.buffer(), 4))[0]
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
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buf.buffer()
    }
    /// True when both share one buffer.
    pub fn same_storage(&self, other: &Tensor) -> bool {
        Arc::ptr_eq(&self.buf, &other.buf)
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
