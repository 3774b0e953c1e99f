//! A linear layer's fused forms: bias + GELU, LayerScale + residual, and the input gradient
//! with the LayerScale and GELU' folded in. One matmul kernel with an epilogue where the vec4
//! matmul applies, else the plain matmul followed by the `tokens` and `elementwise` kernels
//! (the same f32 arithmetic); the epilogues live in shaders/matmul.wgsl.
use super::matmul::{matmul, matmul_spec, product, stored, Epi, Fused, MatmulSpec, Product};
use crate::error::shape_err;
use crate::tensor::Tensor;
use crate::Result;

/// Checks of a linear layer's x [rows, in] against W [out, in]: (rows, in, out).
fn linear_dims(op: &'static str, x: &Tensor, w: &Tensor) -> Result<(usize, usize, usize)> {
    match (x.shape(), w.shape()) {
        (&[rows, inp], &[out, win]) if inp == win => Ok((rows, inp, out)),
        (xs, ws) => shape_err(
            op,
            format!("x {xs:?} must be [rows, in] and the weight [out, in], got {ws:?}"),
        ),
    }
}

/// The product x W^T (+ bias) into a fresh `c`, or dY W with `trans_b` false, with `fused`.
fn fused_product(
    x: &Tensor,
    w: &Tensor,
    trans_b: bool,
    bias: Option<&Tensor>,
    c: &Tensor,
    fused: Fused,
) -> Result<bool> {
    let (_, av) = stored("matmul", "A", x, None)?;
    let (_, bv) = stored("matmul", "B", w, None)?;
    let (_, cv) = stored("matmul", "C", c, None)?;
    product(&Product {
        a: x,
        av,
        b: w,
        bv,
        c,
        cv,
        batch: 1,
        heads: 1,
        trans_a: false,
        trans_b,
        bias,
        accumulate: false,
        a_tex: None,
        b_tex: None,
        fused,
    })
}

/// A linear layer with GELU: gelu(x W^T + b) for x [rows, in], W [out, in], and with
/// `keep_pre` the pre-activation x W^T + b as well (what GELU's backward reads). One kernel
/// (the GELU in the matmul's epilogue) where the vec4 matmul applies, else the matmul and
/// `elementwise::gelu`: the same f32 arithmetic.
pub fn linear_gelu(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    keep_pre: bool,
) -> Result<(Tensor, Option<Tensor>)> {
    let (rows, _, out) = linear_dims("linear_gelu", x, w)?;
    if let Some(b) = bias {
        b.expect("linear_gelu", "bias", &[out])?;
    }
    let y = Tensor::empty(&[rows, out])?;
    let pre = keep_pre.then(|| Tensor::empty(&[rows, out])).transpose()?;
    let epi = Epi::Gelu { pre: pre.as_ref() };
    if fused_product(x, w, true, bias, &y, Fused { epi, kscale: None })? {
        return Ok((y, pre));
    }
    let u = matmul_spec(
        x,
        w,
        MatmulSpec {
            trans_b: true,
            bias,
            ..Default::default()
        },
    )?;
    let y = super::elementwise::gelu(&u)?;
    Ok((y, keep_pre.then_some(u)))
}

/// A linear layer into a residual stream through a LayerScale: residual + gamma * (x W^T + b)
/// for x [rows, in], W [out, in], gamma [out], residual [rows, out]. One kernel where the
/// vec4 matmul applies, else the matmul, `tokens::layer_scale` and `elementwise::add`.
pub fn linear_scale_residual(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    gamma: &Tensor,
    residual: &Tensor,
) -> Result<Tensor> {
    const OP: &str = "linear_scale_residual";
    let (rows, _, out) = linear_dims(OP, x, w)?;
    if let Some(b) = bias {
        b.expect(OP, "bias", &[out])?;
    }
    gamma.expect(OP, "gamma", &[out])?;
    residual.expect(OP, "residual", &[rows, out])?;
    let y = Tensor::empty(&[rows, out])?;
    let epi = Epi::ScaleResidual { gamma, residual };
    if fused_product(x, w, true, bias, &y, Fused { epi, kscale: None })? {
        return Ok(y);
    }
    let h = matmul_spec(
        x,
        w,
        MatmulSpec {
            trans_b: true,
            bias,
            ..Default::default()
        },
    )?;
    super::elementwise::add(residual, &super::tokens::layer_scale(&h, gamma)?)
}

/// The input gradient of a linear layer, dX = (dY diag(kscale)) W for dY [rows, out] and
/// W [out, in] (a LayerScale after the layer folded in), times gelu'(u) when the layer's
/// input was gelu(u) (u [rows, in]): one kernel where the vec4 matmul applies, else
/// `tokens::layer_scale`, the matmul and `elementwise::gelu_backward`.
pub fn linear_input_grad(
    dy: &Tensor,
    w: &Tensor,
    kscale: Option<&Tensor>,
    gelu_of: Option<&Tensor>,
) -> Result<Tensor> {
    const OP: &str = "linear_input_grad";
    let (rows, out, inp) = match (dy.shape(), w.shape()) {
        (&[rows, o], &[wo, i]) if o == wo => (rows, o, i),
        (ds, ws) => {
            return shape_err(
                OP,
                format!("dy {ds:?} must be [rows, out] and the weight [out, in], got {ws:?}"),
            )
        }
    };
    if let Some(s) = kscale {
        s.expect(OP, "kscale", &[out])?;
    }
    if let Some(u) = gelu_of {
        u.expect(OP, "gelu input", &[rows, inp])?;
    }
    let dx = Tensor::empty(&[rows, inp])?;
    let epi = gelu_of.map_or(Epi::None, |u| Epi::GeluGrad { u });
    if fused_product(dy, w, false, None, &dx, Fused { epi, kscale })? {
        return Ok(dx);
    }
    let scaled = kscale
        .map(|s| super::tokens::layer_scale(dy, s))
        .transpose()?;
    let dx = matmul(scaled.as_ref().unwrap_or(dy), w, false, false)?;
    match gelu_of {
        Some(u) => super::elementwise::gelu_backward(u, &dx),
        None => Ok(dx),
    }
}
