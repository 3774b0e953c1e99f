//! Omega: the m = floor(rho_rec * Np) patches per view whose latents are reconstructed (and
//! which the online encoder sees as mask tokens): the top-m of a score A. Random: A = noise.
//! Semantic prior: A = sum_k alpha_k G_k + tau * noise, G the per-patch mask fractions
//! normalised over the K categories (all-zero columns stay zero). Noise ~ N(0, 1), seeded.
//! Chosen on the host: a sort of a few hundred scores per view costs microseconds.
use super::Model;
use crate::data::loader::HostBatch;
use crate::rng::Rng;

/// Omega of one batch.
#[derive(Clone, Debug, PartialEq)]
pub struct Omega {
    /// [B*V, m] patch indices, ascending within a view.
    pub indices: Vec<u32>,
    /// [B*V, Np]: 1 at Omega.
    pub mask: Vec<u32>,
    pub views: usize,
    pub m: usize,
    pub patches: usize,
}

/// Inputs of the semantic prior: `masks` [B*V, K, Np] coverage fractions, `alpha` [K].
pub struct Prior<'a> {
    pub masks: &'a [f32],
    pub alpha: &'a [f32],
    pub noise: f32,
}

/// Choose Omega for `sequences` = B*V views of `patches` patches; `prior` None is random.
pub fn choose(
    sequences: usize,
    views: usize,
    patches: usize,
    m: usize,
    prior: Option<&Prior>,
    rng: &mut Rng,
) -> Omega {
    let mut indices = Vec::with_capacity(sequences * m);
    let mut mask = vec![0u32; sequences * patches];
    let mut score = vec![0f32; patches];
    let mut order: Vec<u32> = Vec::with_capacity(patches);
    for s in 0..sequences {
        match prior {
            None => score.iter_mut().for_each(|a| *a = rng.normal()),
            Some(p) => {
                let k = p.alpha.len();
                let g = &p.masks[s * k * patches..(s + 1) * k * patches];
                for (i, a) in score.iter_mut().enumerate() {
                    let total: f32 = (0..k).map(|c| g[c * patches + i]).sum();
                    let prior: f32 = if total > 0.0 {
                        (0..k).map(|c| p.alpha[c] * g[c * patches + i]).sum::<f32>() / total
                    } else {
                        0.0
                    };
                    *a = prior + p.noise * rng.normal();
                }
            }
        }
        order.clear();
        order.extend(0..patches as u32);
        // descending score, lower index first on ties (a total order, so deterministic)
        order.sort_by(|&a, &b| {
            score[b as usize]
                .total_cmp(&score[a as usize])
                .then(a.cmp(&b))
        });
        let first = indices.len();
        indices.extend_from_slice(&order[..m]);
        indices[first..].sort_unstable();
        for &i in &indices[first..] {
            mask[s * patches + i as usize] = 1;
        }
    }
    Omega {
        indices,
        mask,
        views,
        m,
        patches,
    }
}

impl Model {
    /// Omega of a host batch for the model's arm (None for the baseline), seeded by `rng`.
    pub fn omega_for(&self, hb: &HostBatch, rng: &mut Rng) -> Option<Omega> {
        let (cfg, arm) = (&self.cfg, self.arm);
        if !arm.reconstructs() {
            return None;
        }
        let prior = arm.semantic().then(|| Prior {
            masks: &hb.masks,
            alpha: &cfg.prior_alpha,
            noise: cfg.prior_noise,
        });
        Some(choose(
            hb.batch * hb.views,
            hb.views,
            cfg.patches(),
            cfg.masked_patches(),
            prior.as_ref(),
            rng,
        ))
    }
}
