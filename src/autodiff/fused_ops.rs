//! Fused ops of the pre-norm residual block (the ViT's), one tape entry each, with the
//! kernels' fused epilogues (kernels::matmul): a linear layer into the residual stream through
//! a LayerScale, and the whole MLP branch. The numbers are those of the composed ops
//! (`linear`, `gelu`, `layer_scale`, `add`); the forward writes no intermediate the backward
//! does not read (the GELU's pre-activation only when a gradient will flow, its output only
//! when fc2's weight trains), and with frozen weights the backward's input gradient is one
//! fused kernel per product (LayerScale folded into the product, GELU's derivative in its
//! epilogue). A trainable LayerScale falls back to the composed ops.
use super::{Graph, Var};
use crate::kernels::linear::{linear_gelu, linear_input_grad, linear_scale_residual};
use crate::kernels::matmul;
use crate::kernels::tokens as tk;
use crate::tensor::Tensor;
use crate::Result;

/// A linear layer's weight and optional bias.
pub struct LinearVars<'a> {
    pub w: &'a Var,
    pub b: Option<&'a Var>,
}

/// x [.., in] as rows [rows, in] and the output shape [.., out].
fn rows_of(x: &Var, w: &Var) -> Result<(Tensor, Vec<usize>)> {
    let [out, inp] = *w.shape() else {
        return crate::error::shape_err(
            "linear",
            format!("weight must be (out, in), got {:?}", w.shape()),
        );
    };
    if x.value.last_dim() != inp {
        return crate::error::shape_err(
            "linear",
            format!(
                "input {:?} does not end in the weight's in-size {inp} (weight {:?})",
                x.shape(),
                w.shape()
            ),
        );
    }
    let mut shape = x.shape().to_vec();
    *shape.last_mut().expect("rank >= 1") = out;
    Ok((x.value.reshape(&[x.value.rows(), inp])?, shape))
}

/// dW = dY^T X and db = column sums of dY, each when asked for.
fn weight_grads(
    dy: &Tensor,
    x: &Tensor,
    need_w: bool,
    need_b: bool,
) -> Result<(Option<Tensor>, Option<Tensor>)> {
    let dw = need_w
        .then(|| matmul::matmul(dy, x, true, false))
        .transpose()?;
    let db = need_b
        .then(|| matmul::bias_backward(dy, None))
        .transpose()?;
    Ok((dw, db))
}

impl Graph {
    /// residual + gamma * (x W^T + b): a linear layer (the attention's projection) into the
    /// residual stream through a LayerScale; one kernel forward.
    pub fn linear_scale_residual(
        &self,
        x: &Var,
        lin: LinearVars,
        gamma: &Var,
        residual: &Var,
    ) -> Result<Var> {
        if gamma.requires_grad {
            let h = self.linear(x, lin.w, lin.b)?;
            return self.add(residual, &self.layer_scale(&h, gamma)?);
        }
        let (x2, shape) = rows_of(x, lin.w)?;
        let out = *shape.last().expect("rank >= 1");
        if residual.shape() != shape.as_slice() {
            return crate::error::shape_err(
                "linear_scale_residual",
                format!("residual {:?} for an output {shape:?}", residual.shape()),
            );
        }
        let r2 = residual.value.reshape(&[x2.rows(), out])?;
        let y = linear_scale_residual(
            &x2,
            &lin.w.value,
            lin.b.map(|b| &b.value),
            &gamma.value,
            &r2,
        )?
        .reshape(&shape)?;
        let (wv, gv, x_shape) = (lin.w.value.clone(), gamma.value.clone(), x.shape().to_vec());
        let has_bias = lin.b.is_some();
        let mut inputs = vec![x, lin.w];
        inputs.extend(lin.b);
        inputs.extend([gamma, residual]);
        Ok(self.record(
            y,
            &inputs,
            Box::new(move |dy, need| {
                let dy2 = dy.reshape(&[x2.rows(), out])?;
                let (need_w, need_b) = (need[1], has_bias && need[2]);
                let (dx, dw, db) = if need_w || need_b {
                    // the weights train: the scaled gradient is needed on its own
                    let d_pre = tk::layer_scale(&dy2, &gv)?;
                    let (dw, db) = weight_grads(&d_pre, &x2, need_w, need_b)?;
                    let dx = need[0]
                        .then(|| matmul::matmul(&d_pre, &wv, false, false))
                        .transpose()?;
                    (dx, dw, db)
                } else {
                    let dx = need[0]
                        .then(|| linear_input_grad(&dy2, &wv, Some(&gv), None))
                        .transpose()?;
                    (dx, None, None)
                };
                assemble(dx, &x_shape, dw, db, has_bias, dy)
            }),
        ))
    }

