//! `ntr eval`: planner-only inference of a training checkpoint over a split, scored against
//! the expert (ADE/FDE), the raters (RFS) and the scene geometry (PDMS), next to a
//! constant-velocity baseline and the expert itself on the same samples.
//!
//! PDMS: each trajectory is scored in one `score_proposals` call together with the expert,
//! and its own scores are kept. EP is relative to the best valid progress of that call, so
//! the expert plays the part of NAVSIM's PDM-Closed reference; scored alone, EP would be 1
//! for any valid trajectory that moves 5 m.
mod table;

use crate::autodiff::Graph;
use crate::checkpoint::Checkpoint;
use crate::data::{Pose2, Sample, Trajectory};
use crate::metrics::{pdm, rfs};
use crate::model::{Config, Model};
use crate::refine::{refine, RefineStatus};
use crate::train::{data, state};
use crate::{Error, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

pub use table::render;

/// A training checkpoint and the split it runs on: the arguments `eval` and `diagnose` share.
#[derive(clap::Args, Clone, Debug)]
pub struct CheckpointSplit {
    /// Training checkpoint (`step-*.safetensors` of `ntr train`).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Dataset root (default: the checkpoint config's data, else the embedded dataset).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Split folder under the data root.
    #[arg(long, default_value = "test")]
    pub split: String,
}

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    #[command(flatten)]
    pub on: CheckpointSplit,
    /// Refine the selected trajectory with the comfort QP and report before and after.
    #[arg(long)]
    pub refine: bool,
    /// Inference batch size.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Where to write the JSON report.
    #[arg(long, default_value = "report.json")]
    pub out: PathBuf,
}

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
    /// Rows: `model`, `model+qp` (with `--refine`), `constant-velocity`, `expert`.
    pub rows: Vec<Row>,
    pub refine: Option<RefineCounts>,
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

    /// Score `traj` on `s`; returns the RFS horizons used (when the sample has raters).
    fn add(&mut self, traj: &Trajectory, s: &Sample, second_idx: &[usize]) -> Result<Vec<f32>> {
        let d = displacements(traj, &s.expert);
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
        if let Some(g) = &s.geometry {
            let sc = pdm::score_proposals(g, &s.ego, &[traj.clone(), s.expert.clone()])[0];
            let p = &mut self.pdm;
            p.nc += sc.nc as f64;
            p.dac += sc.dac as f64;
            p.ddc += sc.ddc as f64;
            p.ttc += sc.ttc as f64;
            p.ep += sc.ep as f64;
            p.comfort += sc.c as f64;
            p.pdms += sc.pdms as f64;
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
            },
            pdm_samples: self.pdm_n,
        }
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// L2 distance per pose between two trajectories of the same length.
fn displacements(a: &Trajectory, b: &Trajectory) -> Vec<f64> {
    a.poses
        .iter()
        .zip(&b.poses)
        .map(|(p, q)| ((p.x - q.x) as f64).hypot((p.y - q.y) as f64))
        .collect()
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

/// Ego speed held, straight along the current heading.
fn constant_velocity(s: &Sample, poses: usize, dt: f32) -> Trajectory {
    let v = s.ego.velocity[0].hypot(s.ego.velocity[1]);
    Trajectory {
        dt,
        poses: (1..=poses)
            .map(|k| Pose2 {
                x: v * k as f32 * dt,
                y: 0.0,
                heading: 0.0,
            })
            .collect(),
    }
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

/// A sample the model cannot be scored on, named with what differs from the config.
pub(crate) fn check_fits(s: &Sample, cfg: &Config, origin: &str) -> Result<()> {
    let m = &cfg.model;
    let cams: Vec<&str> = s.cameras.iter().map(|c| c.calib.name.as_str()).collect();
    let differs = |what: String| {
        Err(Error::Data(format!(
            "{origin}: sample {} at {} ns does not fit the checkpoint's config: {what}",
            s.scene, s.timestamp_ns
        )))
    };
    if cams.len() != m.views() {
        return differs(format!("cameras {cams:?}, config has {:?}", m.cameras));
    }
    if s.expert.poses.len() != m.poses || (s.expert.dt - m.pose_dt).abs() > 1e-4 {
        return differs(format!(
            "expert horizon {} poses at {} s, config has {} at {} s",
            s.expert.poses.len(),
            s.expert.dt,
            m.poses,
            m.pose_dt
        ));
    }
    Ok(())
}

/// The training checkpoint's config and its planner-only model with the checkpoint's weights.
pub fn load_planner(ck_path: &Path) -> Result<(Config, Model)> {
    let ck = Checkpoint::load(ck_path)?;
    let cfg = state::config_of(&ck)?;
    let model = Model::planner_only(&cfg.model, cfg.train.seed)?;
    state::load_model(&ck, &model)?;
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
) -> Result<EvalReport> {
    let Opened {
        cfg,
        model,
        root,
        loader,
    } = open(ck_path, data, split, batch)?;
    let (t, dt) = (cfg.model.poses, cfg.model.pose_dt);
    let (second_idx, seconds) = whole_seconds(t, dt);
    let origin = format!("{} ({split})", root.display());

    let mut accs = vec![Acc::new("model", seconds.len())];
    if refine_qp {
        accs.push(Acc::new("model+qp", seconds.len()));
    }
    accs.push(Acc::new("constant-velocity", seconds.len()));
    accs.push(Acc::new("expert", seconds.len()));
    let mut counts = RefineCounts::default();
    let (mut rfs_horizons, mut infer_s, mut n) = (vec![], 0.0f64, 0usize);
    for hb in loader.epoch(0) {
        let hb = hb?;
        for s in &hb.samples {
            check_fits(s, &cfg, &origin)?;
        }
        let gb = hb.upload()?;
        let t0 = Instant::now();
        let out = model.plan(&Graph::new(), &gb.images, &gb.ego)?;
        let selected = model.select(&out);
        infer_s += t0.elapsed().as_secs_f64();
        for (s, (_, flat)) in hb.samples.iter().zip(&selected) {
            let raw = from_flat(flat, dt);
            let mut trajs = vec![raw.clone()];
            if refine_qp {
                let r = refine(&raw, &s.ego, &pdm::COMFORT);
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
                trajs.push(r.trajectory);
            }
            trajs.push(constant_velocity(s, t, dt));
            trajs.push(s.expert.clone());
            for (acc, traj) in accs.iter_mut().zip(&trajs) {
                let h = acc.add(traj, s, &second_idx)?;
                if !h.is_empty() {
                    rfs_horizons = h;
                }
            }
            n += 1;
        }
    }
    if n == 0 {
        return Err(Error::Data(format!("{origin}: no samples to evaluate")));
    }
    Ok(EvalReport {
        checkpoint: ck_path.display().to_string(),
        data: root.display().to_string(),
        split: split.to_string(),
        samples: n,
        pose_dt: dt,
        poses: t,
        rfs_horizons,
        rows: accs.iter().map(|a| a.row(&seconds)).collect(),
        refine: refine_qp.then_some(counts),
        samples_per_s: n as f64 / infer_s.max(1e-9),
    })
}

/// `ntr eval`: evaluate, print the table, write the JSON report.
pub fn run(args: &EvalArgs) -> Result<i32> {
    let report = evaluate(
        &args.on.checkpoint,
        args.on.data.as_deref(),
        &args.on.split,
        args.refine,
        args.batch,
    )?;
    print!("{}", render(&report));
    let json = serde_json::to_string_pretty(&report)
        .map_err(|e| Error::Config(format!("eval report: {e}")))?;
    crate::checkpoint::write_atomic(&args.out, json.as_bytes())?;
    println!("report: {}", args.out.display());
    Ok(0)
}
