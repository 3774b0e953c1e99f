//! Validation during training: the eval-mode planner over a split, the selected trajectory
//! against the expert (ADE over all poses, FDE at the last).
use crate::autodiff::Graph;
use crate::data::loader::Loader;
use crate::model::Model;
use crate::Result;

#[derive(Clone, Copy, Debug, Default)]
pub struct Validation {
    pub ade: f64,
    pub fde: f64,
    pub samples: usize,
}

pub fn validate(model: &Model, loader: &Loader) -> Result<Validation> {
    let (mut ade, mut fde, mut n) = (0.0, 0.0, 0usize);
    for hb in loader.epoch(0) {
        let hb = hb?;
        let gb = hb.upload()?;
        let out = model.plan(&Graph::new(), &gb.images, &gb.ego)?;
        let t = model.cfg.poses;
        for (b, (_, traj)) in model.select(&out).iter().enumerate() {
            let gt = &hb.expert[b * t * 3..(b + 1) * t * 3];
            let d: Vec<f64> = (0..t)
                .map(|i| {
                    let (dx, dy) = (traj[i * 3] - gt[i * 3], traj[i * 3 + 1] - gt[i * 3 + 1]);
                    ((dx * dx + dy * dy) as f64).sqrt()
                })
                .collect();
            ade += d.iter().sum::<f64>() / t as f64;
            fde += d[t - 1];
            n += 1;
        }
    }
    let k = n.max(1) as f64;
    Ok(Validation {
        ade: ade / k,
        fde: fde / k,
        samples: n,
    })
}