    /// residual + gamma * (gelu(x W1^T + b1) W2^T + b2): a transformer MLP branch (timm's
    /// `mlp.fc1`, GELU, `mlp.fc2`, LayerScale) into the residual stream; two kernels forward.
    pub fn mlp_scale_residual(
        &self,
        x: &Var,
        fc1: LinearVars,
        fc2: LinearVars,
        gamma: &Var,
        residual: &Var,
    ) -> Result<Var> {
        if gamma.requires_grad {
            let h = self.linear(x, fc1.w, fc1.b)?;
            let h = self.linear(&self.gelu(&h)?, fc2.w, fc2.b)?;
            return self.add(residual, &self.layer_scale(&h, gamma)?);
        }
        let (x2, hidden_shape) = rows_of(x, fc1.w)?;
        let hidden = *hidden_shape.last().expect("rank >= 1");
        let [out, h2] = *fc2.w.shape() else {
            return crate::error::shape_err(
                "mlp",
                format!("fc2 weight must be (out, in), got {:?}", fc2.w.shape()),
            );
        };
        if h2 != hidden {
            return crate::error::shape_err(
                "mlp",
                format!(
                    "fc1 weight {:?} and fc2 weight {:?} do not chain",
                    fc1.w.shape(),
                    fc2.w.shape()
                ),
            );
        }
        let mut shape = x.shape().to_vec();
        *shape.last_mut().expect("rank >= 1") = out;
        if residual.shape() != shape.as_slice() {
            return crate::error::shape_err(
                "mlp",
                format!("residual {:?} for an output {shape:?}", residual.shape()),
            );
        }
        let rows = x2.rows();
        let grads = [x, fc1.w, fc2.w].iter().any(|v| v.requires_grad)
            || fc1.b.is_some_and(|b| b.requires_grad)
            || fc2.b.is_some_and(|b| b.requires_grad);
        // the pre-activation is GELU's backward input; the activation fc2's weight gradient's
        let (a, u) = linear_gelu(&x2, &fc1.w.value, fc1.b.map(|b| &b.value), grads)?;
        let r2 = residual.value.reshape(&[rows, out])?;
        let y =
            linear_scale_residual(&a, &fc2.w.value, fc2.b.map(|b| &b.value), &gamma.value, &r2)?
                .reshape(&shape)?;
        let fc2_trains = fc2.w.requires_grad || fc2.b.is_some_and(|b| b.requires_grad);
        let a = fc2_trains.then_some(a);
        let (w1, w2, gv) = (
            fc1.w.value.clone(),
            fc2.w.value.clone(),
            gamma.value.clone(),
        );
        let x_shape = x.shape().to_vec();
        let (b1, b2) = (fc1.b.is_some(), fc2.b.is_some());
        let mut inputs = mlp_inputs(x, &fc1, &fc2);
        inputs.extend([gamma, residual]);
        Ok(self.record(
            y,
            &inputs,
            Box::new(move |dy, need| {
                let u = u.expect("kept when a gradient flows");
                let dy2 = dy.reshape(&[rows, out])?;
                let i_w2 = 2 + b1 as usize;
                let (need_w2, need_b2) = (need[i_w2], b2 && need[i_w2 + 1]);
                // dU = (dY diag(gamma) W2) * gelu'(U): one fused kernel unless fc2 trains
                let (du, dw2, db2) = if need_w2 || need_b2 {
                    let d_pre = tk::layer_scale(&dy2, &gv)?;
                    let act = a.as_ref().expect("kept when fc2 trains");
                    let (dw2, db2) = weight_grads(&d_pre, act, need_w2, need_b2)?;
                    (linear_input_grad(&d_pre, &w2, None, Some(&u))?, dw2, db2)
                } else {
                    (
                        linear_input_grad(&dy2, &w2, Some(&gv), Some(&u))?,
                        None,
                        None,
                    )
                };
                let fc1 = Fc1 {
                    x2: &x2,
                    w1: &w1,
                    x_shape: &x_shape,
                    b1,
                };
                let mut out = fc1.grads(&du, need, (dw2, db2), b2)?;
                out.push(None); // gamma: frozen here
                out.push(Some(dy.clone())); // the residual
                Ok(out)
            }),
        ))
    }
}

