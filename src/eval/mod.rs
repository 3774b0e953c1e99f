//! `ntr eval`: planner-only inference of a training checkpoint over a split, scored against
//! the expert (ADE/FDE), the raters (RFS) and the scene geometry (PDMS), next to the
//! model's own best proposals, a constant-velocity baseline and the expert itself on the
//! same samples, with the scorer's AUC per sub-score and the selected proposal indices.
//!
//! PDMS is NAVSIM's (`pdm::Scorer`): every trajectory simulated, EP against the expert's
//! simulated progress (the part NAVSIM's PDM-Closed reference plays). ADE, FDE and RFS are on
//! the trajectory as drawn.
pub mod baselines;
mod table;

use crate::autodiff::Graph;
use crate::checkpoint::Checkpoint;
use crate::data::loader::HostBatch;
use crate::data::{Pose2, Sample, Trajectory};
use crate::metrics::ade::{displacements, mean_displacement};
use crate::metrics::auc::auc;
use crate::metrics::pdm::{self, PdmScores};
use crate::metrics::rfs;
use crate::model::{data, saved};
use crate::model::{planner, targets, Config, Model, SUBSCORES};
use crate::refine::{refine, RefineStatus};
use crate::{Error, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

pub use table::render;

/// Means over samples of the PDM sub-scores (`metrics::pdm`).
#[derive(Clone, Copy, Debug, Default, Serialize, PartialEq)]
pub struct PdmMeans {
    pub nc: f64,
    pub dac: f64,
    pub ddc: f64,
    pub ttc: f64,
    pub ep: f64,
    pub comfort: f64,
    pub pdms: f64,
    /// `PdmScores::track_error`: how far the simulated course strays from the drawn poses (m).
    pub track_error: f64,
}

/// One planner's scores over the evaluated samples.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Row {
    pub name: String,
    /// (s, metres): mean L2 over the poses up to each whole second the data has.
    pub ade: Vec<(f32, f64)>,
    /// Mean L2 over every pose, and at the last pose.
    pub ade_all: f64,
    pub fde: f64,
    /// Mean RFS over samples with raters (`rfs_samples`).
    pub rfs: f64,
    pub rfs_samples: usize,
    /// Mean PDM scores over samples with scene geometry (`pdm_samples`).
    pub pdm: PdmMeans,
    pub pdm_samples: usize,
}

/// What `--refine` did to the model's selected trajectories.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct RefineCounts {
    pub refined: usize,
    pub infeasible: usize,
    pub failed: usize,
    /// The first infeasible or failed sample's reason (scene, time and `RefineStatus` text).
    pub first_reason: Option<String>,
}

/// How the scorer's predictions for every proposal compare with the PDM targets of those
/// proposals (`model::targets`), per sub-score in `SUBSCORES` order.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct ScorerReport {
    /// AUC of sigmoid(logit) against target >= 0.5 over all proposals of all samples
    /// (`None` where the targets are all one class).
    pub auc: Vec<Option<f64>>,
    /// Share of proposals whose target is >= 0.5.
    pub positive: Vec<f64>,
    /// Mean |sigmoid(logit) - target|.
    pub mae: Vec<f64>,
    pub proposals: usize,
}

/// Sums over samples behind `Reach`: ties and their mean ADE, samples with no scoring
/// proposal, samples with a proposal nearer than constant velocity and, over those, the
/// max PDMS of all proposals and of the near ones.
#[derive(Default)]
struct ReachSums {
    samples: usize,
    ties: usize,
    tie_ade: f64,
    zero: usize,
    near: usize,
    best: f64,
    near_best: f64,
}

