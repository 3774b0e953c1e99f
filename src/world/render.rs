//! CPU rasteriser for the synthetic cameras: the ground (road surface, markings, sidewalks,
//! grass) is ray-cast per pixel against a bird's-eye map of the world; boxes (vehicles,
//! pedestrians, cyclists, obstacles, lights, signs) are clipped, projected and z-buffered
//! against it. The semantic bit mask is written by the same pass that writes the colour,
//! so it is pixel-exact with the image.
use super::types::{CenterMarking, Light, Lighting, World, LANE};
use crate::data::{AgentKind, CameraCalib, LightState, Pose2};
use glam::{Affine3A, Mat3A, Vec2, Vec3, Vec3A};

/// Mask bits, `CATEGORIES` order.
pub const BIT_VEHICLE: u8 = 1 << 0;
pub const BIT_PEDESTRIAN: u8 = 1 << 1;
pub const BIT_CYCLIST: u8 = 1 << 2;
pub const BIT_DRIVABLE: u8 = 1 << 3;
pub const BIT_LANE_MARKING: u8 = 1 << 4;
pub const BIT_TRAFFIC_LIGHT: u8 = 1 << 5;
pub const BIT_TRAFFIC_SIGN: u8 = 1 << 6;
pub const BIT_STATIC: u8 = 1 << 7;

const ROAD: u8 = 1;
const WHITE: u8 = 2;
const YELLOW: u8 = 4;
const SIDEWALK: u8 = 8;

/// Ground classes on a 0.1 m grid around the part of the world the ego can see.
pub struct GroundMap {
    origin: Vec2,
    res: f32,
    w: usize,
    h: usize,
    cells: Vec<u8>,
}

impl GroundMap {
    pub fn at(&self, p: Vec2) -> u8 {
        let f = (p - self.origin) / self.res;
        if f.x < 0.0 || f.y < 0.0 || f.x >= self.w as f32 || f.y >= self.h as f32 {
            return 0;
        }
        self.cells[f.y as usize * self.w + f.x as usize]
    }

    /// Rasterise `w` within `radius` of the ego's path.
    pub fn build(w: &World, ego_path: &[Pose2], radius: f32) -> GroundMap {
        let res = 0.1;
        let (mut lo, mut hi) = (Vec2::splat(f32::MAX), Vec2::splat(f32::MIN));
        for p in ego_path {
            lo = lo.min(Vec2::new(p.x, p.y));
            hi = hi.max(Vec2::new(p.x, p.y));
        }
        let (lo, hi) = (lo - radius, hi + radius);
        let gw = ((hi.x - lo.x) / res).ceil() as usize;
        let gh = ((hi.y - lo.y) / res).ceil() as usize;
        let mut m = GroundMap {
            origin: lo,
            res,
            w: gw,
            h: gh,
            cells: vec![0; gw * gh],
        };
        let in_junction = |p: Vec2| {
            w.junctions
                .iter()
                .any(|j| (p.x - j.center.x).abs() <= j.half && (p.y - j.center.y).abs() <= j.half)
        };
        // Pass 1: pavement and sidewalks (sidewalk never over pavement); pass 2: markings.
        for pass in 0..3 {
            for road in &w.roads {
                let c = &road.center;
                for i in 0..c.pts.len() - 1 {
                    let (a, b) = (c.pts[i], c.pts[i + 1]);
                    let dir = (b - a) / c.step;
                    let reach = LANE + 3.2;
                    m.fill_quad(a, dir, c.step, reach, |u, d, p, cell| {
                        let s = i as f32 * c.step + u;
                        let ad = d.abs();
                        match pass {
                            0 if ad <= LANE => *cell = (*cell & !SIDEWALK) | ROAD,
                            1 if ad > LANE + 0.4 && ad <= LANE + 3.2 && *cell & ROAD == 0 => {
                                *cell |= SIDEWALK
                            }
                            2 if ad <= LANE && !in_junction(p) => {
                                let edge = ad > LANE - 0.35 && ad < LANE - 0.2;
                                let center = match road.marking {
                                    CenterMarking::DashedWhite => {
                                        ad < 0.07 && (s / 6.0).fract() < 0.5
                                    }
                                    CenterMarking::DoubleYellow => (ad - 0.15).abs() < 0.06,
                                };
                                if edge || (center && road.marking == CenterMarking::DashedWhite) {
                                    *cell |= WHITE;
                                } else if center {
                                    *cell |= YELLOW;
                                }
                            }
                            _ => {}
                        }
                    });
                }
            }
            if pass == 0 {
                for j in &w.junctions {
                    m.fill_rect(j.center - j.half, j.center + j.half, |cell| *cell = ROAD);
                }
            }
        }
        for line in &w.stop_lines {
            let (a, b) = (line[0], line[1]);
            let len = (b - a).length();
            m.fill_quad(a, (b - a) / len, len, 0.25, |_, _, _, cell| {
                if *cell & ROAD != 0 {
                    *cell |= WHITE
                }
            });
        }
        for cw in &w.crosswalks {
            let c = &w.roads[cw.road].center;
            let a = c.pose_at(cw.s - cw.width / 2.0);
            let dir = Vec2::new(a.heading.cos(), a.heading.sin());
            m.fill_quad(Vec2::new(a.x, a.y), dir, cw.width, LANE, |_, d, _, cell| {
                if *cell & ROAD != 0 && (d / 1.0 + 10.0).fract() < 0.5 {
                    *cell |= WHITE
                }
            });
        }
        m
    }

