//! Differentiable ops on a `Graph`: each calls the forward kernel wrapper and records a
//! closure that calls the matching backward wrappers.
use super::{Graph, Var};
use crate::kernels::matmul::{self, MatmulSpec};
use crate::kernels::{elementwise as ew, layernorm as ln, reduce};
use crate::tensor::Tensor;
use crate::Result;

/// A low-rank adapter on output columns `col..col + B.rows` of a linear layer: adds x A^T B^T.
pub struct LoraAdapter<'a> {
    /// [rank, in]
    pub a: &'a Var,
    /// [out_cols, rank]
    pub b: &'a Var,
    pub col: usize,
}

/// The gradient of a rank-2 operand that a rank-3 product broadcast: `g` [B, R, C] summed
/// over B to `shape` [R, C]; any other gradient is returned as it is.
fn sum_to_shape(g: Tensor, shape: &[usize]) -> Result<Tensor> {
    match (g.shape(), shape) {
        ([b, r, c], [r2, c2]) if (r, c) == (r2, c2) => {
            let (b, r, c) = (*b, *r, *c);
            reduce::sum_cols(&g.reshape(&[b, r * c])?)?.reshape(&[r, c])
        }
        _ => Ok(g),
    }
}

impl Graph {
    /// op(a) op(b) for rank-2 or rank-3 operands; a rank-2 operand is shared across the
    /// other's batch, and its gradient is summed over that batch.
    pub fn matmul(&self, a: &Var, b: &Var, ta: bool, tb: bool) -> Result<Var> {
        let y = matmul::matmul(&a.value, &b.value, ta, tb)?;
        let (av, bv) = (a.value.clone(), b.value.clone());
        Ok(self.record(
            y,
            &[a, b],
            Box::new(move |dy, need| {
                let (da, db) = matmul::matmul_backward_needed(&av, &bv, ta, tb, dy, need)?;
                Ok(vec![
                    da.map(|d| sum_to_shape(d, av.shape())).transpose()?,
                    db.map(|d| sum_to_shape(d, bv.shape())).transpose()?,
                ])
            }),
        ))
    }

    /// y = x W^T + b over the last axis of x; W is (out, in) as in PyTorch.
    pub fn linear(&self, x: &Var, w: &Var, b: Option<&Var>) -> Result<Var> {
        self.linear_lora(x, w, b, &[])
    }

    /// y = x W^T + b + sum over adapters of (x A^T) B^T written into the adapter's columns,
    /// computed as x (W + sum B A placed at the adapter's rows)^T: the same function, one
    /// product over x. The frozen base W gets no gradient work when it does not require one.
    pub fn linear_lora(
        &self,
        x: &Var,
        w: &Var,
        b: Option<&Var>,
        adapters: &[LoraAdapter],
    ) -> Result<Var> {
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
        let rows = x.value.rows();
        let x2 = x.value.reshape(&[rows, inp])?;
        for ad in adapters {
            let [r, ain] = *ad.a.shape() else {
                return crate::error::shape_err(
                    "linear_lora",
                    format!("A must be (rank, in), got {:?}", ad.a.shape()),
                );
            };
            let [bout, br] = *ad.b.shape() else {
                return crate::error::shape_err(
                    "linear_lora",
                    format!("B must be (out, rank), got {:?}", ad.b.shape()),
                );
            };
            if ain != inp || br != r || ad.col + bout > out {
                return crate::error::shape_err(
                    "linear_lora",
                    format!(
                        "A {:?}, B {:?} at column {} do not fit weight {:?}",
                        ad.a.shape(),
                        ad.b.shape(),
                        ad.col,
                        w.shape()
                    ),
                );
            }
        }
        // LoRA merged into the weight: W' = W with B A added to the adapter's output rows
        // (a copy and one small product per adapter, instead of x A^T and its product with
        // B^T over every row of x); y = x W'^T + b is then one product, forward and back.
        let w_eff = if adapters.is_empty() {
            w.value.clone()
        } else {
            let merged = Tensor::empty(w.shape())?;
            merged.copy_from(&w.value)?;
            for ad in adapters {
                matmul::accumulate_rows(&merged, ad.col, &ad.b.value, &ad.a.value)?;
            }
            merged
        };
        let y = matmul::matmul_spec(
            &x2,
            &w_eff,
            MatmulSpec {
                trans_b: true,
                bias: b.map(|b| &b.value),
                ..Default::default()
            },
        )?;
        let lora: Vec<(Tensor, Tensor, usize, usize)> = adapters
            .iter()
            .map(|ad| {
                (
                    ad.a.value.clone(),
                    ad.b.value.clone(),
                    ad.col,
                    ad.b.shape()[0],
                )
            })
            .collect();
        let mut out_shape = x.shape().to_vec();
        *out_shape.last_mut().expect("rank >= 1") = out;
        let y = y.reshape(&out_shape)?;
        let x_shape = x.shape().to_vec();
        let mut inputs: Vec<&Var> = vec![x, w];
        if let Some(b) = b {
            inputs.push(b);
        }
        let has_bias = b.is_some();
        for ad in adapters {
            inputs.push(ad.a);
            inputs.push(ad.b);
        }
        Ok(self.record(
            y,
            &inputs,
            Box::new(move |dy, need| {
                let dy2 = dy.reshape(&[rows, out])?;
                let mut grads = Vec::new();
                // dx = dY W' (the merged weight: the adapters' terms included)
                let dx = need[0]
                    .then(|| matmul::matmul(&dy2, &w_eff, false, false))
                    .transpose()?;
                let dw = need[1]
                    .then(|| matmul::matmul(&dy2, &x2, true, false))
                    .transpose()?;
                grads.push(dx.map(|d| d.reshape(&x_shape)).transpose()?);
                grads.push(dw);
                if has_bias {
                    grads.push(
                        need[2]
                            .then(|| matmul::bias_backward(&dy2, None))
                            .transpose()?,
                    );
                }
                let first = 2 + has_bias as usize;
                for (i, (a, bm, col, bout)) in lora.into_iter().enumerate() {
                    let cols = Some((col, bout));
                    let need_a = need[first + 2 * i];
                    let need_b = need[first + 2 * i + 1];
                    // dA = (dY[:, cols] B)^T x
                    grads.push(
                        need_a
                            .then(|| {
                                let dh = matmul::matmul_spec(
                                    &dy2,
                                    &bm,
                                    MatmulSpec {
                                        a_cols: cols,
                                        ..Default::default()
                                    },
                                )?;
                                matmul::matmul(&dh, &x2, true, false)
                            })
                            .transpose()?,
                    );
                    // dB = dY[:, cols]^T (x A^T)
                    grads.push(
                        need_b
                            .then(|| {
                                let h = matmul::matmul(&x2, &a, false, true)?;
                                matmul::matmul_spec(
                                    &dy2,
                                    &h,
                                    MatmulSpec {
                                        trans_a: true,
                                        a_cols: cols,
                                        ..Default::default()
                                    },
                                )
                            })
                            .transpose()?,
                    );
                }
                Ok(grads)
            }),
        ))
    }

