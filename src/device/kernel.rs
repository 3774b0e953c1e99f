//! Kernels as the host names them: a WGSL entry point with its bindings (`kernel!`), the
//! resources bound at dispatch, the parameter block, the source a set of defines compiles
//! to, and one variant (kernel + defines) of the shader-variant list.
/// How a kernel's storage binding is used (binding 0 is always the uniform parameters).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    Read,
    ReadWrite,
    /// A read-only `texture_storage_2d<rgba32float, read>` read with `textureLoad` (on
    /// llvmpipe an image load costs a fraction of a storage-buffer load).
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
    /// Every invocation reads the elements it writes before it writes them and reads no
    /// element another writes: its texture inputs may alias its read-write bindings
    /// (`device::alias`) with no copy. `kernel!(.., in_place)`.
    pub in_place: bool,
}

/// Declare a kernel of a WGSL file under `shaders/`:
/// `kernel!(GELU_FWD, "elementwise", "gelu_forward", [Read, ReadWrite])`.
#[macro_export]
macro_rules! kernel {
    ($name:ident, $family:literal, $entry:literal, [$($acc:ident),*]) => {
        $crate::kernel!(@make $name, $family, $entry, [$($acc),*], false);
    };
    ($name:ident, $family:literal, $entry:literal, [$($acc:ident),*], in_place) => {
        $crate::kernel!(@make $name, $family, $entry, [$($acc),*], true);
    };
    (@make $name:ident, $family:literal, $entry:literal, [$($acc:ident),*], $in_place:expr) => {
        pub static $name: $crate::device::Kernel = $crate::device::Kernel {
            family: $family,
            source: include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders/", $family, ".wgsl")),
            entry: $entry,
            bindings: &[$($crate::device::Access::$acc),*],
            in_place: $in_place,
        };
    };
}

/// Dispatch parameters: up to 32 four-byte words, read in WGSL as a struct of u32/f32.
#[derive(Clone, Default)]
pub struct Params {
    pub(super) words: Vec<u32>,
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

/// One kernel and the defines of one pipeline of it.
#[derive(Clone)]
pub struct Variant {
    pub kernel: &'static Kernel,
    pub defines: Vec<(&'static str, u32)>,
}

impl Variant {
    pub fn new(kernel: &'static Kernel, defines: Vec<(&'static str, u32)>) -> Self {
        Variant { kernel, defines }
    }

    /// The WGSL the device compiles for it (`device::shader_source`).
    pub fn source(&self) -> Result<String, String> {
        shader_source(self.kernel, &self.defines)
    }

    /// "family.entry NAME=V;..." (the pipeline cache's key).
    pub fn name(&self) -> String {
        let defs: String = self
            .defines
            .iter()
            .map(|(n, v)| format!("{n}={v};"))
            .collect();
        format!("{}.{} {defs}", self.kernel.family, self.kernel.entry)
    }
}