    /// Visit cells whose centre lies within the quad from `a` along unit `dir` for `len`
    /// metres and `half` metres either side; `f(u, d, p, cell)` gets the along/left coordinates.
    fn fill_quad(
        &mut self,
        a: Vec2,
        dir: Vec2,
        len: f32,
        half: f32,
        mut f: impl FnMut(f32, f32, Vec2, &mut u8),
    ) {
        let left = Vec2::new(-dir.y, dir.x);
        let corners = [
            a - left * half,
            a + left * half,
            a + dir * len - left * half,
            a + dir * len + left * half,
        ];
        let (mut lo, mut hi) = (corners[0], corners[0]);
        for c in corners {
            lo = lo.min(c);
            hi = hi.max(c);
        }
        let x0 = (((lo.x - self.origin.x) / self.res).floor().max(0.0)) as usize;
        let y0 = (((lo.y - self.origin.y) / self.res).floor().max(0.0)) as usize;
        let x1 = (((hi.x - self.origin.x) / self.res).ceil() as isize).clamp(0, self.w as isize)
            as usize;
        let y1 = (((hi.y - self.origin.y) / self.res).ceil() as isize).clamp(0, self.h as isize)
            as usize;
        let pad = 0.06;
        for y in y0..y1 {
            for x in x0..x1 {
                let p = self.origin + (Vec2::new(x as f32, y as f32) + 0.5) * self.res;
                let r = p - a;
                let (u, d) = (r.dot(dir), r.dot(left));
                if u >= -pad && u <= len + pad && d.abs() <= half {
                    f(u, d, p, &mut self.cells[y * self.w + x]);
                }
            }
        }
    }

    fn fill_rect(&mut self, lo: Vec2, hi: Vec2, mut f: impl FnMut(&mut u8)) {
        let dir = Vec2::X;
        let half = (hi.y - lo.y) / 2.0;
        self.fill_quad(
            Vec2::new(lo.x, lo.y + half),
            dir,
            hi.x - lo.x,
            half,
            |_, _, _, c| f(c),
        );
    }
}

/// A shaded box: centre of its bottom face, half extents (along, across, height), yaw.
#[derive(Clone, Copy, Debug)]
pub struct Part {
    pub base: Vec3,
    pub half: Vec3,
    pub yaw: f32,
    pub color: Vec3,
    pub bits: u8,
    pub emissive: bool,
}

