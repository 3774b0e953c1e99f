//! A pose stream of one source, interpolated in time.
use crate::data::sample::*;
use crate::geom::wrap;
use std::collections::BTreeMap;

/// Time-sorted poses of one source, interpolated linearly (heading unwrapped).
#[derive(Default)]
pub(super) struct PoseTrack(pub(super) BTreeMap<u64, Pose2>);

pub(super) fn lerp_pose(a: Pose2, b: Pose2, f: f64) -> Pose2 {
    let l = |x: f32, y: f32| (x as f64 + (y as f64 - x as f64) * f) as f32;
    Pose2 {
        x: l(a.x, b.x),
        y: l(a.y, b.y),
        heading: wrap((a.heading as f64 + wrap(b.heading - a.heading) as f64 * f) as f32),
    }
}

impl PoseTrack {
    pub(super) fn at(&self, t: u64) -> Option<Pose2> {
        let (&ta, &a) = self.0.range(..=t).next_back()?;
        if ta == t {
            return Some(a);
        }
        let (&tb, &b) = self.0.range(t..).next()?;
        Some(lerp_pose(a, b, (t - ta) as f64 / (tb - ta) as f64))
    }
    pub(super) fn first(&self) -> Option<u64> {
        self.0.keys().next().copied()
    }
    /// The gap between the poses around `t` (the one at or before it and the next), or the
    /// last gap when `t` is at or past the last pose.
    pub(super) fn spacing_at(&self, t: u64) -> Option<u64> {
        use std::ops::Bound::{Excluded, Unbounded};
        let (&ta, _) = self.0.range(..=t).next_back()?;
        match self.0.range((Excluded(ta), Unbounded)).next() {
            Some((&tb, _)) => Some(tb - ta),
            None => self.0.range(..ta).next_back().map(|(&tp, _)| ta - tp),
        }
    }
    pub(super) fn last(&self) -> Option<u64> {
        self.0.keys().next_back().copied()
    }
}
