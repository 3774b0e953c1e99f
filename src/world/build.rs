//! Procedural scenes: `build_world` lays out the roads (`roads`), the traffic lights with a
//! phase program (`lights`), the ego's events (`behaviour`: crosswalks, obstacles, a lead or
//! a cut-in) and the other traffic (`agents`: oncoming vehicles, pedestrians, roadside
//! objects), in turn. Deterministic given the seed.
use super::types::{segments, World};
use super::{agents, behaviour, lights, roads};
use crate::rng::Rng;

/// The world's random stream for `seed` (the crate's SplitMix64 with the world's own salt,
/// so scenes do not change with other users of the generator).
pub fn world_rng(seed: u64) -> Rng {
    Rng::new(seed ^ 0x5DEE_CE66_D1CE_4E5B ^ 0x9E37_79B9_7F4A_7C15)
}

/// Build a random world for `seed`, sampled over `steps` fine steps of `h` seconds.
pub fn build_world(seed: u64, steps: usize, h: f32) -> World {
    let mut rng = world_rng(seed);
    let mut w = World::empty(steps, h);
    let v0_cap = roads::lay_out(&mut rng, &mut w);
    let has_lead = rng.uniform() < 0.45;
    w.ego_v0 = rng.range(2.0, 11.0).min(v0_cap);
    let mut ego_gates = lights::intersection_lights(&mut rng, &mut w);
    for base in segments(&w) {
        behaviour::crosswalk(&mut rng, &mut w, &mut ego_gates, base);
    }
    let in_lane_obstacle = behaviour::blocking_obstacle(&mut rng, &mut w, has_lead);
    for base in segments(&w) {
        behaviour::nudge_obstacle(&mut rng, &mut w, base);
    }
    w.drive = w.route.with_lateral(&w.nudges);
    if has_lead && !in_lane_obstacle {
        behaviour::lead(&mut rng, &mut w, &ego_gates);
    } else if !in_lane_obstacle && w.nudges.is_empty() {
        behaviour::cut_in(&mut rng, &mut w, &ego_gates);
    }
    // The oncoming lane is free while the ego nudges into it or a vehicle overtakes to cut in.
    if w.nudges.is_empty() && w.leads.iter().all(|l| l.from == 0) {
        agents::oncoming(&mut rng, &mut w);
    }
    for base in segments(&w) {
        agents::sidewalk_pedestrians(&mut rng, &mut w, base);
        agents::roadside(&mut rng, &mut w, base);
    }
    w
}