// A box: pose, offset along the heading, base height, length, width, height, look.
#[allow(clippy::too_many_arguments)]
fn part(p: Pose2, dx: f32, z0: f32, l: f32, w: f32, h: f32, color: Vec3, bits: u8) -> Part {
    let (s, c) = p.heading.sin_cos();
    Part {
        base: Vec3::new(p.x + c * dx, p.y + s * dx, z0),
        half: Vec3::new(l / 2.0, w / 2.0, h / 2.0),
        yaw: p.heading,
        color,
        bits,
        emissive: false,
    }
}

/// Traffic-light heads are drawn this much larger than life (lamps 0.65 m) so that a lit lamp
/// covers a few pixels at 224x128 (90 degree cameras) from 30-40 m, where it decides
/// whether the expert brakes; a life-size 0.26 m lamp is under one pixel there.
pub const LIGHT_SCALE: f32 = 2.5;

/// Where a light's heads stand: the far-side head at `pos` and a near-side one beside the
/// right end of its stop line (still in view of the front camera while the ego waits there).
pub fn light_heads(light: &Light) -> [Vec3; 2] {
    let [a, b] = light.stop_line;
    let out = (a - b).normalize_or_zero() * 1.5;
    [light.pos, Vec3::new(a.x + out.x, a.y + out.y, light.pos.z)]
}

fn light_head(out: &mut Vec<Part>, light: &Light, pos: Vec3, k: usize) {
    let pole = Vec3::splat(0.35);
    let sc = LIGHT_SCALE;
    let p = Pose2 {
        x: pos.x,
        y: pos.y,
        heading: light.yaw,
    };
    let z0 = pos.z - 0.5;
    out.push(part(p, 0.0, 0.0, 0.15, 0.15, z0, pole, 0));
    out.push(part(
        p,
        0.0,
        z0,
        0.35 * sc,
        0.4 * sc,
        1.1 * sc,
        Vec3::splat(0.08),
        BIT_TRAFFIC_LIGHT,
    ));
    let state = light.states[k.min(light.states.len() - 1)];
    let lamps = [
        (LightState::Red, Vec3::new(1.0, 0.1, 0.05), 0.85),
        (LightState::Yellow, Vec3::new(1.0, 0.75, 0.05), 0.5),
        (LightState::Green, Vec3::new(0.1, 1.0, 0.3), 0.15),
    ];
    for (s, col, dz) in lamps {
        let on = s == state;
        let mut lamp = part(
            p,
            0.2 * sc,
            z0 + dz * sc,
            0.06 * sc,
            0.26 * sc,
            0.22 * sc,
            if on { col } else { col * 0.18 },
            BIT_TRAFFIC_LIGHT,
        );
        lamp.emissive = on;
        out.push(lamp);
    }
}

