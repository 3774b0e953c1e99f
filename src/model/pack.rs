//! The model's parameters in `Packed` buffers, so that the optimizer's gradient norm, AdamW
//! and the teacher's EMA take one dispatch each (`train::optimizer` finds the layout with
//! `Packed::of`). One buffer holds the online model as [encoder frozen | encoder trainable |
//! other trainable | other frozen]: the encoder is one range (the EMA's) and the trainable
//! tensors are the next (AdamW's); the teacher gets a buffer laid out like the encoder range.
//! A model past the adapter's binding limit gets two buffers, the encoder's range and the rest.
//! A parameter a visitor here misses stays in its own buffer, and the optimizer then falls
//! back to one dispatch per tensor: the numbers are the same either way.
use super::decoder::{DecoderBlock, Mha};
use super::planner::Planner;
use super::Model;
use crate::autodiff::Param;
use crate::nn::{LayerNorm, Linear, Mlp, Module};
use crate::tensor::{Packed, Tensor};
use crate::Result;
use std::collections::HashMap;

type Visit<'a> = &'a mut dyn FnMut(&mut Param);

pub(crate) fn linear(l: &mut Linear, f: Visit) {
    f(&mut l.weight);
    if let Some(b) = &mut l.bias {
        f(b);
    }
    for a in &mut l.lora {
        f(&mut a.a);
        f(&mut a.b);
    }
}

pub(crate) fn norm(n: &mut LayerNorm, f: Visit) {
    f(&mut n.weight);
    f(&mut n.bias);
}

pub(crate) fn mlp(m: &mut Mlp, f: Visit) {
    linear(&mut m.fc1, f);
    linear(&mut m.fc2, f);
}

fn mha(m: &mut Mha, f: Visit) {
    f(&mut m.in_proj_weight);
    f(&mut m.in_proj_bias);
    linear(&mut m.out_proj, f);
}

fn block(b: &mut DecoderBlock, f: Visit) {
    norm(&mut b.self_attn_norm, f);
    mha(&mut b.self_attn, f);
    norm(&mut b.cross_attn_norm_q, f);
    norm(&mut b.cross_attn_norm_kv, f);
    mha(&mut b.cross_attn, f);
    norm(&mut b.mlp_norm, f);
    mlp(&mut b.mlp, f);
}

fn planner(p: &mut Planner, f: Visit) {
    linear(&mut p.neck, f);
    linear(&mut p.ego, f);
    f(&mut p.traj_query);
    for b in &mut p.traj_dec {
        block(b, f);
    }
    for h in &mut p.traj_head {
        mlp(h, f);
    }
    mlp(&mut p.score_embed, f);
    for b in &mut p.score_dec {
        block(b, f);
    }
    for h in &mut p.score_head {
        mlp(h, f);
    }
}

/// Copy `order` into one new `Packed` (None when it would pass the adapter's binding limit:
/// the tensors then keep their own buffers); the parts by parameter id.
fn pack(order: &[&Param]) -> Result<Option<HashMap<u64, Tensor>>> {
    let shapes: Vec<&[usize]> = order.iter().map(|p| p.value.shape()).collect();
    let align = (crate::device::gpu().view_align() / 4) as usize;
    let floats: usize = shapes
        .iter()
        .map(|s| crate::tensor::numel(s).max(1).div_ceil(align) * align)
        .sum();
    if order.is_empty()
        || crate::device::gpu()
            .check_fits("packed parameters", floats as u64 * 4)
            .is_err()
    {
        return Ok(None);
    }
    let packed = Packed::zeros(&shapes)?;
    let mut parts = HashMap::new();
    for (p, part) in order.iter().zip(packed.parts) {
        part.copy_from(&p.value)?;
        parts.insert(p.id, part);
    }
    Ok(Some(parts))
}

fn adopt(parts: &HashMap<u64, Tensor>) -> impl FnMut(&mut Param) + '_ {
    |p: &mut Param| {
        if let Some(t) = parts.get(&p.id) {
            p.value = t.clone();
        }
    }
}

impl Model {
    /// Move every parameter (and the teacher's) into packed buffers, values unchanged.
    pub(crate) fn pack_params(&mut self) -> Result<()> {
        let enc = self.encoder.params();
        let mut others: Vec<&Param> = self.mask_token.iter().collect();
        others.extend(self.planner.params());
        if let Some(r) = &self.rec {
            others.extend(r.params());
        }
        let split = |v: &[&Param], trainable: bool| -> Vec<u64> {
            v.iter()
                .filter(|p| p.trainable == trainable)
                .map(|p| p.id)
                .collect()
        };
        let ids: Vec<u64> = [
            split(&enc, false),
            split(&enc, true),
            split(&others, true),
            split(&others, false),
        ]
        .concat();
        let all: HashMap<u64, &Param> = enc.iter().chain(&others).map(|p| (p.id, *p)).collect();
        let order: Vec<&Param> = ids.iter().map(|id| all[id]).collect();
        // the teacher in the encoder's order, pairwise
        let teacher_order: Vec<&Param> = match &self.teacher {
            Some(t) => {
                let by_online: HashMap<u64, &Param> =
                    enc.iter().zip(t.params()).map(|(o, t)| (o.id, t)).collect();
                ids.iter()
                    .filter_map(|id| by_online.get(id).copied())
                    .collect()
            }
            None => Vec::new(),
        };
        // one buffer, or two when that passes the binding limit (vit-s14): the encoder (the
        // EMA's range) and the rest, so AdamW takes a dispatch per buffer
        let encoder_len = enc.len();
        let online = match pack(&order)? {
            Some(parts) => parts,
            None => {
                let (e, rest) = order.split_at(encoder_len);
                let mut parts = pack(e)?.unwrap_or_default();
                parts.extend(pack(rest)?.unwrap_or_default());
                parts
            }
        };
        let teacher = pack(&teacher_order)?;
        let mut f = adopt(&online);
        self.encoder.visit_params_mut(&mut f);
        if let Some(m) = &mut self.mask_token {
            f(m);
        }
        planner(&mut self.planner, &mut f);
        if let Some(r) = &mut self.rec {
            f(&mut r.query);
            for b in &mut r.layers {
                block(b, &mut f);
            }
            norm(&mut r.norm, &mut f);
            linear(&mut r.out, &mut f);
        }
        if let (Some(parts), Some(t)) = (teacher, &mut self.teacher) {
            t.visit_params_mut(&mut adopt(&parts));
        }
        Ok(())
    }
}
