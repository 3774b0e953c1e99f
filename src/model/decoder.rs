//! The decoder block of the planner, the scorer and the reconstruction branch:
//! `x += SA(self_attn_norm x)`; `x += CA(cross_attn_norm_q x, cross_attn_norm_kv mem)`;
//! `x += mlp.fc2(gelu(mlp.fc1(mlp_norm x)))`, with PyTorch `nn.MultiheadAttention` layout
//! (`in_proj_weight` (3E, E) = [Wq; Wk; Wv], `in_proj_bias`, `out_proj`). In training,
//! dropout on the attention outputs and the MLP output and drop-path on each residual branch.
use crate::autodiff::{DropSeed, Graph, Param, Var};
use crate::nn::{Activation, Init, LayerNorm, Linear, Mlp, Module};
use crate::rng::Rng;
use crate::Result;

/// nn.MultiheadAttention's parameters.
#[derive(Clone)]
pub struct Mha {
    pub in_proj_weight: Param,
    pub in_proj_bias: Param,
    pub out_proj: Linear,
    pub heads: usize,
}

impl Mha {
    pub fn new(name: &str, e: usize, heads: usize, rng: &Rng) -> Mha {
        let mut out_proj = Linear::new(&format!("{name}.out_proj"), e, e, true, rng, true);
        // PyTorch zeroes the MHA biases
        out_proj.bias = Some(Init::Zeros.param(&format!("{name}.out_proj.bias"), &[e], rng, true));
        Mha {
            in_proj_weight: Init::XavierUniform {
                fan_in: e,
                fan_out: 3 * e,
            }
            .param(&format!("{name}.in_proj_weight"), &[3 * e, e], rng, true),
            in_proj_bias: Init::Zeros.param(&format!("{name}.in_proj_bias"), &[3 * e], rng, true),
            out_proj,
            heads,
        }
    }

    fn width(&self) -> usize {
        self.in_proj_bias.value.numel() / 3
    }

    /// Rows `part * E .. (part + 1) * E` of the packed projection: (weight (E, E), bias (E)).
    fn part(&self, g: &Graph, part: usize) -> Result<(Var, Var)> {
        let e = self.width();
        let w = g.reshape(&g.param(&self.in_proj_weight), &[1, 3 * e, e])?;
        let w = g.slice_tokens(&w, part * e, (part + 1) * e)?;
        let b = g.reshape(&g.param(&self.in_proj_bias), &[1, 3, e])?;
        let b = g.slice_tokens(&b, part, part + 1)?;
        Ok((g.reshape(&w, &[e, e])?, g.reshape(&b, &[e])?))
    }

    /// Self-attention over x [B, T, E] (one packed projection).
    pub fn self_attention(&self, g: &Graph, x: &Var) -> Result<Var> {
        let qkv = g.linear(
            x,
            &g.param(&self.in_proj_weight),
            Some(&g.param(&self.in_proj_bias)),
        )?;
        let o = g.self_attention_packed(&qkv, self.heads, None)?;
        self.out_proj.forward(g, &o)
    }

    /// Queries from q [B, Tq, E], keys and values from kv [B, Tk, E].
    pub fn cross_attention(&self, g: &Graph, q: &Var, kv: &Var) -> Result<Var> {
        let mut proj = Vec::with_capacity(3);
        for (part, x) in [(0, q), (1, kv), (2, kv)] {
            let (w, b) = self.part(g, part)?;
            proj.push(g.linear(x, &w, Some(&b))?);
        }
        let o = g.attention(&proj[0], &proj[1], &proj[2], self.heads, None)?;
        self.out_proj.forward(g, &o)
    }
}

impl Module for Mha {
    fn params(&self) -> Vec<&Param> {
        let mut p = vec![&self.in_proj_weight, &self.in_proj_bias];
        p.extend(self.out_proj.params());
        p
    }
}

/// Dropout probabilities of a block in training.
#[derive(Clone, Copy, Debug)]
pub struct Regularisation {
    pub dropout: f32,
    pub drop_path: f32,
    pub seed: DropSeed,
}

#[derive(Clone)]
pub struct DecoderBlock {
    pub self_attn_norm: LayerNorm,
    pub self_attn: Mha,
    pub cross_attn_norm_q: LayerNorm,
    pub cross_attn_norm_kv: LayerNorm,
    pub cross_attn: Mha,
    pub mlp_norm: LayerNorm,
    pub mlp: Mlp,
}

impl DecoderBlock {
    pub fn new(name: &str, e: usize, heads: usize, hidden: usize, eps: f32, rng: &Rng) -> Self {
        let ln = |n: &str| LayerNorm::new(&format!("{name}.{n}"), e, eps, rng, true);
        DecoderBlock {
            self_attn_norm: ln("self_attn_norm"),
            self_attn: Mha::new(&format!("{name}.self_attn"), e, heads, rng),
            cross_attn_norm_q: ln("cross_attn_norm_q"),
            cross_attn_norm_kv: ln("cross_attn_norm_kv"),
            cross_attn: Mha::new(&format!("{name}.cross_attn"), e, heads, rng),
            mlp_norm: ln("mlp_norm"),
            mlp: Mlp::new(
                &format!("{name}.mlp"),
                ["fc1", "fc2"],
                [e, hidden, e],
                Activation::Gelu,
                rng,
                true,
            ),
        }
    }

    /// x [B, T, E] attends to itself and to mem [B, M, E]; `reg` in training only.
    pub fn forward(
        &self,
        g: &Graph,
        x: &Var,
        mem: &Var,
        reg: Option<Regularisation>,
    ) -> Result<Var> {
        // x + one residual branch: dropout then drop-path, each from its own derived seed
        let residual = |x: &Var, h: Var, k: u64| -> Result<Var> {
            let Some(r) = reg else { return g.add(x, &h) };
            let (dropout, drop_path) = (r.seed.derive(2 * k), r.seed.derive(2 * k + 1));
            g.residual_branch(x, &h, (r.dropout, dropout), (r.drop_path, drop_path))
        };
        let h = self.self_attn_norm.forward(g, x)?;
        let h = self.self_attn.self_attention(g, &h)?;
        let x = residual(x, h, 0)?;
        let q = self.cross_attn_norm_q.forward(g, &x)?;
        let kv = self.cross_attn_norm_kv.forward(g, mem)?;
        let h = self.cross_attn.cross_attention(g, &q, &kv)?;
        let x = residual(&x, h, 1)?;
        let h = self.mlp_norm.forward(g, &x)?;
        let h = self.mlp.forward(g, &h)?;
        residual(&x, h, 2)
    }
}

impl Module for DecoderBlock {
    fn params(&self) -> Vec<&Param> {
        let mut p = self.self_attn_norm.params();
        p.extend(self.self_attn.params());
        p.extend(self.cross_attn_norm_q.params());
        p.extend(self.cross_attn_norm_kv.params());
        p.extend(self.cross_attn.params());
        p.extend(self.mlp_norm.params());
        p.extend(self.mlp.params());
        p
    }
}