/// The boxes that make up the world at fine step `k`.
pub fn parts_at(w: &World, k: usize) -> Vec<Part> {
    let mut out = vec![];
    for a in &w.agents {
        let p = a.poses[k.min(a.poses.len() - 1)];
        let (l, wd, ht, col) = (a.length, a.width, a.height, a.color);
        match a.kind {
            AgentKind::Vehicle => {
                let dark = Vec3::splat(0.08);
                out.push(part(
                    p,
                    0.0,
                    0.0,
                    l * 0.96,
                    wd * 0.9,
                    0.35,
                    dark,
                    BIT_VEHICLE,
                ));
                out.push(part(p, 0.0, 0.3, l, wd, ht * 0.42, col, BIT_VEHICLE));
                let glass = Vec3::new(0.12, 0.16, 0.22);
                out.push(part(
                    p,
                    -0.1 * l,
                    0.3 + ht * 0.42,
                    l * 0.55,
                    wd * 0.88,
                    ht * 0.58 - 0.3,
                    glass,
                    BIT_VEHICLE,
                ));
            }
            AgentKind::Pedestrian => {
                let skin = Vec3::new(0.85, 0.65, 0.5);
                let legs = Vec3::new(0.15, 0.15, 0.25);
                out.push(part(p, 0.0, 0.0, 0.25, 0.4, ht * 0.5, legs, BIT_PEDESTRIAN));
                out.push(part(
                    p,
                    0.0,
                    ht * 0.5,
                    0.3,
                    0.5,
                    ht * 0.36,
                    col,
                    BIT_PEDESTRIAN,
                ));
                out.push(part(
                    p,
                    0.0,
                    ht * 0.86,
                    0.22,
                    0.22,
                    ht * 0.14,
                    skin,
                    BIT_PEDESTRIAN,
                ));
            }
            AgentKind::Cyclist => {
                let bike = Vec3::new(0.1, 0.1, 0.1);
                out.push(part(p, 0.0, 0.0, l, 0.12, 0.95, bike, BIT_CYCLIST));
                out.push(part(p, -0.1, 0.95, 0.4, 0.45, 0.65, col, BIT_CYCLIST));
                out.push(part(
                    p,
                    -0.1,
                    1.6,
                    0.22,
                    0.22,
                    0.22,
                    Vec3::new(0.85, 0.65, 0.5),
                    BIT_CYCLIST,
                ));
            }
            AgentKind::StaticObstacle => {
                if a.length < 0.5 && a.width < 0.5 {
                    // Traffic cone: wide base, narrow top.
                    out.push(part(p, 0.0, 0.0, l, wd, ht * 0.4, col, BIT_STATIC));
                    out.push(part(
                        p,
                        0.0,
                        ht * 0.4,
                        l * 0.55,
                        wd * 0.55,
                        ht * 0.6,
                        Vec3::splat(0.95),
                        BIT_STATIC,
                    ));
                } else if a.height >= 1.0 {
                    // Barrier: striped.
                    out.push(part(p, 0.0, 0.0, l, wd, ht * 0.5, col, BIT_STATIC));
                    let other = if col.x > 0.8 && col.y > 0.8 {
                        Vec3::new(0.85, 0.1, 0.1)
                    } else {
                        Vec3::splat(0.95)
                    };
                    out.push(part(p, 0.0, ht * 0.5, l, wd, ht * 0.5, other, BIT_STATIC));
                } else {
                    out.push(part(p, 0.0, 0.0, l, wd, ht, col, BIT_STATIC));
                }
            }
        }
    }
    let pole = Vec3::splat(0.35);
    for light in &w.lights {
        for pos in light_heads(light) {
            light_head(&mut out, light, pos, k);
        }
    }
    for sign in &w.signs {
        let p = Pose2 {
            x: sign.pos.x,
            y: sign.pos.y,
            heading: sign.yaw,
        };
        out.push(part(p, 0.0, 0.0, 0.08, 0.08, 2.2, pole, 0));
        out.push(part(
            p,
            0.0,
            2.1,
            0.05,
            0.75,
            0.75,
            sign.color,
            BIT_TRAFFIC_SIGN,
        ));
    }
    out
}

