//! Losses on the tape: each yields a [1] scalar var whose backward takes the upstream [1]
//! gradient on the GPU (no readback), so the planner, score and reconstruction terms and
//! their weighted sum go back through one `backward`. Targets and weights are data.
use super::{Graph, Var};
use crate::kernels::loss;
use crate::tensor::Tensor;
use crate::Result;

impl Graph {
    /// mean of |pred - target|: over all elements, or weighted, sum w |..| / sum w.
    pub fn l1_loss(&self, pred: &Var, target: &Tensor, weight: Option<&Tensor>) -> Result<Var> {
        let y = loss::l1_loss(&pred.value, target, weight)?;
        let (pv, tv, wv) = (pred.value.clone(), target.clone(), weight.cloned());
        Ok(self.record(
            y,
            &[pred],
            Box::new(move |dl, _| {
                Ok(vec![Some(loss::l1_loss_backward(
                    &pv,
                    &tv,
                    wv.as_ref(),
                    dl,
                )?)])
            }),
        ))
    }

    /// mean of BCE-with-logits(logits, targets), targets in [0, 1]: over all elements, or
    /// weighted, sum w BCE / sum w.
    pub fn bce_with_logits(
        &self,
        logits: &Var,
        targets: &Tensor,
        weight: Option<&Tensor>,
    ) -> Result<Var> {
        let y = loss::bce_with_logits(&logits.value, targets, weight)?;
        let (lv, tv, wv) = (logits.value.clone(), targets.clone(), weight.cloned());
        Ok(self.record(
            y,
            &[logits],
            Box::new(move |dl, _| {
                Ok(vec![Some(loss::bce_with_logits_backward(
                    &lv,
                    &tv,
                    wv.as_ref(),
                    dl,
                )?)])
            }),
        ))
    }

    /// Winner-takes-all: mean over b of min over m of mean_{T,C} |pred[b, m] - target[b]|,
    /// pred [B, M, T, C], target [B, T, C]. Also returns the winner index per sample (u32 [B]).
    pub fn wta_l1_loss(&self, pred: &Var, target: &Tensor) -> Result<(Var, Tensor)> {
        let w = loss::wta_l1_loss(&pred.value, target)?;
        let (pv, tv, winner) = (pred.value.clone(), target.clone(), w.winner.clone());
        let y = self.record(
            w.loss,
            &[pred],
            Box::new(move |dl, _| {
                Ok(vec![Some(loss::wta_l1_loss_backward(
                    &pv, &tv, &winner, dl,
                )?)])
            }),
        );
        Ok((y, w.winner))
    }

    /// Softmax cross-entropy with soft targets over the last axis of logits [B, M]: the
    /// mean over rows of -sum_m y_m log softmax(x)_m.
    pub fn softmax_xent(&self, logits: &Var, targets: &Tensor) -> Result<Var> {
        let y = loss::softmax_xent(&logits.value, targets)?;
        let (lv, tv) = (logits.value.clone(), targets.clone());
        Ok(self.record(
            y,
            &[logits],
            Box::new(move |dl, _| Ok(vec![Some(loss::softmax_xent_backward(&lv, &tv, dl)?)])),
        ))
    }

    /// sum_i c_i x_i of scalar (or same-shape) terms: the total loss.
    pub fn weighted_sum(&self, terms: &[(f32, &Var)]) -> Result<Var> {
        let Some(((c0, x0), rest)) = terms.split_first() else {
            return crate::error::shape_err("weighted_sum", "no terms");
        };
        let mut acc = if *c0 == 1.0 {
            (*x0).clone()
        } else {
            self.scale(x0, *c0)?
        };
        for (c, x) in rest {
            let t = if *c == 1.0 {
                (*x).clone()
            } else {
                self.scale(x, *c)?
            };
            acc = self.add(&acc, &t)?;
        }
        Ok(acc)
    }
}
