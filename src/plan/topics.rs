//! The topics `ntr plan` adds, at each sample's log time, in the sample's `ego` frame.
use super::copy::{NewChannel, NewMessage};
use super::infer::SamplePlan;
use crate::data::mcap::{poses_in_frame, proposals_update, proto_schema, timestamp};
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

/// The three messages of one sample, on `channels()`.
pub fn messages(p: &SamplePlan) -> Result<Vec<NewMessage>> {
    let (t, ts) = (p.timestamp_ns, timestamp(p.timestamp_ns));
    let selected = poses_in_frame(&p.proposals[p.selected], ts);
    let update = proposals_update(
        &p.proposals,
        &p.scores,
        &brightness(&p.scores),
        p.selected,
        ts,
    );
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
