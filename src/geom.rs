//! Planar geometry shared by the synthetic world, the PDM scorer and the MCAP reader:
//! angles, ego-frame transforms, pose interpolation along a track, oriented boxes, and
//! polylines (route projection, segment crossing, point in polygon).
use glam::Vec2;
use std::f32::consts::{PI, TAU};

/// A planar pose (x, y, heading).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Pose2 {
    pub x: f32,
    pub y: f32,
    pub heading: f32,
}

/// An angle wrapped to (-pi, pi].
pub fn wrap(a: f32) -> f32 {
    let r = (a + PI).rem_euclid(TAU) - PI;
    if r <= -PI {
        r + TAU
    } else {
        r
    }
}

/// Point `p` (world) in the frame of `ego`.
pub fn to_ego_pt(ego: Pose2, p: Vec2) -> Vec2 {
    let (s, c) = ego.heading.sin_cos();
    let d = p - Vec2::new(ego.x, ego.y);
    Vec2::new(c * d.x + s * d.y, -s * d.x + c * d.y)
}

/// Pose `p` (world) in the frame of `ego`.
pub fn to_ego(ego: Pose2, p: Pose2) -> Pose2 {
    let v = to_ego_pt(ego, Vec2::new(p.x, p.y));
    Pose2 {
        x: v.x,
        y: v.y,
        heading: wrap(p.heading - ego.heading),
    }
}

/// Vector `v` (world) rotated into the frame of a pose with heading `heading`.
pub fn rotate_to_ego(heading: f32, v: Vec2) -> Vec2 {
    let (s, c) = heading.sin_cos();
    Vec2::new(c * v.x + s * v.y, -s * v.x + c * v.y)
}

/// Linear interpolation of poses (heading along the shorter arc).
pub fn lerp_pose(a: Pose2, b: Pose2, u: f32) -> Pose2 {
    let dh = wrap(b.heading - a.heading);
    Pose2 {
        x: a.x + (b.x - a.x) * u,
        y: a.y + (b.y - a.y) * u,
        heading: a.heading + dh * u,
    }
}

/// Pose of a track `poses[i]` (at time `i * dt`) at time `t`, extrapolated at constant
/// velocity past the end.
pub fn pose_at(poses: &[Pose2], dt: f32, t: f32) -> Pose2 {
    if poses.len() == 1 {
        return poses[0];
    }
    let f = (t / dt).max(0.0);
    let i = (f.floor() as usize).min(poses.len() - 2);
    lerp_pose(poses[i], poses[i + 1], f - i as f32)
}

/// An oriented box.
#[derive(Clone, Copy, Debug)]
pub struct Obb {
    pub center: Vec2,
    pub heading: f32,
    pub half: Vec2,
}

impl Obb {
    pub fn new(p: Pose2, length: f32, width: f32) -> Obb {
        Obb {
            center: Vec2::new(p.x, p.y),
            heading: p.heading,
            half: Vec2::new(length / 2.0, width / 2.0),
        }
    }
    /// Unit vectors along the length and the width.
    pub fn axes(&self) -> [Vec2; 2] {
        let (s, c) = self.heading.sin_cos();
        [Vec2::new(c, s), Vec2::new(-s, c)]
    }
    pub fn corners(&self) -> [Vec2; 4] {
        let [u, v] = self.axes();
        let (a, b) = (u * self.half.x, v * self.half.y);
        let c = self.center;
        [c + a + b, c - a + b, c - a - b, c + a - b]
    }
    /// Separating-axis test.
    pub fn overlaps(&self, o: &Obb) -> bool {
        let d = o.center - self.center;
        for axis in self.axes().into_iter().chain(o.axes()) {
            let r = |b: &Obb| {
                let [u, v] = b.axes();
                b.half.x * u.dot(axis).abs() + b.half.y * v.dot(axis).abs()
            };
            if d.dot(axis).abs() > r(self) + r(o) {
                return false;
            }
        }
        true
    }
}

/// Even-odd point-in-polygon test.
pub fn inside_polygon(poly: &[Vec2], p: Vec2) -> bool {
    let mut odd = false;
    let n = poly.len();
    for i in 0..n {
        let (a, b) = (poly[i], poly[(i + n - 1) % n]);
        if (a.y > p.y) != (b.y > p.y) && p.x < a.x + (p.y - a.y) * (b.x - a.x) / (b.y - a.y) {
            odd = !odd;
        }
    }
    odd
}

/// Arc length of the projection of `p` onto the polyline and its signed lateral offset
/// (positive left of the driving direction).
pub fn project_on_route(route: &[Vec2], p: Vec2) -> (f32, f32) {
    if route.len() < 2 {
        return (p.x, p.y);
    }
    let (mut best_d2, mut best) = (f32::MAX, (0.0, 0.0));
    let mut acc = 0.0;
    for w in route.windows(2) {
        let (a, b) = (w[0], w[1]);
        let ab = b - a;
        let len = ab.length().max(1e-6);
        let t = ((p - a).dot(ab) / (len * len)).clamp(0.0, 1.0);
        let q = a + ab * t;
        let d2 = (p - q).length_squared();
        if d2 < best_d2 {
            best_d2 = d2;
            let lat = (ab.x * (p - a).y - ab.y * (p - a).x) / len;
            best = (acc + t * len, lat);
        }
        acc += len;
    }
    best
}

/// Do segments p0-p1 and q0-q1 intersect (parallel ones never do)?
pub fn segments_cross(p0: Vec2, p1: Vec2, q0: Vec2, q1: Vec2) -> bool {
    let cross = |a: Vec2, b: Vec2| a.x * b.y - a.y * b.x;
    let (r, s) = (p1 - p0, q1 - q0);
    let den = cross(r, s);
    if den.abs() < 1e-9 {
        return false;
    }
    let t = cross(q0 - p0, s) / den;
    let u = cross(q0 - p0, r) / den;
    (0.0..=1.0).contains(&t) && (0.0..=1.0).contains(&u)
}
