//! A dense planar centreline (route, road or agent path): points every `step` metres with
//! heading and curvature, built by integrating a curvature profile so that curvature is
//! continuous (clothoid-like ramps) and yaw acceleration stays bounded along it.
use crate::data::Pose2;
use glam::Vec2;

/// The ego's drive line leaves its lane centre to pass an obstacle that blocks part of the
/// lane: over route arc lengths [s_in, s_in + len_in] it eases `offset` metres left, holds
/// it, and from `s_out` eases back over `len_out`.
#[derive(Clone, Copy, Debug)]
pub struct Nudge {
    pub s_in: f32,
    pub len_in: f32,
    pub s_out: f32,
    pub len_out: f32,
    pub offset: f32,
}

#[derive(Clone, Debug)]
pub struct Path {
    pub step: f32,
    pub pts: Vec<Vec2>,
    pub heading: Vec<f32>,
    pub kappa: Vec<f32>,
}

/// One piece of a curvature profile: `length` metres with curvature going linearly
/// from `k0` to `k1` (1/m, positive turns left).
#[derive(Clone, Copy, Debug)]
pub struct Piece {
    pub length: f32,
    pub k0: f32,
    pub k1: f32,
}

impl Piece {
    pub fn straight(length: f32) -> Self {
        Piece {
            length,
            k0: 0.0,
            k1: 0.0,
        }
    }
    pub fn ramp(length: f32, k0: f32, k1: f32) -> Self {
        Piece { length, k0, k1 }
    }
}

impl Path {
    /// Integrate `pieces` from `start` (f64 accumulation, midpoint heading per step).
    pub fn from_pieces(start: Pose2, pieces: &[Piece], step: f32) -> Path {
        let mut kappa = vec![];
        for p in pieces {
            let n = (p.length / step).round().max(1.0) as usize;
            for i in 0..n {
                let u = (i as f32 + 0.5) / n as f32;
                kappa.push(p.k0 + (p.k1 - p.k0) * u);
            }
        }
        let (mut x, mut y, mut h) = (start.x as f64, start.y as f64, start.heading as f64);
        let mut pts = vec![Vec2::new(start.x, start.y)];
        let mut heading = vec![start.heading];
        let mut ks = vec![kappa.first().copied().unwrap_or(0.0)];
        for &k in &kappa {
            let mid = h + 0.5 * k as f64 * step as f64;
            x += mid.cos() * step as f64;
            y += mid.sin() * step as f64;
            h += k as f64 * step as f64;
            pts.push(Vec2::new(x as f32, y as f32));
            heading.push(h as f32);
            ks.push(k);
        }
        Path {
            step,
            pts,
            heading,
            kappa: ks,
        }
    }

    pub fn straight(start: Pose2, length: f32, step: f32) -> Path {
        Path::from_pieces(start, &[Piece::straight(length)], step)
    }

    pub fn length(&self) -> f32 {
        (self.pts.len() - 1) as f32 * self.step
    }

    fn locate(&self, s: f32) -> (usize, f32) {
        let f = (s / self.step).clamp(0.0, (self.pts.len() - 1) as f32);
        let i = (f.floor() as usize).min(self.pts.len().saturating_sub(2));
        (i, f - i as f32)
    }

    /// Pose at arc length `s`; beyond the ends the path is extended straight.
    pub fn pose_at(&self, s: f32) -> Pose2 {
        let (i, u) = self.locate(s);
        let (a, b) = (self.pts[i], self.pts[(i + 1).min(self.pts.len() - 1)]);
        let mut p = a + (b - a) * u;
        let h =
            self.heading[i] + (self.heading[(i + 1).min(self.pts.len() - 1)] - self.heading[i]) * u;
        let over = if s < 0.0 {
            s
        } else {
            (s - self.length()).max(0.0)
        };
        p += Vec2::new(h.cos(), h.sin()) * over;
        Pose2 {
            x: p.x,
            y: p.y,
            heading: h,
        }
    }

    pub fn kappa_at(&self, s: f32) -> f32 {
        if s < 0.0 || s > self.length() {
            return 0.0;
        }
        let (i, _) = self.locate(s);
        self.kappa[i + 1]
    }

