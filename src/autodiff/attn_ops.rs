//! Differentiable fused multi-head attention (self- and cross-attention) and softmax.
use super::{Graph, Var};
use crate::kernels::{attention as at, softmax as sm};
use crate::tensor::Tensor;
use crate::Result;

impl Graph {
    /// Softmax over the last axis.
    pub fn softmax(&self, x: &Var) -> Result<Var> {
        let y = sm::softmax(&x.value)?;
        let yv = y.clone();
        Ok(self.record(
            y,
            &[x],
            Box::new(move |dy, _| Ok(vec![Some(sm::softmax_backward(&yv, dy)?)])),
        ))
    }

    /// Multi-head attention of q [B, Tq, H*Dh] over k, v [B, Tk, H*Dh], scale 1/sqrt(Dh);
    /// `key_mask` [B, Tk] (u32, 1 = attend). On the scores path (CPU adapters) the forward's
    /// probabilities are kept for the backward when a gradient will flow (and the batch is one
    /// chunk); else the backward recomputes them from the saved row log-sum-exp.
    pub fn attention(
        &self,
        q: &Var,
        k: &Var,
        v: &Var,
        heads: usize,
        key_mask: Option<&Tensor>,
    ) -> Result<Var> {
        // the probabilities are kept (scores path) when a gradient will flow
        let grads = q.requires_grad || k.requires_grad || v.requires_grad;
        let (o, lse, p) = if grads {
            at::attention_forward_keeping(&q.value, &k.value, &v.value, heads, key_mask, None)?
        } else {
            let (o, lse) =
                at::attention_forward(&q.value, &k.value, &v.value, heads, key_mask, None)?;
            (o, lse, None)
        };
        let (qv, kv, vv, ov) = (q.value.clone(), k.value.clone(), v.value.clone(), o.clone());
        let mask = key_mask.cloned();
        Ok(self.record(
            o,
            &[q, k, v],
            Box::new(move |d_o, need| {
                let saved = at::Saved {
                    o: &ov,
                    lse: &lse,
                    d_o,
                    p: p.as_ref(),
                };
                let need = [need[0], need[1], need[2]];
                let grads = at::attention_backward_needed(
                    &qv,
                    &kv,
                    &vv,
                    saved,
                    heads,
                    mask.as_ref(),
                    None,
                    need,
                )?;
                Ok(grads.into())
            }),
        ))
    }

    /// Self-attention on a packed qkv [B, T, 3D] (the ViT's fused projection) -> [B, T, D].
    pub fn self_attention_packed(
        &self,
        qkv: &Var,
        heads: usize,
        key_mask: Option<&Tensor>,
    ) -> Result<Var> {
        let (o, lse, p) = if qkv.requires_grad {
            at::attention_packed_forward_keeping(&qkv.value, heads, key_mask, None)?
        } else {
            let (o, lse) = at::attention_packed_forward(&qkv.value, heads, key_mask, None)?;
            (o, lse, None)
        };
        let (qkvv, ov) = (qkv.value.clone(), o.clone());
        let mask = key_mask.cloned();
        Ok(self.record(
            o,
            &[qkv],
            Box::new(move |d_o, need| {
                if !need[0] {
                    return Ok(vec![None]);
                }
                Ok(vec![Some(at::attention_packed_backward_saved(
                    &qkvv,
                    &ov,
                    &lse,
                    p.as_ref(),
                    d_o,
                    heads,
                    mask.as_ref(),
                    None,
                )?)])
            }),
        ))
    }

    /// `self_attention_packed` for the first `q_rows` tokens of each sequence only (all
    /// tokens as keys): [B, q_rows, D], the same numbers as those rows of the full op.
    pub fn self_attention_packed_prefix(
        &self,
        qkv: &Var,
        q_rows: usize,
        heads: usize,
        key_mask: Option<&Tensor>,
    ) -> Result<Var> {
        let (o, lse, p) =
            at::attention_packed_prefix_forward_keeping(&qkv.value, q_rows, heads, key_mask, None)?;
        let p = p.filter(|_| qkv.requires_grad);
        let (qkvv, ov) = (qkv.value.clone(), o.clone());
        let mask = key_mask.cloned();
        Ok(self.record(
            o,
            &[qkv],
            Box::new(move |d_o, need| {
                if !need[0] {
                    return Ok(vec![None]);
                }
                Ok(vec![Some(at::attention_packed_prefix_backward_saved(
                    &qkvv,
                    q_rows,
                    &ov,
                    &lse,
                    p.as_ref(),
                    d_o,
                    heads,
                    mask.as_ref(),
                    None,
                )?)])
            }),
        ))
    }

    /// Self-attention over a packed qkv [B, T, 3D] for the queries in the first D columns of
    /// `queries` [B, M, 3D]: [B, M, D]. Forward only: an error on inputs that need a gradient
    /// (it serves the teacher, which has none).
    pub fn self_attention_packed_queries(
        &self,
        qkv: &Var,
        queries: &Var,
        heads: usize,
        key_mask: Option<&Tensor>,
    ) -> Result<Var> {
        if qkv.requires_grad || queries.requires_grad {
            return Err(crate::Error::Misuse(
                "self_attention_packed_queries has no backward: use it on a graph without \
                 gradients"
                    .into(),
            ));
        }
        let (o, _) = at::attention_packed_queries_forward(
            &qkv.value,
            &queries.value,
            heads,
            key_mask,
            None,
        )?;
        Ok(self.record(
            o,
            &[qkv, queries],
            Box::new(|_, _| unreachable!("no input needs a gradient")),
        ))
    }
}
