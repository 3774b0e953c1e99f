//! The NTR model as docs/model.md describes it: the LoRA-adapted ViT encoder with
//! scene tokens (online on the masked view, an EMA or frozen teacher on the clean view), the
//! DrivoR planner and scorer on the scene tokens, and the reconstruction branch. The
//! planner-only model (`Model::planner_only`) allocates no teacher, decoder or mask token.
pub mod config;
pub mod data;
pub mod decoder;
pub mod encoder;
pub mod omega;
mod pack;
pub mod planner;
pub mod pretrained;
pub mod recon;
pub mod saved;
pub mod targets;

pub use config::{Arm, Config, ModelConfig, TrainConfig};
pub use omega::Omega;
pub use planner::SUBSCORES;

use crate::autodiff::{DropSeed, Graph, Param, Var};
use crate::data::loader::Batch;
use crate::device::gpu;
use crate::kernels::{loss, tokens};
use crate::nn::{Init, Module};
use crate::rng::Rng;
use crate::tensor::Tensor;
use crate::Result;
use encoder::Encoder;
use planner::Planner;
use recon::Reconstruction;
use std::cell::RefCell;
use std::collections::HashMap;

#[derive(Clone)]
pub struct Model {
    pub cfg: ModelConfig,
    /// The ablation arm it was built for (`planner_only`: `Arm::None`).
    pub arm: Arm,
    pub encoder: Encoder,
    pub planner: Planner,
    /// Training only (arms with reconstruction).
    pub mask_token: Option<Param>,
    pub rec: Option<Reconstruction>,
    pub teacher: Option<Encoder>,
    /// Zero indices [B*V, m] by batch size (the rec query broadcast).
    rec_zeros: RefCell<HashMap<usize, Tensor>>,
    /// `losses` computes the teacher's every patch output (`Losses::teacher_z`, for
    /// `ntr grad-dump`) instead of only its reconstruction targets at Omega (the last block
    /// then computes those rows alone). Off by default.
    pub full_teacher_latents: std::cell::Cell<bool>,
}

/// Omega of a batch on the GPU.
pub struct OmegaTensors {
    /// u32 [B*V, m].
    pub indices: Tensor,
    /// u32 [B*V, Np].
    pub mask: Tensor,
}

impl OmegaTensors {
    pub fn upload(o: &Omega) -> Result<OmegaTensors> {
        let n = o.indices.len() / o.m.max(1);
        Ok(OmegaTensors {
            indices: Tensor::from_u32(&o.indices, &[n, o.m])?,
            mask: Tensor::from_u32(&o.mask, &[n, o.patches])?,
        })
    }
}

/// Score targets and weights [B, N, 6] for the BCE terms (weight 0 where a sample has no
/// scene geometry to score against).
#[derive(Clone, Debug, PartialEq)]
pub struct ScoreTargets {
    pub targets: Vec<f32>,
    pub weights: Vec<f32>,
    /// The imitation targets [B, N], per sample softmax(-ADE / imitation_scale) over the
    /// proposals (empty for a model without an imitation head).
    pub imitation: Vec<f32>,
}

/// The loss terms of one forward, all [1] GPU scalars, named as in `LOSS_TERMS`.
pub struct Losses {
    pub total: Var,
    pub terms: Vec<(&'static str, Tensor)>,
    /// The detached proposals the scorer saw, [B, N, T, 3] on the host.
    pub scorer_input: Vec<f32>,
    /// The score logits [B, N, 6] on the host (the training log's diagnostics).
    pub logits: Vec<f32>,
    /// The imitation logits [B, N] on the host (a model with an imitation head).
    pub imitation: Option<Vec<f32>>,
    pub targets: ScoreTargets,
    /// Teacher patch outputs [B*V, Np, D] (arms with reconstruction, when
    /// `Model::full_teacher_latents` is set).
    pub teacher_z: Option<Tensor>,
    /// Every head's proposals, [B, N, T, 3] each (P_last last).
    pub proposals: Vec<Var>,
}

/// Names of the logged loss terms, in order (`score_im` 0 without an imitation head, `rec`
/// 0 without reconstruction): the train log's keys and `LossTerms::values`' order.
pub const LOSS_TERMS: [&str; 12] = [
    "total",
    "plan",
    "traj",
    "score",
    "score_nc",
    "score_dac",
    "score_ddc",
    "score_ttc",
    "score_ep",
    "score_c",
    "rec",
    "score_im",
];

/// One step's loss terms on the host, by name (0 for a term the model does not have).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossTerms {
    pub total: f32,
    /// traj + score (+ w_im score_im).
    pub plan: f32,
    pub traj: f32,
    pub score: f32,
    /// The scorer's BCE per sub-score, `SUBSCORES` order.
    pub per_score: [f32; 6],
    pub rec: f32,
    pub score_im: f32,
}