    /// LayerNorm over the last axis.
    pub fn layernorm(&self, x: &Var, gamma: &Var, beta: &Var, eps: f32) -> Result<Var> {
        let (y, saved) = ln::layernorm(&x.value, &gamma.value, &beta.value, eps)?;
        let (xv, gv) = (x.value.clone(), gamma.value.clone());
        Ok(self.record(
            y,
            &[x, gamma, beta],
            Box::new(move |dy, need| {
                let dx = need[0]
                    .then(|| ln::layernorm_backward_input(&xv, &gv, &saved, dy))
                    .transpose()?;
                let (dg, db) = if need[1] || need[2] {
                    let (dg, db) = ln::layernorm_backward_params(&xv, &saved, dy, None)?;
                    (Some(dg), Some(db))
                } else {
                    (None, None)
                };
                Ok(vec![dx, dg, db])
            }),
        ))
    }

    pub fn gelu(&self, x: &Var) -> Result<Var> {
        let xv = x.value.clone();
        Ok(self.record(
            ew::gelu(&x.value)?,
            &[x],
            Box::new(move |dy, _| Ok(vec![Some(ew::gelu_backward(&xv, dy)?)])),
        ))
    }

    pub fn relu(&self, x: &Var) -> Result<Var> {
        let xv = x.value.clone();
        Ok(self.record(
            ew::relu(&x.value)?,
            &[x],
            Box::new(move |dy, _| Ok(vec![Some(ew::relu_backward(&xv, dy)?)])),
        ))
    }

    pub fn sigmoid(&self, x: &Var) -> Result<Var> {
        let y = ew::sigmoid(&x.value)?;
        let yv = y.clone();
        Ok(self.record(
            y,
            &[x],
            Box::new(move |dy, _| Ok(vec![Some(ew::sigmoid_backward(&yv, dy)?)])),
        ))
    }

    /// a + b (same shape); the residual connection.
    pub fn add(&self, a: &Var, b: &Var) -> Result<Var> {
        let y = ew::add(&a.value, &b.value)?;
        Ok(self.record(
            y,
            &[a, b],
            Box::new(|dy: &Tensor, _| Ok(vec![Some(dy.clone()), Some(dy.clone())])),
        ))
    }

    pub fn scale(&self, x: &Var, s: f32) -> Result<Var> {
        Ok(self.record(
            ew::scale(&x.value, s)?,
            &[x],
            Box::new(move |dy, _| Ok(vec![Some(ew::scale(dy, s)?)])),
        ))
    }

    /// The same values seen with another shape.
    pub fn reshape(&self, x: &Var, shape: &[usize]) -> Result<Var> {
        let y = x.value.reshape(shape)?;
        let back = x.shape().to_vec();
        Ok(self.record(
            y,
            &[x],
            Box::new(move |dy, _| Ok(vec![Some(dy.reshape(&back)?)])),
        ))
    }
}
