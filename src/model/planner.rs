//! The DrivoR-style planner: neck, ego token, trajectory decoder with a head after the query
//! init and after every block, and the scorer on the detached final proposals.
use super::config::ModelConfig;
use super::decoder::{DecoderBlock, Regularisation};
use crate::autodiff::{DropSeed, Graph, Param, Var};
use crate::nn::{Activation, Init, Linear, Mlp, Module};
use crate::rng::Rng;
use crate::tensor::Tensor;
use crate::Result;
use std::cell::RefCell;
use std::collections::HashMap;

/// Sub-score names in the model's order (logits and targets).
pub const SUBSCORES: [&str; 6] = ["nc", "dac", "ddc", "ttc", "ep", "c"];

#[derive(Clone)]
pub struct Planner {
    pub neck: Linear,
    pub ego: Linear,
    pub traj_query: Param,
    pub traj_dec: Vec<DecoderBlock>,
    pub traj_head: Vec<Mlp>,
    pub score_embed: Mlp,
    pub score_dec: Vec<DecoderBlock>,
    pub score_head: Vec<Mlp>,
    /// The imitation head (`ModelConfig::imitation_weight` > 0): how near the expert each
    /// proposal is, docs/model.md#deviations.
    pub imitation_head: Option<Mlp>,
    pub proposals: usize,
    pub poses: usize,
    pub views: usize,
    pub scene_tokens: usize,
    pub dropout: f32,
    pub drop_path: f32,
    /// Zero indices [B, N] by batch size: broadcast of the ego token over the proposals.
    zeros: RefCell<HashMap<usize, Tensor>>,
}

pub struct PlannerOut {
    /// P_0 .. P_last, each [B, N, T, 3].
    pub proposals: Vec<Var>,
    /// [B, N, 6] in `SUBSCORES` order.
    pub logits: Var,
    /// The imitation head's logits [B, N, 1] (a model with one).
    pub imitation: Option<Var>,
}

impl PlannerOut {
    /// The selection rule's inputs on the host: the sub-score logits [B*N*6] and the
    /// imitation logits [B*N] (a model with an imitation head).
    pub fn selection_inputs(&self) -> (Vec<f32>, Option<Vec<f32>>) {
        let im = self.imitation.as_ref().map(|v| v.value.to_vec());
        (self.logits.value.to_vec(), im)
    }
}

impl Planner {
    pub fn new(cfg: &ModelConfig, rng: &Rng) -> Planner {
        let (dp, hid, t3) = (cfg.planner_dim, cfg.head_hidden, cfg.poses * 3);
        let block = |name: String| {
            DecoderBlock::new(&name, dp, cfg.planner_heads, cfg.planner_mlp, 1e-5, rng)
        };
        // DrivoR's heads: lin0 -> ReLU -> lin1.
        let head = |name: String, inp: usize, out: usize| {
            Mlp::new(
                &name,
                ["lin0", "lin1"],
                [inp, hid, out],
                Activation::Relu,
                rng,
                true,
            )
        };
        Planner {
            neck: Linear::new("neck", cfg.dim, dp, true, rng, true),
            ego: Linear::new("ego", 11, dp, true, rng, true),
            // nn.Embedding's default init
            traj_query: Init::Normal(1.0).param(
                "traj_query.weight",
                &[cfg.proposals, dp],
                rng,
                true,
            ),
            traj_dec: (0..cfg.dec_layers)
                .map(|i| block(format!("traj_dec.layers.{i}")))
                .collect(),
            traj_head: (0..=cfg.dec_layers)
                .map(|l| head(format!("traj_head.{l}"), dp, t3))
                .collect(),
            score_embed: head("score_embed".into(), t3, dp),
            score_dec: (0..cfg.scorer_layers)
                .map(|i| block(format!("score_dec.layers.{i}")))
                .collect(),
            score_head: SUBSCORES
                .iter()
                .map(|k| head(format!("score_head.{k}"), dp, 1))
                .collect(),
            imitation_head: cfg.imitates().then(|| head("score_head.im".into(), dp, 1)),
            proposals: cfg.proposals,
            poses: cfg.poses,
            views: cfg.views(),
            scene_tokens: cfg.scene_tokens,
            dropout: cfg.dropout,
            drop_path: cfg.drop_path,
            zeros: RefCell::default(),
        }
    }

    fn zeros_for(&self, b: usize) -> Result<Tensor> {
        if let Some(z) = self.zeros.borrow().get(&b) {
            return Ok(z.clone());
        }
        let z = Tensor::kept_u32(&vec![0; b * self.proposals], &[b, self.proposals])?;
        self.zeros.borrow_mut().insert(b, z.clone());
        Ok(z)
    }

    /// The decoder blocks' regularisation for block `i` of a stack `tag`, in training.
    fn reg(&self, drop: Option<DropSeed>, tag: u64, i: usize) -> Option<Regularisation> {
        drop.map(|s| Regularisation {
            dropout: self.dropout,
            drop_path: self.drop_path,
            seed: s.derive(tag * 1000 + i as u64),
        })
    }

