//! Pictures of what the model sees and does: a per-patch attention heat map over a camera
//! image (the paper's Figure 1), and a bird's-eye view of the scene in the ego frame with
//! the proposals, the selected trajectory and the expert.
use super::{draw_err, save_png};
use crate::data::{AgentKind, Pose2, SceneGeometry, Trajectory};
use crate::metrics::pdm::Obb;
use crate::{Error, Result};
use glam::Vec2;
use plotters::prelude::*;
use std::path::Path;

/// Largest blend weight of the heat map (at the most-attended patch).
pub const OVERLAY_ALPHA: f32 = 0.6;

/// A blue -> cyan -> yellow -> red ramp for u in [0, 1].
pub fn heat_colour(u: f32) -> [u8; 3] {
    let stops = [
        [0.0, 0.0, 0.5],
        [0.0, 0.6, 1.0],
        [1.0, 1.0, 0.0],
        [1.0, 0.0, 0.0],
    ];
    let f = u.clamp(0.0, 1.0) * (stops.len() - 1) as f32;
    let i = (f.floor() as usize).min(stops.len() - 2);
    let t = f - i as f32;
    let c = |k: usize| stops[i][k] + (stops[i + 1][k] - stops[i][k]) * t;
    [0, 1, 2].map(|k| (c(k) * 255.0).round() as u8)
}

/// Blend per-patch attention (`attn`, hp x wp row-major, any scale) over an RGB8 image
/// (w x h): each pixel takes its patch's weight u = (a - min) / (max - min) and becomes
/// (1 - OVERLAY_ALPHA u) rgb + OVERLAY_ALPHA u heat_colour(u), so unattended patches show
/// the plain image. Writes a PNG of the image's size.
pub fn attention_overlay(
    rgb: &[u8],
    w: u32,
    h: u32,
    attn: &[f32],
    hp: usize,
    wp: usize,
    out: &Path,
) -> Result<()> {
    let img = overlay_rgb(rgb, w, h, attn, hp, wp, out)?;
    save_png(img, w, h, out)
}

/// `attention_overlay`'s blended RGB8 buffer, for composing several into one picture;
/// `out` only names the picture in errors.
pub fn overlay_rgb(
    rgb: &[u8],
    w: u32,
    h: u32,
    attn: &[f32],
    hp: usize,
    wp: usize,
    out: &Path,
) -> Result<Vec<u8>> {
    if rgb.len() != (w * h * 3) as usize || w == 0 || h == 0 {
        return Err(Error::Data(format!(
            "attention overlay {}: image needs {w} x {h} x 3 bytes, got {}",
            out.display(),
            rgb.len()
        )));
    }
    if attn.len() != hp * wp || hp == 0 || wp == 0 {
        return Err(Error::Data(format!(
            "attention overlay {}: attention grid needs {hp} x {wp} values, got {}",
            out.display(),
            attn.len()
        )));
    }
    let (lo, hi) = finite_range(attn, || {
        format!("attention overlay {}: patch", out.display())
    })?;
    let norm = |a: f32| if hi > lo { (a - lo) / (hi - lo) } else { 0.0 };
    let mut img = rgb.to_vec();
    for y in 0..h as usize {
        let py = y * hp / h as usize;
        for x in 0..w as usize {
            let u = norm(attn[py * wp + x * wp / w as usize]);
            let (alpha, heat) = (OVERLAY_ALPHA * u, heat_colour(u));
            let px = &mut img[(y * w as usize + x) * 3..][..3];
            for k in 0..3 {
                px[k] = ((1.0 - alpha) * px[k] as f32 + alpha * heat[k] as f32).round() as u8;
            }
        }
    }
    Ok(img)
}

/// The top-down view's pixel grid: x (forward) points up, y (left) points left.
#[derive(Clone, Copy, Debug)]
pub struct TopdownView {
    pub width: u32,
    pub height: u32,
    pub metres_per_px: f32,
    /// Pixel of the ego origin.
    pub origin: (f32, f32),
}

impl Default for TopdownView {
    /// 480 x 640 px at 0.125 m/px: 30 m to either side, 70 m ahead and 10 m behind.
    fn default() -> Self {
        TopdownView {
            width: 480,
            height: 640,
            metres_per_px: 0.125,
            origin: (240.0, 560.0),
        }
    }
}

impl TopdownView {
    /// Pixel (column, row) of an ego-frame point.
    pub fn to_px(&self, p: Vec2) -> (i32, i32) {
        (
            (self.origin.0 - p.y / self.metres_per_px).round() as i32,
            (self.origin.1 - p.x / self.metres_per_px).round() as i32,
        )
    }
}

pub const BACKGROUND: RGBColor = RGBColor(40, 44, 52);
pub const DRIVABLE: RGBColor = RGBColor(120, 124, 132);
pub const ROUTE: RGBColor = RGBColor(90, 160, 255);
pub const EGO: RGBColor = RGBColor(255, 255, 255);
pub const PROPOSAL: RGBColor = RGBColor(200, 170, 230);
pub const SELECTED: RGBColor = RGBColor(255, 80, 40);
pub const EXPERT: RGBColor = RGBColor(60, 220, 90);

