//! Patch embedding (timm PatchEmbed + flatten): Conv2d with kernel = stride = P, no padding,
//! as im2col then one matmul against the flattened [D, C*P*P] weight. Images [B, C, H, W]
//! (H, W multiples of P) -> tokens [B, Hp*Wp, D] in row-major patch order. Plus image
//! normalisation (RGB HWC -> normalised CHW) for the ViT input.
use super::launch_1d;
use crate::device::Params;
use crate::error::shape_err;
use crate::kernel;
use crate::kernels::matmul::{bias_backward, matmul, matmul_spec, MatmulSpec};
use crate::tensor::{DType, Tensor};
use crate::Result;

kernel!(IM2COL, "patch_embed", "im2col", [Input, ReadWrite]);
kernel!(COL2IM, "patch_embed", "col2im", [Input, ReadWrite]);
kernel!(NORMALIZE, "patch_embed", "normalize_hwc", [Read, ReadWrite]);
kernel!(
    NORMALIZE_COLS,
    "patch_embed",
    "normalize_im2col",
    [Input, ReadWrite]
);
kernel!(
    NORMALIZE_COLS_QUADS,
    "patch_embed",
    "normalize_im2col_quads",
    [Input, ReadWrite]
);

/// Geometry of one patch embedding: images [b, c, h, w], patch p.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Geometry {
    b: usize,
    c: usize,
    h: usize,
    w: usize,
    p: usize,
}

impl Geometry {
    fn of(op: &'static str, images: &[usize], p: usize) -> Result<Geometry> {
        let [b, c, h, w] = *images else {
            return shape_err(op, format!("images must be [B, C, H, W], got {images:?}"));
        };
        if p == 0 || h % p != 0 || w % p != 0 {
            return shape_err(
                op,
                format!("images {images:?}: H and W must be multiples of the patch size {p}"),
            );
        }
        Ok(Geometry { b, c, h, w, p })
    }
    fn patches(&self) -> usize {
        (self.h / self.p) * (self.w / self.p)
    }
    /// cols shape [B * Hp * Wp, C * P * P].
    fn cols(&self) -> [usize; 2] {
        [self.b * self.patches(), self.c * self.p * self.p]
    }
    fn params(&self) -> Params {
        let n = self.b * self.c * self.h * self.w;
        Params::new().u(n).u(self.c).u(self.h).u(self.w).u(self.p)
    }
}

/// (D, C, P) of a conv weight [D, C, P, P].
fn weight_dims(op: &'static str, weight: &Tensor) -> Result<(usize, usize, usize)> {
    weight.expect_dtype(op, "weight", DType::F32)?;
    match *weight.shape() {
        [d, c, p, q] if p == q => Ok((d, c, p)),
        ref s => shape_err(op, format!("weight must be [D, C, P, P], got {s:?}")),
    }
}

/// Patches of images [B, C, H, W] as rows: [B * Hp * Wp, C * P * P], columns in (c, ky, kx)
/// order.
pub fn im2col(images: &Tensor, p: usize) -> Result<Tensor> {
    images.expect_dtype("im2col", "images", DType::F32)?;
    let g = Geometry::of("im2col", images.shape(), p)?;
    let cols = Tensor::empty(&g.cols())?;
    launch_1d(&IM2COL, images.numel(), g.params(), &[images, &cols]);
    Ok(cols)
}

/// Inverse of `im2col` (patches do not overlap): cols -> images of `image_shape`.
pub fn col2im(cols: &Tensor, image_shape: &[usize], p: usize) -> Result<Tensor> {
    let g = Geometry::of("col2im", image_shape, p)?;
    cols.expect("col2im", "cols", &g.cols())?;
    let images = Tensor::empty(image_shape)?;
    launch_1d(&COL2IM, images.numel(), g.params(), &[cols, &images]);
    Ok(images)
}

/// (D, C, P, image geometry) after checking that images and weight go together.
fn check_operands(
    op: &'static str,
    images: &Tensor,
    weight: &Tensor,
) -> Result<(usize, usize, usize, Geometry)> {
    let (d, c, p) = weight_dims(op, weight)?;
    images.expect_dtype(op, "images", DType::F32)?;
    let g = Geometry::of(op, images.shape(), p)?;
    if g.c != c {
        return shape_err(
            op,
            format!(
                "images {:?} have {} channels, weight {:?} expects {c}",
                images.shape(),
                g.c,
                weight.shape()
            ),
        );
    }
    Ok((d, c, p, g))
}

/// tokens [B, Hp*Wp, D] = conv(images [B, C, H, W], weight [D, C, P, P]) + bias [D].
pub fn patch_embed(images: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    const OP: &str = "patch_embed";
    let (d, c, p, g) = check_operands(OP, images, weight)?;
    let cols = im2col(images, p)?;
    let w2 = weight.reshape(&[d, c * p * p])?;
    let spec = MatmulSpec {
        trans_b: true,
        bias,
        ..Default::default()
    };
    matmul_spec(&cols, &w2, spec)?.reshape(&[g.b, g.patches(), d])
}

/// Gradients of `patch_embed`.
pub struct PatchEmbedGrads {
    /// [D, C, P, P]
    pub dweight: Tensor,
    /// [D]
    pub dbias: Tensor,
    /// [B, C, H, W], when asked for (the input images rarely need one).
    pub dimages: Option<Tensor>,
}