impl LossTerms {
    /// The name of sub-score `j`'s term (`SUBSCORES[j]`).
    pub fn score_name(j: usize) -> &'static str {
        LOSS_TERMS[4 + j]
    }

    /// The GPU scalar of each named term (`Losses::terms`), read back as one.
    pub fn from_named(named: &[(&str, f32)]) -> LossTerms {
        let mut v = [0.0; 12];
        for (n, x) in named {
            let i = LOSS_TERMS.iter().position(|t| t == n);
            v[i.unwrap_or_else(|| panic!("unknown loss term {n}"))] = *x;
        }
        LossTerms {
            total: v[0],
            plan: v[1],
            traj: v[2],
            score: v[3],
            per_score: v[4..10].try_into().unwrap(),
            rec: v[10],
            score_im: v[11],
        }
    }

    /// The values in `LOSS_TERMS` order.
    pub fn values(&self) -> [f32; 12] {
        let mut v = [0.0; 12];
        v[..4].copy_from_slice(&[self.total, self.plan, self.traj, self.score]);
        v[4..10].copy_from_slice(&self.per_score);
        v[10] = self.rec;
        v[11] = self.score_im;
        v
    }

    /// (name, value) in `LOSS_TERMS` order.
    pub fn named(&self) -> impl Iterator<Item = (&'static str, f32)> {
        LOSS_TERMS.into_iter().zip(self.values())
    }
}

/// A deep copy of `p` (new buffer), trainable or not.
pub fn copy_param(p: &Param, trainable: bool) -> Result<Param> {
    let t = Tensor::empty(p.value.shape())?;
    t.copy_from(&p.value)?;
    Ok(Param::new(p.name.clone(), t, trainable))
}

impl Model {
    /// The training model of `arm`, initialised from `seed` (a teacher only for arms with
    /// reconstruction: a frozen-from-now copy of the online encoder).
    pub fn new(cfg: &ModelConfig, arm: Arm, seed: u64) -> Result<Model> {
        cfg.validate()?;
        let mut m = Model::planner_only(cfg, seed)?;
        m.arm = arm;
        if arm.reconstructs() {
            let rng = Rng::new(seed);
            m.mask_token = Some(Init::Zeros.param("mask_token", &[1, 1, cfg.dim], &rng, true));
            m.rec = Some(Reconstruction::new(cfg, &rng));
            m.teacher = Some(m.encoder.frozen_copy()?);
        }
        m.pack_params()?;
        Ok(m)
    }

    /// The inference model: encoder and planner only.
    pub fn planner_only(cfg: &ModelConfig, seed: u64) -> Result<Model> {
        cfg.validate()?;
        let rng = Rng::new(seed);
        Ok(Model {
            cfg: cfg.clone(),
            arm: Arm::None,
            encoder: Encoder::new(cfg, &rng),
            planner: Planner::new(cfg, &rng),
            mask_token: None,
            rec: None,
            teacher: None,
            rec_zeros: RefCell::default(),
            full_teacher_latents: Default::default(),
        })
    }

    /// Every parameter of the online model (checkpoint order): encoder, mask token, planner,
    /// reconstruction.
    pub fn params(&self) -> Vec<&Param> {
        let mut p = self.encoder.params();
        p.extend(self.mask_token.as_ref());
        p.extend(self.planner.params());
        if let Some(r) = &self.rec {
            p.extend(r.params());
        }
        p
    }

    pub fn trainable(&self) -> Vec<&Param> {
        self.params().into_iter().filter(|p| p.trainable).collect()
    }

    /// The teacher's tensors and the online tensors they follow by EMA, pairwise.
    pub fn teacher_pairs(&self) -> Vec<(&Param, &Param)> {
        match &self.teacher {
            None => Vec::new(),
            Some(t) => t.params().into_iter().zip(self.encoder.params()).collect(),
        }
    }

    /// Re-copy the online encoder into the teacher (after loading a backbone, say).
    pub fn reset_teacher(&self) -> Result<()> {
        for (t, o) in self.teacher_pairs() {
            t.value.copy_from(&o.value)?;
        }
        Ok(())
    }

