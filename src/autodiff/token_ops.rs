//! Differentiable token-axis ops (concat, slice, gather, mask token, positional embedding,
//! LayerScale), dropout and drop-path, and patch embedding.
use super::{Graph, Var};
use crate::kernels::{dropout as dr, matmul as mm, patch_embed as pe, tokens as tk};
use crate::tensor::Tensor;
use crate::Result;

/// Where a dropout mask comes from: (seed, step) make every step's mask reproducible.
#[derive(Clone, Copy, Debug)]
pub struct DropSeed {
    pub seed: u64,
    pub step: u32,
}

impl DropSeed {
    /// An independent seed for another use in the same step (another layer or branch).
    pub fn derive(self, tag: u64) -> DropSeed {
        let mut z = self.seed ^ tag.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        DropSeed {
            seed: z ^ (z >> 31),
            step: self.step,
        }
    }
}

impl Graph {
    /// Concatenate along the token axis; inputs of batch 1 are broadcast (parameters).
    pub fn concat_tokens(&self, parts: &[&Var]) -> Result<Var> {
        let values: Vec<&Tensor> = parts.iter().map(|v| &v.value).collect();
        let y = tk::concat_tokens(&values)?;
        let dims: Vec<(usize, usize)> =
            parts.iter().map(|v| (v.shape()[0], v.shape()[1])).collect();
        Ok(self.record(
            y,
            parts,
            Box::new(move |dy, need| tk::concat_tokens_backward_needed(dy, &dims, need)),
        ))
    }

    /// Tokens `start..end` of every sample.
    pub fn slice_tokens(&self, x: &Var, start: usize, end: usize) -> Result<Var> {
        let tokens = x.shape()[1];
        Ok(self.record(
            tk::slice_tokens(&x.value, start, end)?,
            &[x],
            Box::new(move |dy, _| Ok(vec![Some(tk::slice_tokens_backward(dy, tokens, start)?)])),
        ))
    }

    /// Rows of x at u32 indices idx [B, M].
    pub fn gather_tokens(&self, x: &Var, idx: &Tensor) -> Result<Var> {
        let (xb, tokens) = (x.shape()[0], x.shape()[1]);
        let iv = idx.clone();
        Ok(self.record(
            tk::gather_tokens(&x.value, idx)?,
            &[x],
            Box::new(move |dy, _| Ok(vec![Some(tk::gather_tokens_backward(dy, &iv, xb, tokens)?)])),
        ))
    }

    /// `gather_tokens` of rows `idx + offset`.
    pub fn gather_tokens_at(&self, x: &Var, idx: &Tensor, offset: usize) -> Result<Var> {
        let (xb, tokens) = (x.shape()[0], x.shape()[1]);
        let iv = idx.clone();
        Ok(self.record(
            tk::gather_tokens_at(&x.value, idx, offset)?,
            &[x],
            Box::new(move |dy, _| {
                let sub = tk::gather_tokens_backward(dy, &iv, xb, tokens.saturating_sub(offset))?;
                Ok(vec![Some(tk::slice_tokens_backward(&sub, tokens, offset)?)])
            }),
        ))
    }

    /// Rows where mask [B, T] (u32) is set replaced by the learnable `token` [D].
    pub fn mask_tokens(&self, x: &Var, mask: &Tensor, token: &Var) -> Result<Var> {
        let mv = mask.clone();
        Ok(self.record(
            tk::mask_tokens(&x.value, mask, &token.value)?,
            &[x, token],
            Box::new(move |dy, need| {
                let (dx, dt) = tk::mask_tokens_backward_needed(dy, &mv, [need[0], need[1]])?;
                Ok(vec![dx, dt])
            }),
        ))
    }

    /// x + pos on tokens offset..offset + P, broadcast over the batch.
    pub fn add_pos_embed(&self, x: &Var, pos: &Var, offset: usize) -> Result<Var> {
        let p = pos.value.rows();
        let pos_shape = pos.shape().to_vec();
        Ok(self.record(
            tk::add_pos_embed(&x.value, &pos.value, offset)?,
            &[x, pos],
            Box::new(move |dy, need| {
                // dx is dy itself; dpos is a reduction, done only when pos trains
                let dp = need[1]
                    .then(|| {
                        tk::add_pos_embed_backward(dy, p, offset)?
                            .1
                            .reshape(&pos_shape)
                    })
                    .transpose()?;
                Ok(vec![need[0].then(|| dy.clone()), dp])
            }),
        ))
    }

    /// LayerScale: x * gamma over the last axis.
    pub fn layer_scale(&self, x: &Var, gamma: &Var) -> Result<Var> {
        let (xv, gv) = (x.value.clone(), gamma.value.clone());
        Ok(self.record(
            tk::layer_scale(&x.value, &gamma.value)?,
            &[x, gamma],
            Box::new(move |dy, need| {
                let (dx, dg) = tk::layer_scale_backward_needed(&xv, &gv, dy, [need[0], need[1]])?;
                Ok(vec![dx, dg])
            }),
        ))
    }

