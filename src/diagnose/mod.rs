//! `ntr diagnose`: what a training checkpoint's scene tokens carry. Over a split, the
//! scene-token similarity and effective rank per camera (`tokens`); for the first few
//! samples, each scene token's attention over the image patches in the last ViT block
//! (`attention`, the paper's Figure 1) and the top-down view of the proposals, coloured by
//! the scorer's selection score, with the selected trajectory and the expert (`pictures`).
pub mod attention;
pub mod pictures;
mod tokens;

pub use attention::{scene_attention, SceneAttention};
pub use tokens::{render, TokenReport};

use crate::autodiff::Graph;
use crate::eval::{from_flat, open, Opened};
use crate::model::planner::selection_scores;
use crate::Result;
use serde::Serialize;
use std::path::{Path, PathBuf};
use tokens::TokenAcc;

/// The pictures of one sample.
#[derive(Clone, Debug, Serialize)]
pub struct SamplePictures {
    /// Index in the split (loader order, unshuffled).
    pub sample: usize,
    pub scene: String,
    pub timestamp_ns: u64,
    pub attention: String,
    /// None when the sample has no scene geometry.
    pub topdown: Option<String>,
    /// The selected proposal and its selection score.
    pub selected: usize,
    pub selected_score: f32,
}

#[derive(Clone, Debug, Serialize)]
pub struct DiagnoseReport {
    pub checkpoint: String,
    pub data: String,
    pub split: String,
    pub scene_tokens: usize,
    pub tokens: TokenReport,
    /// The ViT block (0-based) whose attention the pictures show.
    pub attention_block: usize,
    pub pictures: Vec<SamplePictures>,
}

/// Scene-token similarity and effective rank per camera of the checkpoint at `ck_path` on
/// `split` of `data` (default: the config's data, else the embedded dataset), over the
/// first `max_samples` samples (default all).
pub fn token_diagnostics(
    ck_path: &Path,
    data: Option<&Path>,
    split: &str,
    batch: usize,
    max_samples: Option<usize>,
) -> Result<TokenReport> {
    Ok(diagnose(ck_path, data, split, batch, max_samples, None)?.tokens)
}

/// The token statistics and, with `pictures = Some((k, dir))`, the pictures of the first
/// k samples written into `dir`.
pub fn diagnose(
    ck_path: &Path,
    data: Option<&Path>,
    split: &str,
    batch: usize,
    max_samples: Option<usize>,
    pictures: Option<(usize, &Path)>,
) -> Result<DiagnoseReport> {
    let Opened {
        cfg,
        model,
        root,
        loader,
    } = open(ck_path, data, split, batch)?;
    let origin = format!("{} ({split})", root.display());
    let enc = &model.encoder;
    let (v, ns, d) = (enc.views, enc.scene_tokens, enc.dim);
    let limit = max_samples.unwrap_or(usize::MAX);
    let want = pictures.map_or(0, |(k, _)| k.min(limit));
    let bar = crate::progress::bar(max_samples.map(|m| m as u64), "diagnose samples");
    let mut acc = TokenAcc::new(v, ns, d);
    let mut drawn = Vec::new();
    for hb in loader.epoch(0) {
        let n = acc.samples();
        if n >= limit {
            break;
        }
        let hb = hb?;
        for s in &hb.samples {
            cfg.model.check_fits(s, &origin)?;
        }
        let take = (limit - n).min(hb.samples.len());
        let draw = want.saturating_sub(n).min(take);
        let gb = hb.upload()?;
        let g = Graph::new();
        let scene = if let (true, Some((_, dir))) = (draw > 0, pictures) {
            let (out, enc_out, last_input) = model.plan_traced(&g, &gb.images, &gb.ego)?;
            let att = scene_attention(enc, &last_input.value, 0..draw * v)?;
            let selected = model.select(&out);
            let (logits, im) = out.selection_inputs();
            let props = out.proposals.last().expect("heads").value.to_vec();
            let (np, t, dt) = (cfg.model.proposals, cfg.model.poses, cfg.model.pose_dt);
            for b in 0..draw {
                let s = &hb.samples[b];
                let k = n + b;
                let at = dir.join(format!("attention-{k:02}.png"));
                pictures::attention_grid(s, &att, b * v, cfg.model.grid(), &at)?;
                let im = im.as_ref().map(|im| &im[b * np..(b + 1) * np]);
                let scores = selection_scores(&logits[b * np * 6..][..np * 6], im, &cfg.model);
                let trajs: Vec<_> = props[b * np * t * 3..][..np * t * 3]
                    .chunks_exact(t * 3)
                    .map(|p| from_flat(p, dt))
                    .collect();
                let (sel, ref flat) = selected[b];
                let td = dir.join(format!("topdown-{k:02}.png"));
                let has_td = pictures::topdown(s, &trajs, &scores, &from_flat(flat, dt), &td)?;
                drawn.push(SamplePictures {
                    sample: k,
                    scene: s.scene.clone(),
                    timestamp_ns: s.timestamp_ns,
                    attention: at.display().to_string(),
                    topdown: has_td.then(|| td.display().to_string()),
                    selected: sel,
                    selected_score: scores[sel],
                });
            }
            enc_out.scene
        } else {
            enc.forward(&g, &gb.images, None)?.scene
        };
        let scene = scene.value.to_vec();
        for (b, s) in hb.samples.iter().take(take).enumerate() {
            let what = format!("{origin}: sample {} at {} ns", s.scene, s.timestamp_ns);
            acc.add(&scene[b * v * ns * d..][..v * ns * d], &what)?;
        }
        bar.inc(take as u64);
    }
    bar.finish_and_clear();
    Ok(DiagnoseReport {
        checkpoint: ck_path.display().to_string(),
        data: root.display().to_string(),
        split: split.to_string(),
        scene_tokens: ns,
        tokens: acc.finish(&cfg.model.cameras, &origin)?,
        attention_block: enc.blocks.len().saturating_sub(1),
        pictures: drawn,
    })
}

/// `--out`'s default: `<run>/diagnose` for a checkpoint in `<run>/checkpoints/`, else
/// `./diagnose`.
pub fn default_out(ck_path: &Path) -> PathBuf {
    let dir = ck_path.parent();
    match dir.filter(|d| d.file_name().is_some_and(|n| n == "checkpoints")) {
        Some(d) => d.parent().unwrap_or(Path::new(".")).join("diagnose"),
        None => PathBuf::from("diagnose"),
    }
}