impl ReachSums {
    /// One sample: its proposals' displacements from the expert and true PDMS, and constant
    /// velocity's displacement. Returns the proposals that share the maximum PDMS.
    fn add(&mut self, ades: &[f64], pdms: &[f64], cv_ade: f64) -> Vec<usize> {
        let best = pdms.iter().copied().fold(f64::MIN, f64::max);
        let ties: Vec<usize> = (0..pdms.len())
            .filter(|&j| pdms[j] >= best - 1e-6)
            .collect();
        let near_best = (0..pdms.len())
            .filter(|&j| ades[j] < cv_ade)
            .map(|j| pdms[j])
            .max_by(f64::total_cmp);
        self.samples += 1;
        self.ties += ties.len();
        self.tie_ade += ties.iter().map(|&j| ades[j]).sum::<f64>() / ties.len() as f64;
        self.zero += usize::from(best <= 0.0);
        if let Some(nb) = near_best {
            self.near += 1;
            self.best += best;
            self.near_best += nb;
        }
        ties
    }
}

/// Which proposal index the selection picked, over the evaluated samples.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct SelectionReport {
    /// Samples per proposal index.
    pub counts: Vec<usize>,
    /// Indices picked at least once.
    pub distinct: usize,
    /// What any selection by true PDMS can reach (`Reach`), from the targets of every sample.
    pub reach: Reach,
    /// A model with an imitation head: the selection at other imitation weights w_im (the
    /// rule's one free weight), each with its mean ADE over all poses and PDMS (0-1).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub imitation_sweep: Vec<SweepPoint>,
}

/// The selection with w_im = `weight` over the evaluated samples (`SelectionReport`).
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct SweepPoint {
    pub weight: f32,
    pub ade: f64,
    pub pdms: f64,
}

/// The imitation weights `eval` sweeps (with the config's own).
pub const IMITATION_SWEEP: [f32; 7] = [0.0, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0];

/// Where selecting by PDMS can land, measured on the true (simulated) scores: whether the
/// best-scoring proposals are near the expert. Why eval prints it: when the max-PDMS proposal
/// is far from the expert, no scorer, however good, brings the selection's ADE down.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct Reach {
    /// Samples with true scores.
    pub samples: usize,
    /// Mean number of proposals that share their sample's maximum PDMS (the `max-PDMS
    /// proposal` row takes the one nearest the expert among them: the rule's best case).
    pub max_pdms_ties: f64,
    /// Mean displacement from the expert (m, all poses) averaged over those tied proposals:
    /// what a perfect scorer that picks among equals at random would reach.
    pub tie_ade: f64,
    /// Share of samples where no proposal scores above 0.
    pub zero_share: f64,
    /// Share of samples with a proposal nearer the expert (mean displacement) than constant
    /// velocity is.
    pub near_share: f64,
    /// Mean maximum PDMS over all proposals, and over the proposals nearer the expert than
    /// constant velocity, both over the samples that have such a proposal: the PDMS a
    /// selection gives up to beat constant velocity on ADE.
    pub max_pdms: f64,
    pub near_max_pdms: f64,
}

impl SelectionReport {
    /// The most picked indices with their share of samples, most picked first.
    pub fn top(&self, k: usize) -> Vec<(usize, f64)> {
        let total = self.counts.iter().sum::<usize>().max(1) as f64;
        let mut idx: Vec<usize> = (0..self.counts.len()).collect();
        idx.sort_by(|&a, &b| self.counts[b].cmp(&self.counts[a]).then(a.cmp(&b)));
        idx.into_iter()
            .take(k)
            .filter(|&i| self.counts[i] > 0)
            .map(|i| (i, self.counts[i] as f64 / total))
            .collect()
    }
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct EvalReport {
    pub checkpoint: String,
    pub data: String,
    pub split: String,
    pub samples: usize,
    pub pose_dt: f32,
    pub poses: usize,
    /// Horizons (s) the RFS averages: `[3, 5]`, fewer when the data is shorter than 5 s.
    pub rfs_horizons: Vec<f32>,
    /// Rows: `model` (the selected proposal), `model+qp` (with `--refine`), `min-ADE
    /// proposal` and `max-PDMS proposal` (the model's best proposal by each: what a perfect
    /// selection would reach; among equal PDMS the one nearest the expert), `constant-velocity`, `expert`.
    pub rows: Vec<Row>,
    pub refine: Option<RefineCounts>,
    pub scorer: ScorerReport,
    pub selection: SelectionReport,
    /// Model inference (forward and selection) samples per second of wall time.
    pub samples_per_s: f64,
}

impl EvalReport {
    pub fn row(&self, name: &str) -> Option<&Row> {
        self.rows.iter().find(|r| r.name == name)
    }