fn hash2(x: i64, y: i64) -> f32 {
    let mut z = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    z = (z ^ (z >> 29)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    ((z >> 40) as f32 / (1u64 << 24) as f32) - 0.5
}

fn ground_color(cls: u8, p: Vec2) -> (Vec3, u8) {
    let grain = hash2((p.x * 10.0).floor() as i64, (p.y * 10.0).floor() as i64) * 0.06
        + hash2((p.x * 1.0).floor() as i64, (p.y * 1.0).floor() as i64) * 0.05;
    if cls & ROAD != 0 {
        let bits = BIT_DRIVABLE;
        if cls & WHITE != 0 {
            (Vec3::splat(0.88 + grain), bits | BIT_LANE_MARKING)
        } else if cls & YELLOW != 0 {
            (Vec3::new(0.86, 0.68, 0.12) + grain, bits | BIT_LANE_MARKING)
        } else {
            (Vec3::splat(0.30 + grain), bits)
        }
    } else if cls & SIDEWALK != 0 {
        (Vec3::new(0.62, 0.60, 0.56) + grain, 0)
    } else {
        (Vec3::new(0.26, 0.40, 0.18) + grain, 0)
    }
}

fn to_u8(c: Vec3) -> [u8; 3] {
    let c = c.clamp(Vec3::ZERO, Vec3::ONE) * 255.0 + 0.5;
    [c.x as u8, c.y as u8, c.z as u8]
}

/// The ego-to-world transform of a planar pose.
pub fn ego_to_world(p: Pose2) -> Affine3A {
    Affine3A::from_rotation_translation(
        glam::Quat::from_rotation_z(p.heading),
        Vec3::new(p.x, p.y, 0.0),
    )
}

/// Render one camera at fine step `k` with the ego at `ego`: RGB8 and mask bytes.
pub fn render_camera(
    w: &World,
    map: &GroundMap,
    parts: &[Part],
    ego: Pose2,
    cam: &CameraCalib,
) -> (Vec<u8>, Vec<u8>) {
    let (width, height) = (cam.width as usize, cam.height as usize);
    let cam_to_world = ego_to_world(ego) * cam.cam_to_ego;
    let world_to_cam = cam_to_world.inverse();
    let origin = Vec3::from(cam_to_world.translation);
    let rot: Mat3A = cam_to_world.matrix3;
    let light: &Lighting = &w.lighting;
    let sun = light.sun_dir.normalize();
    let ground_shade = (light.ambient + light.diffuse * sun.z) * light.tint;
    let mut rgb = vec![0u8; width * height * 3];
    let mut mask = vec![0u8; width * height];
    let mut depth = vec![f32::INFINITY; width * height];
    let fog_far = 160.0f32;

    for v in 0..height {
        for u in 0..width {
            let ray_cam = Vec3A::new(
                (u as f32 + 0.5 - cam.cx) / cam.fx,
                (v as f32 + 0.5 - cam.cy) / cam.fy,
                1.0,
            );
            let ray = rot * ray_cam;
            let i = v * width + u;
            let elev = ray.z / ray.length();
            let (col, bits) = if ray.z < -1e-6 {
                let t = -origin.z / ray.z;
                let p = origin + Vec3::from(ray) * t;
                let (c, bits) = ground_color(map.at(Vec2::new(p.x, p.y)), Vec2::new(p.x, p.y));
                let fog = (t * ray_cam.length() / fog_far).clamp(0.0, 1.0).powi(2);
                depth[i] = t;
                (
                    c * ground_shade * (1.0 - fog) + light.sky_horizon * fog,
                    bits,
                )
            } else {
                let a = elev.clamp(0.0, 1.0).sqrt();
                (light.sky_horizon * (1.0 - a) + light.sky_top * a, 0)
            };
            rgb[i * 3..i * 3 + 3].copy_from_slice(&to_u8(col));
            mask[i] = bits;
        }
    }

    const FACES: [([usize; 4], Vec3); 5] = [
        ([1, 3, 7, 5], Vec3::X),
        ([0, 4, 6, 2], Vec3::NEG_X),
        ([2, 6, 7, 3], Vec3::Y),
        ([0, 1, 5, 4], Vec3::NEG_Y),
        ([4, 5, 7, 6], Vec3::Z),
    ];
    for pt in parts {
        let d = Vec2::new(pt.base.x - ego.x, pt.base.y - ego.y).length();
        if d > fog_far {
            continue;
        }
        let (s, c) = pt.yaw.sin_cos();
        let corner = |i: usize| {
            let lx = if i & 1 != 0 { pt.half.x } else { -pt.half.x };
            let ly = if i & 2 != 0 { pt.half.y } else { -pt.half.y };
            let lz = if i & 4 != 0 { 2.0 * pt.half.z } else { 0.0 };
            Vec3::new(
                pt.base.x + c * lx - s * ly,
                pt.base.y + s * lx + c * ly,
                pt.base.z + lz,
            )
        };
        let world: [Vec3; 8] = std::array::from_fn(corner);
        for (idx, n_local) in FACES {
            let n = Vec3::new(
                c * n_local.x - s * n_local.y,
                s * n_local.x + c * n_local.y,
                n_local.z,
            );
            if (world[idx[0]] - origin).dot(n) >= 0.0 {
                continue; // back face
            }
            let shade = if pt.emissive {
                Vec3::ONE
            } else {
                (light.ambient + light.diffuse * n.dot(sun).max(0.0)) * light.tint
            };
            let fog = (d / fog_far).clamp(0.0, 1.0).powi(2);
            let col = to_u8(pt.color * shade * (1.0 - fog) + light.sky_horizon * fog);
            let q: [Vec3; 4] = idx.map(|i| world_to_cam.transform_point3(world[i]));
            for tri in [[q[0], q[1], q[2]], [q[0], q[2], q[3]]] {
                raster_clipped(tri, cam, col, pt.bits, &mut rgb, &mut mask, &mut depth);
            }
        }
    }
    (rgb, mask)
}

const Z_NEAR: f32 = 0.05;

/// Clip a camera-space triangle against z = Z_NEAR and rasterise the pieces.
fn raster_clipped(
    tri: [Vec3; 3],
    cam: &CameraCalib,
    col: [u8; 3],
    bits: u8,
    rgb: &mut [u8],
    mask: &mut [u8],
    depth: &mut [f32],
) {
    let mut poly: Vec<Vec3> = Vec::with_capacity(4);
    for i in 0..3 {
        let (a, b) = (tri[i], tri[(i + 1) % 3]);
        if a.z >= Z_NEAR {
            poly.push(a);
        }
        if (a.z >= Z_NEAR) != (b.z >= Z_NEAR) {
            let t = (Z_NEAR - a.z) / (b.z - a.z);
            poly.push(a + (b - a) * t);
        }
    }
    for i in 1..poly.len().saturating_sub(1) {
        raster(
            [poly[0], poly[i], poly[i + 1]],
            cam,
            col,
            bits,
            rgb,
            mask,
            depth,
        );
    }
}

/// Fill pixels whose centres the triangle covers (top-left-free, centre sampling) where it is
/// nearer than the depth buffer; depth interpolates 1/z in screen space.
fn raster(
    tri: [Vec3; 3],
    cam: &CameraCalib,
    col: [u8; 3],
    bits: u8,
    rgb: &mut [u8],
    mask: &mut [u8],
    depth: &mut [f32],
) {
    let (w, h) = (cam.width as i32, cam.height as i32);
    let scr: [Vec3; 3] = tri.map(|p| {
        Vec3::new(
            cam.fx * p.x / p.z + cam.cx,
            cam.fy * p.y / p.z + cam.cy,
            1.0 / p.z,
        )
    });
    let area = (scr[1].x - scr[0].x) * (scr[2].y - scr[0].y)
        - (scr[2].x - scr[0].x) * (scr[1].y - scr[0].y);
    if area.abs() < 1e-9 {
        return;
    }
    let minx = scr
        .iter()
        .map(|p| p.x)
        .fold(f32::MAX, f32::min)
        .floor()
        .max(0.0) as i32;
    let maxx = (scr.iter().map(|p| p.x).fold(f32::MIN, f32::max).ceil() as i32).min(w);
    let miny = scr
        .iter()
        .map(|p| p.y)
        .fold(f32::MAX, f32::min)
        .floor()
        .max(0.0) as i32;
    let maxy = (scr.iter().map(|p| p.y).fold(f32::MIN, f32::max).ceil() as i32).min(h);
    let edge = |a: Vec3, b: Vec3, x: f32, y: f32| (b.x - a.x) * (y - a.y) - (b.y - a.y) * (x - a.x);
    for y in miny..maxy {
        for x in minx..maxx {
            let (px, py) = (x as f32 + 0.5, y as f32 + 0.5);
            let w0 = edge(scr[1], scr[2], px, py) / area;
            let w1 = edge(scr[2], scr[0], px, py) / area;
            let w2 = 1.0 - w0 - w1;
            if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                continue;
            }
            let z = 1.0 / (w0 * scr[0].z + w1 * scr[1].z + w2 * scr[2].z);
            let i = (y * w + x) as usize;
            if z < depth[i] {
                depth[i] = z;
                rgb[i * 3..i * 3 + 3].copy_from_slice(&col);
                mask[i] = bits;
            }
        }
    }
}