    fn rec_zeros_for(&self, n: usize, m: usize) -> Result<Tensor> {
        if let Some(z) = self.rec_zeros.borrow().get(&n) {
            return Ok(z.clone());
        }
        let z = Tensor::kept_u32(&vec![0; n * m], &[n, m])?;
        self.rec_zeros.borrow_mut().insert(n, z.clone());
        Ok(z)
    }

    /// Eval-mode planner on a batch: proposals of every head and the score logits.
    pub fn plan(&self, g: &Graph, images: &Tensor, ego: &Tensor) -> Result<planner::PlannerOut> {
        let cols = self.encoder.patch_cols(images)?;
        let scene = self.encoder.forward_scene(g, &cols, None)?;
        self.planner.forward(g, &scene, ego, None, None)
    }

    /// `plan`, also returning the encoder's outputs and the last ViT block's input
    /// (`Encoder::forward_traced`) for diagnostics.
    pub fn plan_traced(
        &self,
        g: &Graph,
        images: &Tensor,
        ego: &Tensor,
    ) -> Result<(planner::PlannerOut, encoder::EncoderOut, Var)> {
        let (enc, last_input) = self.encoder.forward_traced(g, images, None)?;
        let out = self.planner.forward(g, &enc.scene, ego, None, None)?;
        Ok((out, enc, last_input))
    }

    /// Selected proposal per sample and its trajectory [T, 3], from an eval-mode forward.
    pub fn select(&self, out: &planner::PlannerOut) -> Vec<(usize, Vec<f32>)> {
        let (logits, im) = out.selection_inputs();
        let props = out.proposals.last().expect("heads").value.to_vec();
        let (n, t) = (self.cfg.proposals, self.cfg.poses);
        logits
            .chunks_exact(n * 6)
            .zip(props.chunks_exact(n * t * 3))
            .enumerate()
            .map(|(b, (l, p))| {
                let im = im.as_ref().map(|im| &im[b * n..(b + 1) * n]);
                let i = planner::select(l, im, &self.cfg);
                let drawn = &p[i * t * 3..(i + 1) * t * 3];
                (i, targets::with_headings(drawn, t, self.cfg.headings))
            })
            .collect()
    }