    pub fn rfs_truncated(&self) -> bool {
        self.rfs_horizons.len() < rfs::HORIZONS.len()
    }
}

/// Per-sample scores summed into a `Row`.
struct Acc {
    name: &'static str,
    ade_at: Vec<f64>,
    ade_all: f64,
    fde: f64,
    n: usize,
    rfs: f64,
    rfs_n: usize,
    pdm: PdmMeans,
    pdm_n: usize,
}

impl Acc {
    fn new(name: &'static str, seconds: usize) -> Acc {
        Acc {
            name,
            ade_at: vec![0.0; seconds],
            ade_all: 0.0,
            fde: 0.0,
            n: 0,
            rfs: 0.0,
            rfs_n: 0,
            pdm: PdmMeans::default(),
            pdm_n: 0,
        }
    }

    /// Add `traj` on `s` with its PDM scores (when the sample has geometry); returns the RFS
    /// horizons used (when the sample has raters).
    fn add(
        &mut self,
        traj: &Trajectory,
        s: &Sample,
        sc: Option<&PdmScores>,
        second_idx: &[usize],
    ) -> Result<Vec<f32>> {
        let d = displacements(&traj.poses, &s.expert.poses);
        for (acc, &k) in self.ade_at.iter_mut().zip(second_idx) {
            *acc += mean(&d[..=k]);
        }
        self.ade_all += mean(&d);
        self.fde += *d.last().unwrap_or(&0.0);
        self.n += 1;
        let mut horizons = vec![];
        if !s.raters.is_empty() {
            let r = rfs::sample_rfs(traj, s)?;
            self.rfs += r.score as f64;
            self.rfs_n += 1;
            horizons = r.horizons;
        }
        if let Some(sc) = sc {
            let p = &mut self.pdm;
            p.nc += sc.nc as f64;
            p.dac += sc.dac as f64;
            p.ddc += sc.ddc as f64;
            p.ttc += sc.ttc as f64;
            p.ep += sc.ep as f64;
            p.comfort += sc.c as f64;
            p.pdms += sc.pdms as f64;
            p.track_error += sc.track_error as f64;
            self.pdm_n += 1;
        }
        Ok(horizons)
    }