    /// Element dropout with probability p (identity when p = 0).
    pub fn dropout(&self, x: &Var, p: f32, s: DropSeed) -> Result<Var> {
        if p == 0.0 {
            return Ok(x.clone());
        }
        Ok(self.record(
            dr::dropout(&x.value, p, s.seed, s.step)?,
            &[x],
            Box::new(move |dy, _| Ok(vec![Some(dr::dropout_backward(dy, p, s.seed, s.step)?)])),
        ))
    }

    /// A residual branch's regularisation and add in one op: x + drop_path(dropout(h)), each
    /// mask from its own seed (the composed `add`, `drop_path` and `dropout` bit for bit, in
    /// one kernel each way instead of three and two).
    pub fn residual_branch(
        &self,
        x: &Var,
        h: &Var,
        dropout: (f32, DropSeed),
        drop_path: (f32, DropSeed),
    ) -> Result<Var> {
        if dropout.0 == 0.0 && drop_path.0 == 0.0 {
            return self.add(x, h);
        }
        if dropout.1.step != drop_path.1.step {
            return Err(crate::Error::Misuse(format!(
                "residual_branch: dropout at step {} and drop-path at step {}",
                dropout.1.step, drop_path.1.step
            )));
        }
        let step = dropout.1.step;
        let masks = [
            dr::Mask::dropout(dropout.0, dropout.1.seed),
            dr::Mask::drop_path(drop_path.0, drop_path.1.seed, h.value.shape()),
        ];
        Ok(self.record(
            dr::residual_branch(&x.value, &h.value, masks[0], masks[1], step)?,
            &[x, h],
            Box::new(move |dy, need| {
                let dh = match need[1] {
                    true => Some(dr::residual_branch_backward(dy, masks[0], masks[1], step)?),
                    false => None,
                };
                Ok(vec![Some(dy.clone()), dh])
            }),
        ))
    }

    /// Drop-path (stochastic depth): whole samples of a residual branch dropped with probability p.
    pub fn drop_path(&self, x: &Var, p: f32, s: DropSeed) -> Result<Var> {
        if p == 0.0 {
            return Ok(x.clone());
        }
        Ok(self.record(
            dr::drop_path(&x.value, p, s.seed, s.step)?,
            &[x],
            Box::new(move |dy, _| Ok(vec![Some(dr::drop_path_backward(dy, p, s.seed, s.step)?)])),
        ))
    }
}

impl Graph {
    /// Patch embedding (Conv2d with kernel = stride = P): images [B, C, H, W] (an input, no
    /// gradient) -> tokens [B, Hp*Wp, D] with weight [D, C, P, P] and bias [D].
    /// `patch_embed` from the images' im2col rows `cols` [B * Np, C * P * P] (e.g.
    /// `patch_embed::normalize_im2col`, which teacher and online share): tokens [B, Np, D].
    pub fn patch_embed_cols(
        &self,
        cols: &Tensor,
        batch: usize,
        weight: &Var,
        bias: &Var,
    ) -> Result<Var> {
        let [d, c, p, q] = *weight.shape() else {
            return crate::error::shape_err("patch_embed", "weight must be [D, C, P, P]");
        };
        if p != q
            || cols.rank() != 2
            || cols.last_dim() != c * p * p
            || batch == 0
            || !cols.rows().is_multiple_of(batch)
        {
            return crate::error::shape_err(
                "patch_embed",
                format!(
                    "cols {:?} of {batch} images do not fit weight {:?}",
                    cols.shape(),
                    weight.shape()
                ),
            );
        }
        let w2 = self.reshape(weight, &[d, c * p * p])?;
        let x = self.input(cols);
        let y = self.linear(&x, &w2, Some(bias))?;
        self.reshape(&y, &[batch, cols.rows() / batch, d])
    }

    pub fn patch_embed(&self, images: &Tensor, weight: &Var, bias: &Var) -> Result<Var> {
        let (iv, wv) = (images.clone(), weight.value.clone());
        Ok(self.record(
            pe::patch_embed(images, &weight.value, Some(&bias.value))?,
            &[weight, bias],
            Box::new(move |dy, need| {
                // dweight = dY^T im2col(images), dbias = column sums of dY: each only if asked
                let [d, c, p, _] = *wv.shape() else {
                    return crate::error::shape_err("patch_embed", "weight must be [D, C, P, P]");
                };
                let dy2 = dy.reshape(&[dy.rows(), d])?;
                let dw = need[0]
                    .then(|| {
                        let cols = pe::im2col(&iv, p)?;
                        mm::matmul(&dy2, &cols, true, false)?.reshape(&[d, c, p, p])
                    })
                    .transpose()?;
                let db = need[1].then(|| mm::bias_backward(&dy2, None)).transpose()?;
                Ok(vec![dw, db])
            }),
        ))
    }
}