    /// The training forward and every loss term of `arm` (docs/model.md#losses) on a batch
    /// on the GPU. `held_scorer_input` [B, N, T, 3] replaces the detached proposals as the
    /// scorer's input (gradient checks); `omega` is required for arms with reconstruction;
    /// `drop` enables dropout and drop-path; `score_targets` maps the detached final proposals [B, N, T, 3] (host) to
    /// the BCE targets (the PDM scorer, or fixed targets in a gradient check).
    pub fn losses(
        &self,
        g: &Graph,
        batch: &Batch,
        held_scorer_input: Option<&Tensor>,
        omega: Option<&OmegaTensors>,
        drop: Option<DropSeed>,
        score_targets: &mut dyn FnMut(&[f32]) -> Result<ScoreTargets>,
    ) -> Result<Losses> {
        let arm = self.arm;
        let reconstructs = arm.reconstructs();
        let (b, v) = (batch.images.shape()[0], self.cfg.views());
        let omega = match (reconstructs, omega) {
            (true, Some(o)) => Some(o),
            (true, None) => {
                return Err(crate::Error::Misuse(format!(
                    "model: arm {} needs Omega",
                    arm.name()
                )))
            }
            (false, _) => None,
        };
        // teacher first, on the clean images, on a graph of its own with nothing trainable;
        // its normalised patches are the online encoder's too. The reconstruction targets are
        // its patch outputs at Omega (every patch output only for a dump).
        let mut cols = None;
        let mut teacher_z = None;
        let targets_z = match (omega, &self.teacher) {
            (None, _) => None,
            (Some(_), None) => {
                return Err(crate::Error::Misuse(format!(
                    "model: arm {} needs a teacher; this model was built without one",
                    arm.name()
                )))
            }
            (Some(o), Some(t)) => {
                let _phase = gpu().phase("teacher");
                let c = self.encoder.patch_cols(&batch.images)?;
                let tg = Graph::new();
                let target = if self.full_teacher_latents.get() {
                    let z = t.forward_cols(&tg, &c, None)?.patches.value;
                    let target = tokens::gather_tokens(&z, &o.indices)?;
                    teacher_z = Some(z);
                    target
                } else {
                    t.forward_patch_rows(&tg, &c, &o.indices)?.value
                };
                cols = Some(c);
                Some(target)
            }
        };
        let mask = omega.map(|o| (&o.mask, self.mask_token.as_ref().expect("training model")));
        let enc = {
            let _phase = gpu().phase("encoder");
            let cols = match cols {
                Some(c) => c,
                None => self.encoder.patch_cols(&batch.images)?,
            };
            self.encoder.forward_scene(g, &cols, mask)?
        };
        let out = {
            let _phase = gpu().phase("planner");
            self.planner
                .forward(g, &enc, &batch.ego, drop, held_scorer_input)?
        };
        let _phase = gpu().phase("losses");
        let last = out.proposals.last().expect("heads");
        let (traj, _winner) = g.wta_l1_loss(last, &batch.expert)?;
        // the scorer's targets need the proposals on the host: the step's one readback
        let scorer_input = last.value.to_vec();
        let (logits, imitation) = out.selection_inputs();
        let st = score_targets(&scorer_input)?;
        let k = SUBSCORES.len();
        let n_scores = b * self.cfg.proposals * k;
        if st.targets.len() != n_scores || st.weights.len() != n_scores {
            return crate::error::shape_err(
                "score targets",
                format!(
                    "{} targets and {} weights for logits {:?}",
                    st.targets.len(),
                    st.weights.len(),
                    out.logits.shape()
                ),
            );
        }
        let shape = out.logits.shape().to_vec();
        let targets = Tensor::from_slice(&st.targets, &shape)?;
        // score = sum_k mean_(b,n) BCE_k over the samples with targets = 6 x the weighted mean
        // over all (b, n, k) (a weighted mean divides by the weight sum: a sample without
        // scene geometry, weight 0, is left out instead of counting as a zero loss)
        let weights = Tensor::from_slice(&st.weights, &shape)?;
        let mean = g.bce_with_logits(&out.logits, &targets, Some(&weights))?;
        let score = g.scale(&mean, k as f32)?;
        let (plan, im_loss) = match &out.imitation {
            None => (g.add(&traj, &score)?, None),
            Some(im) => {
                let shape = im.shape().to_vec();
                if st.imitation.len() != shape.iter().product::<usize>() {
                    return crate::error::shape_err(
                        "imitation targets",
                        format!("{} targets for logits {shape:?}", st.imitation.len()),
                    );
                }
                let im_targets = Tensor::from_slice(&st.imitation, &[b, self.cfg.proposals])?;
                let im = g.reshape(im, &[b, self.cfg.proposals])?;
                let im_loss = g.softmax_xent(&im, &im_targets)?;
                let plan = g.weighted_sum(&[(1.0, &traj), (1.0, &score), (1.0, &im_loss)])?;
                (plan, Some(im_loss.value))
            }
        };
        let mut per_score = Vec::with_capacity(k);
        for j in 0..k {
            let wj: Vec<f32> = st
                .weights
                .iter()
                .enumerate()
                .map(|(i, w)| if i % k == j { *w } else { 0.0 })
                .collect();
            let wj = Tensor::from_slice(&wj, &shape)?;
            per_score.push(loss::bce_with_logits(
                &out.logits.value,
                &targets,
                Some(&wj),
            )?);
        }
        let (total, rec) = match (&self.rec, omega, &targets_z) {
            (Some(r), Some(o), Some(target)) => {
                let _phase = gpu().phase("reconstruction");
                let pos = g.param(&self.encoder.pos_embed);
                let zeros = self.rec_zeros_for(b * v, o.indices.shape()[1])?;
                let z_hat = r.forward(g, &enc, &pos, &o.indices, &zeros)?;
                let rec = g.l1_loss(&z_hat, target, None)?;
                let total = g.weighted_sum(&[(1.0, &plan), (self.cfg.lambda_rec, &rec)])?;
                (total, Some(rec.value))
            }
            _ => (plan.clone(), None),
        };
        let mut terms = vec![
            ("total", total.value.clone()),
            ("plan", plan.value.clone()),
            ("traj", traj.value.clone()),
            ("score", score.value.clone()),
        ];
        terms.extend(
            per_score
                .into_iter()
                .enumerate()
                .map(|(j, t)| (LossTerms::score_name(j), t)),
        );
        if let Some(r) = rec {
            terms.push(("rec", r));
        }
        if let Some(im) = im_loss {
            terms.push(("score_im", im));
        }
        Ok(Losses {
            total,
            terms,
            scorer_input,
            logits,
            imitation,
            targets: st,
            teacher_z,
            proposals: out.proposals,
        })
    }
}