    fn row(&self, seconds: &[f32]) -> Row {
        let k = |n: usize| n.max(1) as f64;
        let (n, m) = (k(self.n), k(self.pdm_n));
        let p = &self.pdm;
        Row {
            name: self.name.to_string(),
            ade: seconds
                .iter()
                .zip(&self.ade_at)
                .map(|(&s, a)| (s, a / n))
                .collect(),
            ade_all: self.ade_all / n,
            fde: self.fde / n,
            rfs: self.rfs / k(self.rfs_n),
            rfs_samples: self.rfs_n,
            pdm: PdmMeans {
                nc: p.nc / m,
                dac: p.dac / m,
                ddc: p.ddc / m,
                ttc: p.ttc / m,
                ep: p.ep / m,
                comfort: p.comfort / m,
                pdms: p.pdms / m,
                track_error: p.track_error / m,
            },
            pdm_samples: self.pdm_n,
        }
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// Indices of the poses at whole seconds (pose k is at (k + 1) dt), and those seconds.
fn whole_seconds(poses: usize, dt: f32) -> (Vec<usize>, Vec<f32>) {
    (0..poses)
        .filter_map(|k| {
            let t = (k + 1) as f32 * dt;
            ((t - t.round()).abs() < 1e-4 && t.round() >= 1.0).then_some((k, t.round()))
        })
        .unzip()
}

pub(crate) fn from_flat(flat: &[f32], dt: f32) -> Trajectory {
    Trajectory {
        dt,
        poses: flat
            .chunks_exact(3)
            .map(|p| Pose2 {
                x: p[0],
                y: p[1],
                heading: p[2],
            })
            .collect(),
    }
}

/// The running sums of an evaluation: `add` one batch at a time, then `report` (`ntr eval`
/// over a split, the validation of `ntr train` over its first samples).
pub struct Evaluation {
    poses: usize,
    dt: f32,
    second_idx: Vec<usize>,
    seconds: Vec<f32>,
    refine: Option<RefineCounts>,
    /// The model has an imitation head: rows for each half of its selection rule.
    imitates: bool,
    accs: Vec<Acc>,
    /// Per sub-score: (sigmoid(logit), target) of every scored proposal.
    scorer: Vec<Vec<(f32, f32)>>,
    selected: Vec<usize>,
    /// Sums behind `Reach`.
    reach: ReachSums,
    /// Per `IMITATION_SWEEP` weight: (sum of ADE, sum of PDMS, samples with scores).
    sweep: Vec<(f64, f64, usize)>,
    rfs_horizons: Vec<f32>,
    infer_s: f64,
    pub samples: usize,
}

impl Evaluation {
    pub fn new(cfg: &crate::model::ModelConfig, refine_qp: bool) -> Evaluation {
        let (poses, dt) = (cfg.poses, cfg.pose_dt);
        let (second_idx, seconds) = whole_seconds(poses, dt);
        let mut names = vec!["model"];
        if refine_qp {
            names.push("model+qp");
        }
        names.extend(["min-ADE proposal", "max-PDMS proposal"]);
        if cfg.imitates() {
            names.extend(["sub-scores only", "imitation only"]);
        }
        names.extend(["constant-velocity", "expert"]);
        Evaluation {
            poses,
            dt,
            accs: names.iter().map(|n| Acc::new(n, seconds.len())).collect(),
            second_idx,
            seconds,
            refine: refine_qp.then(RefineCounts::default),
            imitates: cfg.imitates(),
            scorer: vec![Vec::new(); SUBSCORES.len()],
            selected: vec![0; cfg.proposals],
            reach: ReachSums::default(),
            sweep: vec![(0.0, 0.0, 0); IMITATION_SWEEP.len()],
            rfs_horizons: vec![],
            infer_s: 0.0,
            samples: 0,
        }
    }

    /// Plan `hb` with the eval-mode `model` and score every sample of it.
    pub fn add(&mut self, model: &Model, hb: &HostBatch) -> Result<()> {
        let gb = hb.upload()?;
        let t0 = Instant::now();
        let out = model.plan(&Graph::new(), &gb.images, &gb.ego)?;
        let selected = model.select(&out);
        self.infer_s += t0.elapsed().as_secs_f64();
        let (logits, im) = out.selection_inputs();
        let props = out.proposals.last().expect("heads").value.to_vec();
        let (n, dt) = (model.cfg.proposals, self.dt);
        // the model's config at each swept imitation weight
        let sweep_cfgs: Vec<crate::model::ModelConfig> = IMITATION_SWEEP
            .iter()
            .map(|w| crate::model::ModelConfig {
                imitation_weight: *w,
                ..model.cfg.clone()
            })
            .collect();
        // per sample: its proposals, then the refined selection (with --refine), constant
        // velocity and the expert, all scored in one parallel pass
        let mut sets = targets::proposal_sets(&props, &model.cfg);
        for (set, (s, (_, flat))) in sets.iter_mut().zip(hb.samples.iter().zip(&selected)) {
            if let Some(counts) = &mut self.refine {
                let r = refine(&from_flat(flat, dt), &s.ego, &pdm::COMFORT);
                let why = match &r.status {
                    RefineStatus::Refined { .. } => {
                        counts.refined += 1;
                        None
                    }
                    RefineStatus::Infeasible(w) => {
                        counts.infeasible += 1;
                        Some(w)
                    }
                    RefineStatus::Failed(w) => {
                        counts.failed += 1;
                        Some(w)
                    }
                };
                if let (None, Some(w)) = (&counts.first_reason, why) {
                    counts.first_reason =
                        Some(format!("{} at {} ns: {w}", s.scene, s.timestamp_ns));
                }
                set.push(r.trajectory);
            }
            set.push(baselines::constant_velocity(s));
            set.push(s.expert.clone());
        }
        let scores = targets::score_sets(&hb.samples, &sets);
        for (b, (s, (sel, _))) in hb.samples.iter().zip(&selected).enumerate() {
            let (set, sc) = (&sets[b], scores[b].as_deref());
            if let Some(sc) = sc {
                for (j, p) in sc[..n].iter().enumerate() {
                    let row = targets::target_row(p);
                    let l = &logits[(b * n + j) * 6..(b * n + j + 1) * 6];
                    for k in 0..SUBSCORES.len() {
                        self.scorer[k].push((planner::sigmoid(l[k]), row[k]));
                    }
                }
            }
            self.selected[*sel] += 1;
            // every trajectory's mean displacement from the expert, once
            let ades: Vec<f64> = set
                .iter()
                .map(|t| mean_displacement(&t.poses, &s.expert.poses))
                .collect();
            let nearest = |js: &mut dyn Iterator<Item = usize>| {
                js.min_by(|&a, &b| ades[a].total_cmp(&ades[b])).unwrap_or(0)
            };
            let min_ade = nearest(&mut (0..n));
            let max_pdms = match sc {
                Some(sc) => {
                    let pdms: Vec<f64> = sc[..n].iter().map(|p| p.pdms as f64).collect();
                    let ties = self.reach.add(&ades[..n], &pdms, ades[set.len() - 2]);
                    nearest(&mut ties.into_iter())
                }
                None => *sel,
            };
            // rows in `Evaluation::new`'s order: model, [model+qp], min-ADE, max-PDMS,
            // [sub-scores only, imitation only], cv, expert
            let mut rows: Vec<usize> = vec![*sel];
            if self.refine.is_some() {
                rows.push(n);
            }
            rows.extend([min_ade, max_pdms]);
            if let (true, Some(im)) = (self.imitates, &im) {
                let l = &logits[b * n * 6..(b + 1) * n * 6];
                let im = &im[b * n..(b + 1) * n];
                rows.push(planner::select(l, None, &model.cfg));
                rows.push((0..n).max_by(|&i, &j| im[i].total_cmp(&im[j])).unwrap_or(0));
                if let Some(sc) = sc {
                    for (cfg, acc) in sweep_cfgs.iter().zip(&mut self.sweep) {
                        let j = planner::select(l, Some(im), cfg);
                        *acc = (acc.0 + ades[j], acc.1 + sc[j].pdms as f64, acc.2 + 1);
                    }
                }
            }
            rows.extend([set.len() - 2, set.len() - 1]);
            for (acc, &j) in self.accs.iter_mut().zip(&rows) {
                let h = acc.add(&set[j], s, sc.map(|sc| &sc[j]), &self.second_idx)?;
                if !h.is_empty() {
                    self.rfs_horizons = h;
                }
            }
            self.samples += 1;
        }
        Ok(())
    }

    /// The scorer's predictions against the targets, per sub-score.
    pub fn scorer_report(&self) -> ScorerReport {
        let mut r = ScorerReport {
            proposals: self.scorer[0].len(),
            ..Default::default()
        };
        for pairs in &self.scorer {
            let scores: Vec<f32> = pairs.iter().map(|p| p.0).collect();
            let labels: Vec<bool> = pairs.iter().map(|p| p.1 >= 0.5).collect();
            let k = pairs.len().max(1) as f64;
            r.auc.push(auc(&scores, &labels));
            r.positive
                .push(labels.iter().filter(|&&l| l).count() as f64 / k);
            r.mae
                .push(pairs.iter().map(|p| (p.0 - p.1).abs() as f64).sum::<f64>() / k);
        }
        r
    }

    fn reach(&self) -> Reach {
        let r = &self.reach;
        let per = |x: f64, k: usize| x / k.max(1) as f64;
        Reach {
            samples: r.samples,
            max_pdms_ties: per(r.ties as f64, r.samples),
            tie_ade: per(r.tie_ade, r.samples),
            zero_share: per(r.zero as f64, r.samples),
            near_share: per(r.near as f64, r.samples),
            max_pdms: per(r.best, r.near),
            near_max_pdms: per(r.near_best, r.near),
        }
    }

    pub fn report(&self, checkpoint: &str, data: &str, split: &str) -> EvalReport {
        EvalReport {
            checkpoint: checkpoint.to_string(),
            data: data.to_string(),
            split: split.to_string(),
            samples: self.samples,
            pose_dt: self.dt,
            poses: self.poses,
            rfs_horizons: self.rfs_horizons.clone(),
            rows: self.accs.iter().map(|a| a.row(&self.seconds)).collect(),
            refine: self.refine.clone(),
            scorer: self.scorer_report(),
            selection: SelectionReport {
                distinct: self.selected.iter().filter(|&&c| c > 0).count(),
                counts: self.selected.clone(),
                reach: self.reach(),
                imitation_sweep: match self.imitates {
                    true => IMITATION_SWEEP
                        .iter()
                        .zip(&self.sweep)
                        .map(|(w, (a, p, k))| SweepPoint {
                            weight: *w,
                            ade: a / (*k).max(1) as f64,
                            pdms: p / (*k).max(1) as f64,
                        })
                        .collect(),
                    false => Vec::new(),
                },
            },
            samples_per_s: self.samples as f64 / self.infer_s.max(1e-9),
        }
    }
}

/// The training checkpoint's config and its planner-only model with the checkpoint's weights.
pub fn load_planner(ck_path: &Path) -> Result<(Config, Model)> {
    let ck = Checkpoint::load(ck_path)?;
    let cfg = saved::config_of(&ck)?;
    let model = Model::planner_only(&cfg.model, cfg.train.seed)?;
    saved::load_model(&ck, &model)?;
    Ok((cfg, model))
}

/// A training checkpoint's planner-only model and an unshuffled loader over a split.
pub(crate) struct Opened {
    pub cfg: Config,
    pub model: Model,
    pub root: PathBuf,
    pub loader: crate::data::loader::Loader,
}

/// Load the planner-only model of the checkpoint at `ck_path` and a loader over `split` of
/// `data` (default: the config's data, else the embedded dataset).
pub(crate) fn open(
    ck_path: &Path,
    data: Option<&Path>,
    split: &str,
    batch: usize,
) -> Result<Opened> {
    let (cfg, model) = load_planner(ck_path)?;
    let root = data::data_root(&cfg, data)?;
    let loader = data::loader(&cfg, &root, split, batch.max(1), false)?;
    Ok(Opened {
        cfg,
        model,
        root,
        loader,
    })
}

/// Evaluate the checkpoint at `ck_path` on `split` of `data` (default: the config's data,
/// else the embedded dataset).
pub fn evaluate(
    ck_path: &Path,
    data: Option<&Path>,
    split: &str,
    refine_qp: bool,
    batch: usize,
    max_samples: Option<usize>,
) -> Result<EvalReport> {
    let Opened {
        cfg,
        model,
        root,
        loader,
    } = open(ck_path, data, split, batch)?;
    let origin = format!("{} ({split})", root.display());
    let mut ev = Evaluation::new(&cfg.model, refine_qp);
    for hb in loader.epoch(0) {
        let hb = hb?;
        for s in &hb.samples {
            cfg.model.check_fits(s, &origin)?;
        }
        ev.add(&model, &hb)?;
        if max_samples.is_some_and(|m| ev.samples >= m) {
            break;
        }
    }
    if ev.samples == 0 {
        return Err(Error::Data(format!("{origin}: no samples to evaluate")));
    }
    Ok(ev.report(
        &ck_path.display().to_string(),
        &root.display().to_string(),
        split,
    ))
}
