//! The topics `ntr plan` adds, at each sample's log time, in the log's own ego frame (`ego`
//! in ntr logs, `base_link` in nuScenes-to-MCAP ones), or, for a log whose ego pose is only a
//! pose in a world frame, in that frame, placed with the sample's ego pose.
use super::copy::{NewChannel, NewMessage};
use super::infer::SamplePlan;
use crate::data::mcap::PoseFrame;
use crate::data::mcap::{pose3, poses_in_frame, proposals_update, proto_schema, timestamp};
use crate::data::{Pose2, Trajectory};
use crate::model::planner::SUBSCORES;
use crate::{Error, Result};
use foxglove::messages as fm;
use prost::Message as _;
use serde::Serialize;
use std::collections::BTreeMap;

/// `foxglove.PosesInFrame`: the selected proposal.
pub const SELECTED: &str = "/ntr/plan/selected";
/// `foxglove.SceneUpdate`: every proposal, coloured by its selection score.
pub const PROPOSALS: &str = "/ntr/plan/proposals";
/// Schema-less JSON: the proposals' sub-scores and selection scores, and the selected index.
pub const SCORES: &str = "/ntr/plan/scores";

/// The new channels, in the order of `messages`.
pub fn channels() -> Vec<NewChannel> {
    let proto = |topic, s: foxglove::Schema| NewChannel {
        topic,
        schema: Some((s.name, s.encoding, s.data.into_owned())),
        message_encoding: "protobuf",
    };
    vec![
        proto(SELECTED, proto_schema::<fm::PosesInFrame>()),
        proto(PROPOSALS, proto_schema::<fm::SceneUpdate>()),
        NewChannel {
            topic: SCORES,
            schema: None,
            message_encoding: "json",
        },
    ]
}

/// One proposal's scores: the sub-scores by name and `score`, the selection rule's value.
type Scores = BTreeMap<&'static str, f32>;

#[derive(Serialize)]
struct ScoresMsg<'a> {
    scene: &'a str,
    timestamp_ns: u64,
    selected: usize,
    /// The selected proposal's scores (for plotting without an index).
    selected_scores: Scores,
    proposals: Vec<Scores>,
}

/// Opacity weight per proposal: exp(score - best score), 1 for the best.
fn brightness(scores: &[f32]) -> Vec<f64> {
    let best = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    scores.iter().map(|&s| ((s - best) as f64).exp()).collect()
}

/// `tr` (in the frame of `ego`) in the frame `ego` is given in.
fn to_world(ego: Pose2, tr: &Trajectory) -> Trajectory {
    let (s, c) = ego.heading.sin_cos();
    Trajectory {
        dt: tr.dt,
        poses: tr
            .poses
            .iter()
            .map(|p| Pose2 {
                x: ego.x + c * p.x - s * p.y,
                y: ego.y + s * p.x + c * p.y,
                heading: crate::geom::wrap(ego.heading + p.heading),
            })
            .collect(),
    }
}

/// The three messages of one sample, on `channels()`, in `frame` (see the module docs).
pub fn messages(p: &SamplePlan, frame: &PoseFrame) -> Result<Vec<NewMessage>> {
    let (t, ts) = (p.timestamp_ns, timestamp(p.timestamp_ns));
    let chosen = &p.proposals[p.selected];
    let mut selected = match frame {
        PoseFrame::Ego(_) => poses_in_frame(chosen, ts),
        PoseFrame::World(_) => poses_in_frame(&to_world(p.ego_pose, chosen), ts),
    };
    let mut update = proposals_update(
        &p.proposals,
        &p.scores,
        &brightness(&p.scores),
        p.selected,
        ts,
    );
    let (PoseFrame::Ego(name) | PoseFrame::World(name)) = frame;
    selected.frame_id = name.clone();
    for e in &mut update.entities {
        e.frame_id = name.clone();
        if let PoseFrame::World(_) = frame {
            // the lines' points stay in the ego frame, drawn from the ego pose
            let q = p.ego_pose;
            for l in &mut e.lines {
                l.pose = Some(pose3(q.x as f64, q.y as f64, 0.0, q.heading));
            }
        }
    }
    let scores: Vec<Scores> = p
        .subscores
        .iter()
        .zip(&p.scores)
        .map(|(sub, &score)| {
            let mut m: Scores = SUBSCORES.iter().copied().zip(sub.iter().copied()).collect();
            m.insert("score", score);
            m
        })
        .collect();
    let json = serde_json::to_vec(&ScoresMsg {
        scene: &p.scene,
        timestamp_ns: t,
        selected: p.selected,
        selected_scores: scores[p.selected].clone(),
        proposals: scores,
    })
    .map_err(|e| Error::Data(format!("{SCORES} at log time {t}: {e}")))?;
    let msg = |channel, data| NewMessage {
        log_time: t,
        channel,
        data,
    };
    Ok(vec![
        msg(0, selected.encode_to_vec()),
        msg(1, update.encode_to_vec()),
        msg(2, json),
    ])
}