    /// scene [B*V, N_s, D], ego [B, 11]; `drop` = Some in training (dropout, drop-path).
    /// `scorer_input` replaces the detached final proposals the scorer reads (a gradient
    /// check holds them at their unperturbed value).
    pub fn forward(
        &self,
        g: &Graph,
        scene: &Var,
        ego: &Tensor,
        drop: Option<DropSeed>,
        scorer_input: Option<&Tensor>,
    ) -> Result<PlannerOut> {
        let b = ego.shape()[0];
        let (n, t) = (self.proposals, self.poses);
        let mem = self.neck.forward(g, scene)?;
        let dp = mem.shape()[2];
        let mem = g.reshape(&mem, &[b, self.views * self.scene_tokens, dp])?;
        let et = self.ego.forward(g, &g.input(&ego.reshape(&[b, 1, 11])?))?;
        // the ego token on every proposal: [B, N, Dp]
        let et = g.gather_tokens(&et, &self.zeros_for(b)?)?;
        let mut x = g.add_pos_embed(&et, &g.param(&self.traj_query), 0)?;
        let head = |l: usize, x: &Var| -> Result<Var> {
            let p = self.traj_head[l].forward(g, x)?;
            g.reshape(&p, &[b, n, t, 3])
        };
        let mut proposals = vec![head(0, &x)?];
        for (i, blk) in self.traj_dec.iter().enumerate() {
            x = blk.forward(g, &x, &mem, self.reg(drop, 1, i))?;
            proposals.push(head(i + 1, &x)?);
        }
        // scorer on the detached final proposals
        let last = proposals.last().expect("at least the query head");
        let s_in = match scorer_input {
            Some(p) => g.input(&p.reshape(&[b, n, t * 3])?),
            None => g.detach(&g.reshape(last, &[b, n, t * 3])?),
        };
        let mut s = self.score_embed.forward(g, &s_in)?;
        for (i, blk) in self.score_dec.iter().enumerate() {
            s = blk.forward(g, &s, &mem, self.reg(drop, 2, i))?;
        }
        let s = g.add(&s, &et)?;
        let cols: Vec<Var> = self
            .score_head
            .iter()
            .map(|h| g.reshape(&h.forward(g, &s)?, &[b * n, 1, 1]))
            .collect::<Result<_>>()?;
        let refs: Vec<&Var> = cols.iter().collect();
        let logits = g.reshape(&g.concat_tokens(&refs)?, &[b, n, SUBSCORES.len()])?;
        let imitation = match &self.imitation_head {
            Some(h) => Some(h.forward(g, &s)?),
            None => None,
        };
        Ok(PlannerOut {
            proposals,
            logits,
            imitation,
        })
    }
}

impl Module for Planner {
    fn params(&self) -> Vec<&Param> {
        let mut p = self.neck.params();
        p.extend(self.ego.params());
        p.push(&self.traj_query);
        for b in &self.traj_dec {
            p.extend(b.params());
        }
        for h in &self.traj_head {
            p.extend(h.params());
        }
        p.extend(self.score_embed.params());
        for b in &self.score_dec {
            p.extend(b.params());
        }
        for h in &self.score_head {
            p.extend(h.params());
        }
        if let Some(h) = &self.imitation_head {
            p.extend(h.params());
        }
        p
    }
}

/// The selection score of one proposal, `logits` [6] in `SUBSCORES` order and the log of its
/// imitation probability (a model with an imitation head: `imitation_log_probs`):
/// w_nc log s_nc + w_dac log s_dac + w_ddc log s_ddc + log(w_ttc s_ttc + w_ep s_ep + w_c s_c)
/// [+ w_im log p_im], s = sigmoid(logit), log(max(., 1e-7)); the weights are
/// `select_weights` and `imitation_weight`.
pub fn selection_score(logits: &[f32], imitation: Option<f32>, cfg: &ModelConfig) -> f32 {
    let lg = |x: f32| x.max(1e-7).ln();
    let w = &cfg.select_weights;
    let s: Vec<f32> = logits.iter().map(|&x| sigmoid(x)).collect();
    let drivor = w[0] * lg(s[0])
        + w[1] * lg(s[1])
        + w[2] * lg(s[2])
        + lg(w[3] * s[3] + w[4] * s[4] + w[5] * s[5]);
    match imitation {
        Some(log_p) => drivor + cfg.imitation_weight * log_p,
        None => drivor,
    }
}

/// log softmax over one sample's imitation logits [N].
pub fn imitation_log_probs(logits: &[f32]) -> Vec<f32> {
    let mx = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let lse = mx + logits.iter().map(|x| (x - mx).exp()).sum::<f32>().ln();
    logits.iter().map(|x| x - lse).collect()
}

pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// The selection rule: argmax over proposals of `selection_score`, for one sample's
/// `logits` [N * 6] and imitation logits [N]; ties go to the lowest index.
pub fn select(logits: &[f32], imitation: Option<&[f32]>, cfg: &ModelConfig) -> usize {
    let mut best = (0, f32::NEG_INFINITY);
    for (i, v) in selection_scores(logits, imitation, cfg)
        .into_iter()
        .enumerate()
    {
        if v > best.1 {
            best = (i, v);
        }
    }
    best.0
}

/// The selection score of each proposal of one sample (logits [N, 6], imitation logits
/// [N]), the quantity `select` maximises.
pub fn selection_scores(logits: &[f32], imitation: Option<&[f32]>, cfg: &ModelConfig) -> Vec<f32> {
    let log_p = imitation.map(imitation_log_probs);
    logits
        .chunks_exact(6)
        .enumerate()
        .map(|(i, l)| selection_score(l, log_p.as_ref().map(|p| p[i]), cfg))
        .collect()
}