/// Backward of `patch_embed` from the saved images and weight: dweight = dY^T cols,
/// dbias = column sums of dY, dimages = col2im(dY W).
pub fn patch_embed_backward(
    images: &Tensor,
    weight: &Tensor,
    dtokens: &Tensor,
    want_dimages: bool,
) -> Result<PatchEmbedGrads> {
    const OP: &str = "patch_embed_backward";
    let (d, c, p, g) = check_operands(OP, images, weight)?;
    dtokens.expect(OP, "dtokens", &[g.b, g.patches(), d])?;
    let dy = dtokens.reshape(&[g.b * g.patches(), d])?;
    let cols = im2col(images, p)?;
    let dweight = matmul(&dy, &cols, true, false)?.reshape(weight.shape())?;
    let dbias = bias_backward(&dy, None)?;
    let dimages = if want_dimages {
        let w2 = weight.reshape(&[d, c * p * p])?;
        Some(col2im(&matmul(&dy, &w2, false, false)?, images.shape(), p)?)
    } else {
        None
    };
    Ok(PatchEmbedGrads {
        dweight,
        dbias,
        dimages,
    })
}

/// Per-channel input normalisation: x' = (x - mean) / std on RGB values in [0, 1].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImageNorm {
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

/// The ImageNet statistics DINOv2 was trained with.
pub const IMAGENET: ImageNorm = ImageNorm {
    mean: [0.485, 0.456, 0.406],
    std: [0.229, 0.224, 0.225],
};

/// `layout`: 0 f32 HWC, 1 u8 HWC (four bytes per word), 2 f32 CHW.
fn normalize(
    raw: &Tensor,
    b: usize,
    h: usize,
    w: usize,
    layout: usize,
    norm: &ImageNorm,
) -> Result<Tensor> {
    let out = Tensor::empty(&[b, 3, h, w])?;
    let n = out.numel();
    let mut params = Params::new().u(n).u(h).u(w).u(layout);
    for v in norm.mean.iter().chain(&norm.std) {
        params = params.f(*v);
    }
    launch_1d(&NORMALIZE, n, params, &[raw, &out]);
    Ok(out)
}

/// Upload `b` RGB u8 images stored HWC (`bytes` = b * h * w * 3, as decoded by the `image`
/// crate) and normalise them to f32 [B, 3, H, W]: (v / 255 - mean) / std.
pub fn normalize_u8_hwc(
    bytes: &[u8],
    b: usize,
    h: usize,
    w: usize,
    norm: &ImageNorm,
) -> Result<Tensor> {
    let n = b * h * w * 3;
    if bytes.len() != n {
        return shape_err(
            "normalize_u8_hwc",
            format!(
                "{} bytes for {b} RGB images of {h}x{w} (expected {n})",
                bytes.len()
            ),
        );
    }
    // Four bytes per u32 word, little-endian, so byte s is (word[s / 4] >> 8 (s % 4)) & 255.
    let words: Vec<u32> = bytes
        .chunks(4)
        .map(|c| {
            let mut w = [0u8; 4];
            w[..c.len()].copy_from_slice(c);
            u32::from_le_bytes(w)
        })
        .collect();
    let len = words.len();
    let raw = Tensor::from_u32(&words, &[len])?;
    normalize(&raw, b, h, w, 1, norm)
}

/// Normalise f32 RGB images [B, H, W, 3] with values in [0, 1] to [B, 3, H, W].
pub fn normalize_hwc(x: &Tensor, norm: &ImageNorm) -> Result<Tensor> {
    const OP: &str = "normalize_hwc";
    x.expect_dtype(OP, "images", DType::F32)?;
    match *x.shape() {
        [b, h, w, 3] => normalize(x, b, h, w, 0, norm),
        ref s => shape_err(OP, format!("images must be [B, H, W, 3], got {s:?}")),
    }
}

/// `im2col(normalize_chw(images, norm), p)` in one pass: the normalised patches of f32 RGB
/// images [B, 3, H, W] in [0, 1] as rows [B * Hp * Wp, 3 * P * P] (the same numbers).
pub fn normalize_im2col(images: &Tensor, p: usize, norm: &ImageNorm) -> Result<Tensor> {
    const OP: &str = "normalize_im2col";
    images.expect_dtype(OP, "images", DType::F32)?;
    let g = Geometry::of(OP, images.shape(), p)?;
    if g.c != 3 {
        return shape_err(
            OP,
            format!("images must be [B, 3, H, W], got {:?}", images.shape()),
        );
    }
    let cols = Tensor::empty(&g.cols())?;
    let mut params = g.params();
    for v in norm.mean.iter().chain(&norm.std) {
        params = params.f(*v);
    }
    let kernel =
        match p.is_multiple_of(4) && g.w.is_multiple_of(4) && images.numel().is_multiple_of(4) {
            true => &NORMALIZE_COLS_QUADS,
            false => &NORMALIZE_COLS,
        };
    super::launch_quads(kernel, images.numel(), params, &[images, &cols]);
    Ok(cols)
}

/// Normalise f32 RGB images [B, 3, H, W] with values in [0, 1] (the model's input) in CHW.
pub fn normalize_chw(x: &Tensor, norm: &ImageNorm) -> Result<Tensor> {
    const OP: &str = "normalize_chw";
    x.expect_dtype(OP, "images", DType::F32)?;
    match *x.shape() {
        [b, 3, h, w] => normalize(x, b, h, w, 2, norm),
        ref s => shape_err(OP, format!("images must be [B, 3, H, W], got {s:?}")),
    }
}
