//! The reconstruction branch (training only): queries rec.query + pos_embed[Omega] attend to
//! the same camera's masked-view scene tokens (never the patch outputs) through `rec_layers`
//! decoder blocks, then rec.norm and rec.out predict the teacher's patch latents.
use super::config::ModelConfig;
use super::decoder::DecoderBlock;
use crate::autodiff::{Graph, Param, Var};
use crate::nn::{Init, LayerNorm, Linear, Module};
use crate::rng::Rng;
use crate::tensor::Tensor;
use crate::Result;

#[derive(Clone)]
pub struct Reconstruction {
    pub query: Param,
    pub layers: Vec<DecoderBlock>,
    pub norm: LayerNorm,
    pub out: Linear,
}

impl Reconstruction {
    pub fn new(cfg: &ModelConfig, rng: &Rng) -> Reconstruction {
        let d = cfg.dim;
        Reconstruction {
            query: Init::Normal(0.02).param("rec.query", &[d], rng, true),
            layers: (0..cfg.rec_layers)
                .map(|i| {
                    DecoderBlock::new(
                        &format!("rec.layers.{i}"),
                        d,
                        cfg.rec_heads,
                        cfg.rec_mlp,
                        1e-6,
                        rng,
                    )
                })
                .collect(),
            norm: LayerNorm::new("rec.norm", d, 1e-6, rng, true),
            out: Linear::new("rec.out", d, d, true, rng, true),
        }
    }

    /// scene [B*V, N_s, D] (masked view), pos_embed [1, Np, D], omega u32 [B*V, m], and
    /// zero indices [B*V, m] (the query broadcast) -> z_hat [B*V, m, D].
    pub fn forward(
        &self,
        g: &Graph,
        scene: &Var,
        pos_embed: &Var,
        omega: &Tensor,
        zeros: &Tensor,
    ) -> Result<Var> {
        let d = self.query.value.numel();
        let query = g.reshape(&g.param(&self.query), &[1, 1, d])?;
        let q = g.add(
            &g.gather_tokens(&query, zeros)?,
            &g.gather_tokens(pos_embed, omega)?,
        )?;
        let mut q = q;
        for blk in &self.layers {
            q = blk.forward(g, &q, scene, None)?;
        }
        let q = self.norm.forward(g, &q)?;
        self.out.forward(g, &q)
    }
}

impl Module for Reconstruction {
    fn params(&self) -> Vec<&Param> {
        let mut p = vec![&self.query];
        for b in &self.layers {
            p.extend(b.params());
        }
        p.extend(self.norm.params());
        p.extend(self.out.params());
        p
    }
}
