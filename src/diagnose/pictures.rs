//! The pictures of one sample: the scene tokens' attention over every camera as one grid
//! (a row per camera: the image, then one overlay per scene token), and the top-down view
//! of the proposals coloured by the scorer's selection score.
use super::attention::SceneAttention;
use crate::data::{Sample, Trajectory};
use crate::report::{overlay_rgb, save_png, topdown_scored, TopdownView};
use crate::{Error, Result};
use std::path::Path;

/// Pixels between the grid's tiles.
pub const GAP: u32 = 2;
/// Colour of the gaps.
const GAP_RGB: [u8; 3] = [255, 255, 255];

/// Size (width, height) of the attention grid of `cameras` images of at most w x h with
/// `tokens` scene tokens: 1 + tokens columns, a row per camera.
pub fn grid_size(w: u32, h: u32, cameras: usize, tokens: usize) -> (u32, u32) {
    let (c, r) = (tokens as u32 + 1, cameras as u32);
    (c * w + (c - 1) * GAP, r * h + (r - 1) * GAP)
}

/// Draw the grid of `sample`, whose cameras are sequences `first_seq..` of `att`.
pub fn attention_grid(
    sample: &Sample,
    att: &SceneAttention,
    first_seq: usize,
    grid: (usize, usize),
    out: &Path,
) -> Result<()> {
    let cams = &sample.cameras;
    let tw = cams.iter().map(|c| c.calib.width).max().unwrap_or(0);
    let th = cams.iter().map(|c| c.calib.height).max().unwrap_or(0);
    if cams.is_empty() || tw == 0 || th == 0 || first_seq + cams.len() > att.sequences {
        return Err(Error::Data(format!(
            "attention grid {}: sample {} has {} cameras, attention {} sequences from {first_seq}",
            out.display(),
            sample.scene,
            cams.len(),
            att.sequences
        )));
    }
    let (gw, gh) = grid_size(tw, th, cams.len(), att.scene_tokens);
    let mut buf: Vec<u8> = GAP_RGB.repeat((gw * gh) as usize);
    let mut blit = |tile: &[u8], w: u32, h: u32, col: u32, row: u32| {
        let (x0, y0) = (col * (tw + GAP), row * (th + GAP));
        for y in 0..h {
            let dst = (((y0 + y) * gw + x0) * 3) as usize;
            let src = (y * w * 3) as usize;
            buf[dst..dst + (w * 3) as usize].copy_from_slice(&tile[src..src + (w * 3) as usize]);
        }
    };
    for (c, cam) in cams.iter().enumerate() {
        let (w, h) = (cam.calib.width, cam.calib.height);
        if cam.rgb.len() != (w * h * 3) as usize {
            return Err(Error::Data(format!(
                "attention grid {}: camera {} image is not {w} x {h} RGB",
                out.display(),
                cam.calib.name
            )));
        }
        blit(&cam.rgb, w, h, 0, c as u32);
        for t in 0..att.scene_tokens {
            let weights = att.patch_weights(first_seq + c, t);
            let tile = overlay_rgb(&cam.rgb, w, h, &weights, grid.0, grid.1, out)?;
            blit(&tile, w, h, 1 + t as u32, c as u32);
        }
    }
    save_png(buf, gw, gh, out)
}

/// The top-down view of `sample` (which must have scene geometry): `proposals` coloured by
/// `scores`, the selected one and the expert.
pub fn topdown(
    sample: &Sample,
    proposals: &[Trajectory],
    scores: &[f32],
    selected: &Trajectory,
    out: &Path,
) -> Result<bool> {
    let Some(geom) = &sample.geometry else {
        return Ok(false);
    };
    let view = TopdownView::default();
    topdown_scored(
        geom,
        proposals,
        scores,
        Some(selected),
        &sample.expert,
        &view,
        out,
    )?;
    Ok(true)
}
