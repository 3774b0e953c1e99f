//! The planner-only model over one batch: every proposal of the last head, its sub-scores
//! and selection score, and the proposal the model selects.
use crate::autodiff::Graph;
use crate::data::loader::HostBatch;
use crate::data::{Pose2, Trajectory};
use crate::eval::from_flat;
use crate::model::planner::{selection_scores, sigmoid, SUBSCORES};
use crate::model::Model;
use crate::Result;

/// What the planner made of one sample.
#[derive(Clone, Debug, PartialEq)]
pub struct SamplePlan {
    pub timestamp_ns: u64,
    pub scene: String,
    /// The sample's ego pose in the log's world frame.
    pub ego_pose: Pose2,
    /// The last head's proposals, in the sample's ego frame.
    pub proposals: Vec<Trajectory>,
    /// Per proposal: sigmoid of the scorer's logits, in `SUBSCORES` order.
    pub subscores: Vec<[f32; SUBSCORES.len()]>,
    /// Per proposal: `planner::selection_score` (the selection rule's value).
    pub scores: Vec<f32>,
    /// The proposal `Model::select` picks.
    pub selected: usize,
}

pub fn plan_batch(model: &Model, hb: &HostBatch) -> Result<Vec<SamplePlan>> {
    let gb = hb.upload()?;
    let out = model.plan(&Graph::new(), &gb.images, &gb.ego)?;
    let selected = model.select(&out);
    let (logits, im) = out.selection_inputs();
    let props = out.proposals.last().expect("heads").value.to_vec();
    let cfg = &model.cfg;
    let (n, t3, k) = (cfg.proposals, cfg.poses * 3, SUBSCORES.len());
    let plans = hb
        .samples
        .iter()
        .zip(selected)
        .zip(logits.chunks_exact(n * k).zip(props.chunks_exact(n * t3)))
        .enumerate()
        .map(|(b, ((s, (selected, _)), (l, p)))| SamplePlan {
            timestamp_ns: s.timestamp_ns,
            scene: s.scene.clone(),
            ego_pose: s.ego.pose,
            proposals: p
                .chunks_exact(t3)
                .map(|f| from_flat(f, cfg.pose_dt))
                .collect(),
            subscores: l
                .chunks_exact(k)
                .map(|l| std::array::from_fn(|j| sigmoid(l[j])))
                .collect(),
            scores: selection_scores(l, im.as_ref().map(|im| &im[b * n..(b + 1) * n]), cfg),
            selected,
        })
        .collect();
    Ok(plans)
}