pub fn agent_colour(kind: AgentKind) -> RGBColor {
    match kind {
        AgentKind::Vehicle => RGBColor(250, 200, 60),
        AgentKind::Pedestrian => RGBColor(240, 90, 200),
        AgentKind::Cyclist => RGBColor(80, 230, 230),
        AgentKind::StaticObstacle => RGBColor(170, 110, 70),
    }
}

/// Stroke widths (px) of the three kinds of trajectory.
pub const PROPOSAL_WIDTH: u32 = 1;
pub const SELECTED_WIDTH: u32 = 3;
pub const EXPERT_WIDTH: u32 = 4;

/// Bird's-eye view of `geom` in the ego frame: drivable area, route, agents at the sample
/// time as boxes, the ego box, every proposal thin, then the expert and the selected
/// trajectory bold (each from the origin). Writes a PNG of `view`'s size.
pub fn topdown(
    geom: &SceneGeometry,
    proposals: &[Trajectory],
    selected: Option<&Trajectory>,
    expert: &Trajectory,
    view: &TopdownView,
    out: &Path,
) -> Result<()> {
    topdown_scored(geom, proposals, &[], selected, expert, view, out)
}

/// `topdown` with each proposal coloured by its score (`heat_colour` of the score
/// min-max normalised over the proposals: blue lowest, red highest), drawn lowest first;
/// empty `scores` draws them all in `PROPOSAL`.
pub fn topdown_scored(
    geom: &SceneGeometry,
    proposals: &[Trajectory],
    scores: &[f32],
    selected: Option<&Trajectory>,
    expert: &Trajectory,
    view: &TopdownView,
    out: &Path,
) -> Result<()> {
    if !scores.is_empty() && scores.len() != proposals.len() {
        return Err(Error::Data(format!(
            "top-down view {}: {} scores for {} proposals",
            out.display(),
            scores.len(),
            proposals.len()
        )));
    }
    let (lo, hi) = finite_range(scores, || {
        format!("top-down view {}: score of proposal", out.display())
    })?;
    let colour = |i: usize| match scores.get(i) {
        None => PROPOSAL,
        Some(&s) => {
            let [r, g, b] = heat_colour(if hi > lo { (s - lo) / (hi - lo) } else { 1.0 });
            RGBColor(r, g, b)
        }
    };
    let mut order: Vec<usize> = (0..proposals.len()).collect();
    order.sort_by(|&a, &b| {
        let s = |i: usize| scores.get(i).copied().unwrap_or(0.0);
        s(a).total_cmp(&s(b))
    });
    let (w, h) = (view.width, view.height);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    let what = out.display().to_string();
    let px = |p: Vec2| view.to_px(p);
    let path = |t: &Trajectory| -> Vec<(i32, i32)> {
        std::iter::once(Vec2::ZERO)
            .chain(t.poses.iter().map(|p| Vec2::new(p.x, p.y)))
            .map(px)
            .collect()
    };
    let boxed = |pose: Pose2, len: f32, wid: f32| -> Vec<(i32, i32)> {
        Obb::new(pose, len, wid)
            .corners()
            .into_iter()
            .map(px)
            .collect()
    };
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&BACKGROUND).map_err(draw_err(&what))?;
        for poly in geom.drivable_area.iter().filter(|p| p.len() >= 3) {
            let pts: Vec<_> = poly.iter().map(|&p| px(p)).collect();
            root.draw(&Polygon::new(pts, DRIVABLE.filled()))
                .map_err(draw_err(&what))?;
        }
        if geom.route.len() >= 2 {
            let pts: Vec<_> = geom.route.iter().map(|&p| px(p)).collect();
            root.draw(&PathElement::new(pts, ROUTE.stroke_width(2)))
                .map_err(draw_err(&what))?;
        }
        for a in geom.agents.iter().filter(|a| !a.poses.is_empty()) {
            let corners = boxed(a.poses[0], a.length, a.width);
            root.draw(&Polygon::new(corners, agent_colour(a.kind).filled()))
                .map_err(draw_err(&what))?;
        }
        let [len, wid] = geom.ego_size;
        let ego = boxed(Pose2::default(), len, wid);
        root.draw(&Polygon::new(ego, EGO.filled()))
            .map_err(draw_err(&what))?;
        for &i in &order {
            root.draw(&PathElement::new(
                path(&proposals[i]),
                colour(i).stroke_width(PROPOSAL_WIDTH),
            ))
            .map_err(draw_err(&what))?;
        }
        root.draw(&PathElement::new(
            path(expert),
            EXPERT.stroke_width(EXPERT_WIDTH),
        ))
        .map_err(draw_err(&what))?;
        if let Some(t) = selected {
            root.draw(&PathElement::new(
                path(t),
                SELECTED.stroke_width(SELECTED_WIDTH),
            ))
            .map_err(draw_err(&what))?;
        }
        root.present().map_err(draw_err(&what))?;
    }
    save_png(buf, w, h, out)
}

/// The smallest and largest of `v`, or an error naming the first non-finite entry
/// (`what()` followed by its index).
fn finite_range(v: &[f32], what: impl Fn() -> String) -> Result<(f32, f32)> {
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(Error::NonFinite(format!("{} {i} is {}", what(), v[i])));
    }
    let lo = v.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    Ok((lo, hi))
}
