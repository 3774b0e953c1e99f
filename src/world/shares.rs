//! What each generated sample shows, from the world and the expert's plan over the sample's
//! horizon, counted for `dataset.json` and `gen-data` (docs/world.md#behaviour-shares).
use super::config::WorldConfig;
use super::plan::SceneInfo;
use super::types::{GateKind, Lead, EGO_S0, EGO_SIZE};
use crate::data::Trajectory;

/// Samples showing each behaviour (one sample may show several).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Behaviours {
    pub samples: usize,
    /// Stands (< 0.3 m/s) within 8 m before its stop line while its light is not green.
    pub stop_at_red: usize,
    /// At rest at t0 and more than 2 m on by the horizon.
    pub from_standstill: usize,
    /// Stands (< 0.5 m/s) within 8 m before a crosswalk while its pedestrian crosses.
    pub yield_pedestrian: usize,
    /// A lead in the ego lane less than 25 m ahead (bumper to bumper) at t0.
    pub follow: usize,
    /// A vehicle starts to enter the ego lane within the horizon, less than 25 m ahead.
    pub cut_in: usize,
    /// The drive line leaves the lane centre within the horizon to pass a partial blockage.
    pub nudge: usize,
    /// The expert turns more than 30 degrees at an intersection within the horizon.
    pub turn: usize,
}

/// Bumper-to-bumper gap counted as following (m).
const NEAR: f32 = 25.0;

impl Behaviours {
    pub fn add(&mut self, o: &Behaviours) {
        self.samples += o.samples;
        self.stop_at_red += o.stop_at_red;
        self.from_standstill += o.from_standstill;
        self.yield_pedestrian += o.yield_pedestrian;
        self.follow += o.follow;
        self.cut_in += o.cut_in;
        self.nudge += o.nudge;
        self.turn += o.turn;
    }

    /// (name, count) pairs in a fixed order.
    pub fn named(&self) -> [(&'static str, usize); 7] {
        [
            ("stop_at_red", self.stop_at_red),
            ("from_standstill", self.from_standstill),
            ("yield_pedestrian", self.yield_pedestrian),
            ("follow", self.follow),
            ("cut_in", self.cut_in),
            ("nudge", self.nudge),
            ("turn", self.turn),
        ]
    }

    pub fn to_json(&self) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        m.insert("samples".into(), self.samples.into());
        for (name, n) in self.named() {
            m.insert(name.into(), n.into());
        }
        serde_json::Value::Object(m)
    }
}

/// The behaviours of the sample at fine step `k` whose expert trajectory is `expert`.
pub fn of_sample(info: &SceneInfo, k: usize, cfg: &WorldConfig, expert: &Trajectory) -> Behaviours {
    let (w, p) = (&info.world, &info.plan);
    let ke = (k + cfg.horizon * info.substeps).min(w.steps);
    let at = |j: usize| EGO_S0 + p.s[j];
    let stands_before = |kind: GateKind, v_max: f32| {
        w.gates.iter().filter(|g| g.kind == kind).any(|g| {
            (k..=ke)
                .any(|j| g.blocked[j] && p.v[j] < v_max && (-0.5..=8.0).contains(&(g.s - at(j))))
        })
    };
    let gap = |lead: &Lead, j: usize| {
        lead.s[j] - at(j) - (w.agents[lead.agent].length + EGO_SIZE[0]) / 2.0
    };
    let turned = expert
        .poses
        .last()
        .is_some_and(|l| l.heading.to_degrees().abs() > 30.0);
    let flag = |b: bool| b as usize;
    Behaviours {
        samples: 1,
        stop_at_red: flag(stands_before(GateKind::Light, 0.3)),
        from_standstill: flag(p.v[k] < 0.3 && p.s[ke] - p.s[k] > 2.0),
        yield_pedestrian: flag(stands_before(GateKind::Crosswalk, 0.5)),
        follow: flag(
            w.leads
                .iter()
                .any(|l| k >= l.from && (0.0..NEAR).contains(&gap(l, k))),
        ),
        cut_in: flag(w.leads.iter().any(|l| {
            l.from > 0 && (k..=ke).contains(&l.from) && (0.0..NEAR).contains(&gap(l, l.from))
        })),
        nudge: flag(
            w.nudges
                .iter()
                .any(|n| n.s_in < at(ke) && n.s_out + n.len_out > at(k)),
        ),
        turn: flag(w.turn.is_some() && turned),
    }
}