    /// The point `d` metres left of the path at arc length `s`.
    pub fn offset(&self, s: f32, d: f32) -> Vec2 {
        let p = self.pose_at(s);
        Vec2::new(p.x - d * p.heading.sin(), p.y + d * p.heading.cos())
    }

    /// A copy shifted `d` metres to the left (curvature adjusted), same sampling in s.
    pub fn shifted(&self, d: f32) -> Path {
        let pts = (0..self.pts.len())
            .map(|i| self.offset(i as f32 * self.step, d))
            .collect();
        let kappa = self.kappa.iter().map(|&k| k / (1.0 - k * d)).collect();
        Path {
            step: self.step,
            pts,
            heading: self.heading.clone(),
            kappa,
        }
    }

    /// A copy whose points are shifted left by the nudges' lateral offset profiles (quintic
    /// ease-in and ease-out, so heading and curvature stay continuous), with heading and
    /// curvature of the shifted line. The arc-length parameter stays the route's: nudges lie
    /// on straight stretches, where the shifted line is at most 0.7% longer.
    pub fn with_lateral(&self, nudges: &[Nudge]) -> Path {
        let mut out = self.clone();
        for (i, p) in out.pts.iter_mut().enumerate() {
            let s = i as f32 * self.step;
            let (mut d, mut d1, mut d2) = (0.0f32, 0.0f32, 0.0f32);
            for n in nudges {
                let (e, e1, e2) = if s >= n.s_in && s < n.s_in + n.len_in {
                    ease((s - n.s_in) / n.len_in, n.len_in)
                } else if s >= n.s_in + n.len_in && s < n.s_out {
                    (1.0, 0.0, 0.0)
                } else if s >= n.s_out && s < n.s_out + n.len_out {
                    let (e, e1, e2) = ease((s - n.s_out) / n.len_out, n.len_out);
                    (1.0 - e, -e1, -e2)
                } else {
                    (0.0, 0.0, 0.0)
                };
                (d, d1, d2) = (d + n.offset * e, d1 + n.offset * e1, d2 + n.offset * e2);
            }
            if d == 0.0 && d1 == 0.0 {
                continue;
            }
            *p = self.offset(s, d);
            out.heading[i] = self.heading[i] + d1.atan();
            out.kappa[i] = self.kappa[i] + d2 / (1.0 + d1 * d1).powf(1.5);
        }
        out
    }

    /// The same curve driven the other way.
    pub fn reversed(&self) -> Path {
        let pts = self.pts.iter().rev().copied().collect();
        let heading = self
            .heading
            .iter()
            .rev()
            .map(|h| h + std::f32::consts::PI)
            .collect();
        let kappa = self.kappa.iter().rev().map(|k| -k).collect();
        Path {
            step: self.step,
            pts,
            heading,
            kappa,
        }
    }

    /// Closed counter-clockwise polygon of the band from `d_right` (negative, metres to the
    /// right) to `d_left`, for arc lengths in [s0, s1], vertices every `every` metres.
    pub fn band_polygon(
        &self,
        d_right: f32,
        d_left: f32,
        s0: f32,
        s1: f32,
        every: f32,
    ) -> Vec<Vec2> {
        let (s0, s1) = (s0.max(0.0), s1.min(self.length()));
        if s1 <= s0 {
            return vec![];
        }
        let n = ((s1 - s0) / every).ceil().max(1.0) as usize;
        let ss: Vec<f32> = (0..=n)
            .map(|i| s0 + (s1 - s0) * i as f32 / n as f32)
            .collect();
        let mut poly: Vec<Vec2> = ss.iter().map(|&s| self.offset(s, d_right)).collect();
        poly.extend(ss.iter().rev().map(|&s| self.offset(s, d_left)));
        poly
    }
}

/// Quintic smoothstep at `u` in [0, 1] over `len` metres: value and its first and second
/// derivatives in arc length.
fn ease(u: f32, len: f32) -> (f32, f32, f32) {
    let e = u * u * u * (10.0 - 15.0 * u + 6.0 * u * u);
    let e1 = 30.0 * u * u * (1.0 - u) * (1.0 - u) / len;
    let e2 = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u) / (len * len);
    (e, e1, e2)
}