impl Graph {
    /// gelu(x W1^T + b1) W2^T + b2: a plain GELU MLP (the planner's and the reconstruction
    /// decoder's), any of it trainable. The bits of the composed `linear`, `gelu`, `linear`:
    /// GELU in fc1's epilogue forward, GELU's derivative in the epilogue of fc2's input
    /// gradient backward (two elementwise kernels and their tensors fewer).
    pub fn mlp_gelu(&self, x: &Var, fc1: LinearVars, fc2: LinearVars) -> Result<Var> {
        let (x2, _) = rows_of(x, fc1.w)?;
        let hidden = fc1.w.shape()[0];
        let (a_in, shape) = (x2.rows(), {
            let mut s = x.shape().to_vec();
            *s.last_mut().expect("rank >= 1") = fc2.w.shape()[0];
            s
        });
        if fc2.w.shape().get(1) != Some(&hidden) {
            return crate::error::shape_err(
                "mlp_gelu",
                format!(
                    "fc1 weight {:?} and fc2 weight {:?} do not chain",
                    fc1.w.shape(),
                    fc2.w.shape()
                ),
            );
        }
        let vars = [Some(x), Some(fc1.w), fc1.b, Some(fc2.w), fc2.b];
        let grads = vars.iter().flatten().any(|v| v.requires_grad);
        let (a, u) = linear_gelu(&x2, &fc1.w.value, fc1.b.map(|b| &b.value), grads)?;
        let out = shape[shape.len() - 1];
        let y = matmul::matmul_spec(
            &a,
            &fc2.w.value,
            matmul::MatmulSpec {
                trans_b: true,
                bias: fc2.b.map(|b| &b.value),
                ..Default::default()
            },
        )?
        .reshape(&shape)?;
        let (w1, w2) = (fc1.w.value.clone(), fc2.w.value.clone());
        let x_shape = x.shape().to_vec();
        let (b1, b2) = (fc1.b.is_some(), fc2.b.is_some());
        let inputs = mlp_inputs(x, &fc1, &fc2);
        Ok(self.record(
            y,
            &inputs,
            Box::new(move |dy, need| {
                let u = u.as_ref().expect("kept when a gradient flows");
                let dy2 = dy.reshape(&[a_in, out])?;
                let i_w2 = 2 + b1 as usize;
                let (need_w2, need_b2) = (need[i_w2], b2 && need[i_w2 + 1]);
                let (dw2, db2) = weight_grads(&dy2, &a, need_w2, need_b2)?;
                let du = linear_input_grad(&dy2, &w2, None, Some(u))?;
                let fc1 = Fc1 {
                    x2: &x2,
                    w1: &w1,
                    x_shape: &x_shape,
                    b1,
                };
                fc1.grads(&du, need, (dw2, db2), b2)
            }),
        ))
    }
}

/// An MLP op's inputs in its tape order: x, fc1's weight and bias, fc2's weight and bias.
fn mlp_inputs<'a>(x: &'a Var, fc1: &LinearVars<'a>, fc2: &LinearVars<'a>) -> Vec<&'a Var> {
    let mut inputs = vec![x, fc1.w];
    inputs.extend(fc1.b);
    inputs.push(fc2.w);
    inputs.extend(fc2.b);
    inputs
}

/// What an MLP op's backward keeps of its first layer: its input rows, weight, the input's
/// shape and whether it has a bias.
struct Fc1<'a> {
    x2: &'a Tensor,
    w1: &'a Tensor,
    x_shape: &'a [usize],
    b1: bool,
}

impl Fc1<'_> {
    /// From the pre-activation's gradient `du`: [dx, dw1, (db1), dw2, (db2)] as `need` asks,
    /// with fc2's gradients as given.
    fn grads(
        &self,
        du: &Tensor,
        need: &[bool],
        (dw2, db2): (Option<Tensor>, Option<Tensor>),
        b2: bool,
    ) -> Result<Vec<Option<Tensor>>> {
        let (dw1, db1) = weight_grads(du, self.x2, need[1], self.b1 && need[2])?;
        let dx = need[0]
            .then(|| matmul::matmul(du, self.w1, false, false))
            .transpose()?
            .map(|d| d.reshape(self.x_shape))
            .transpose()?;
        let mut out = vec![dx, dw1];
        if self.b1 {
            out.push(db1);
        }
        out.push(dw2);
        if b2 {
            out.push(db2);
        }
        Ok(out)
    }
}

/// [dx, dw, (db), dgamma = None, dresidual = dy] for `linear_scale_residual`.
fn assemble(
    dx: Option<Tensor>,
    x_shape: &[usize],
    dw: Option<Tensor>,
    db: Option<Tensor>,
    has_bias: bool,
    dy: &Tensor,
) -> Result<Vec<Option<Tensor>>> {
    let mut out = vec![dx.map(|d| d.reshape(x_shape)).transpose()?, dw];
    if has_bias {
        out.push(db);
    }
    out.push(None);
    out.push(Some(dy.clone()));
    Ok(out)
}
