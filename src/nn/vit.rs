//! A DINOv2-style pre-norm ViT block and encoder with timm parameter names, LoRA on the q and
//! v parts of the fused qkv projection, LayerScale, and learnable scene tokens per camera.
//!
//! Token order per camera: [scene x N_s, CLS, registers, patches]; the positional embedding is
//! added to the patches only (timm `no_embed_class`), scene tokens get none.
use super::{Activation, Init, LayerNorm, Linear, Mlp, Module};
use crate::autodiff::{DropSeed, Graph, LinearVars, Param, Var};
use crate::rng::Rng;
use crate::tensor::Tensor;
use crate::Result;

#[derive(Clone, Debug)]
pub struct VitConfig {
    pub dim: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp_hidden: usize,
    pub patch: usize,
    pub in_chans: usize,
    /// Patch grid (rows, columns) of one camera image.
    pub grid: (usize, usize),
    pub registers: usize,
    pub scene_tokens: usize,
    pub views: usize,
    /// LoRA rank on q and v (0: none).
    pub lora_rank: usize,
    pub ln_eps: f32,
    pub layerscale_init: f32,
    /// Train the pretrained weights too (false in NTR: only LoRA and scene tokens train).
    pub train_base: bool,
}

impl VitConfig {
    /// Tokens per camera sequence.
    pub fn tokens(&self) -> usize {
        self.scene_tokens + 1 + self.registers + self.grid.0 * self.grid.1
    }
}

/// Pre-norm block: x + ls1 * proj(attn(norm1 x)); then x + ls2 * mlp(norm2 x).
#[derive(Clone)]
pub struct Block {
    pub norm1: LayerNorm,
    pub qkv: Linear,
    pub proj: Linear,
    pub ls1: Param,
    pub norm2: LayerNorm,
    pub mlp: Mlp,
    pub ls2: Param,
    pub heads: usize,
}

impl Block {
    pub fn new(name: &str, cfg: &VitConfig, rng: &Rng) -> Self {
        let (d, t) = (cfg.dim, cfg.train_base);
        let mut qkv = Linear::new(&format!("{name}.attn.qkv"), d, 3 * d, true, rng, t);
        if cfg.lora_rank > 0 {
            qkv.add_lora(&format!("{name}.attn.qkv.q"), cfg.lora_rank, 0, d, rng);
            qkv.add_lora(&format!("{name}.attn.qkv.v"), cfg.lora_rank, 2 * d, d, rng);
        }
        Block {
            norm1: LayerNorm::new(&format!("{name}.norm1"), d, cfg.ln_eps, rng, t),
            qkv,
            proj: Linear::new(&format!("{name}.attn.proj"), d, d, true, rng, t),
            ls1: Init::Constant(cfg.layerscale_init).param(
                &format!("{name}.ls1.gamma"),
                &[d],
                rng,
                t,
            ),
            norm2: LayerNorm::new(&format!("{name}.norm2"), d, cfg.ln_eps, rng, t),
            mlp: Mlp::new(
                &format!("{name}.mlp"),
                ["fc1", "fc2"],
                [d, cfg.mlp_hidden, d],
                Activation::Gelu,
                rng,
                t,
            ),
            ls2: Init::Constant(cfg.layerscale_init).param(
                &format!("{name}.ls2.gamma"),
                &[d],
                rng,
                t,
            ),
            heads: cfg.heads,
        }
    }

    /// x [B, T, D]; drop-path on both residual branches when `drop` is given.
    pub fn forward(&self, g: &Graph, x: &Var, drop: Option<(f32, DropSeed)>) -> Result<Var> {
        self.forward_masked(g, x, drop, None)
    }

    /// `forward` with a key mask [B, T] (u32, 1 = attend): padding tokens are never attended.
    pub fn forward_masked(
        &self,
        g: &Graph,
        x: &Var,
        drop: Option<(f32, DropSeed)>,
        key_mask: Option<&Tensor>,
    ) -> Result<Var> {
        self.forward_rows(g, x, drop, key_mask, None)
    }

    /// `forward_masked` for the tokens `first + idx[b, m]` of sequence b only (idx u32
    /// [B, M]): every token is still a key; [B, M, D], the same numbers as those rows of the
    /// full block. Forward only (the teacher's last block: its patch outputs at Omega).
    pub fn forward_gathered(
        &self,
        g: &Graph,
        x: &Var,
        key_mask: Option<&Tensor>,
        first: usize,
        idx: &Tensor,
    ) -> Result<Var> {
        let pick = |v: &Var| g.gather_tokens_at(v, idx, first);
        let h = self.norm1.forward(g, x)?;
        let qkv = self.qkv.forward(g, &h)?;
        let h = g.self_attention_packed_queries(&qkv, &pick(&qkv)?, self.heads, key_mask)?;
        self.forward_tail(g, &pick(x)?, h, None)
    }

    /// `forward_masked` for the first `rows` tokens of each sequence only (`Some`): every
    /// token is still a key, but only those rows' outputs [B, rows, D] are computed (the
    /// encoder's last block, whose other outputs nothing reads): the same numbers as those
    /// rows of the full block.
    pub fn forward_rows(
        &self,
        g: &Graph,
        x: &Var,
        drop: Option<(f32, DropSeed)>,
        key_mask: Option<&Tensor>,
        rows: Option<usize>,
    ) -> Result<Var> {
        let h = self.norm1.forward(g, x)?;
        let h = self.qkv.forward(g, &h)?;
        let (h, x) = match rows {
            Some(r) => (
                g.self_attention_packed_prefix(&h, r, self.heads, key_mask)?,
                &g.slice_tokens(x, 0, r)?,
            ),
            None => (g.self_attention_packed(&h, self.heads, key_mask)?, x),
        };
        self.forward_tail(g, x, h, drop)
    }

    /// The block after its attention: the projection into the residual stream `x`, then the
    /// MLP branch.
    fn forward_tail(
        &self,
        g: &Graph,
        x: &Var,
        h: Var,
        drop: Option<(f32, DropSeed)>,
    ) -> Result<Var> {
        let plain = |l: &Linear| l.lora.is_empty();
        if drop.is_none() && plain(&self.proj) && plain(&self.mlp.fc1) && plain(&self.mlp.fc2) {
            // no drop-path between the branches and the residual: the fused ops (the
            // LayerScale and the residual add in the projections' epilogues, GELU in fc1's)
            let (pw, pb) = (
                g.param(&self.proj.weight),
                self.proj.bias.as_ref().map(|b| g.param(b)),
            );
            let lin = LinearVars {
                w: &pw,
                b: pb.as_ref(),
            };
            let x = g.linear_scale_residual(&h, lin, &g.param(&self.ls1), x)?;
            let h = self.norm2.forward(g, &x)?;
            let (f1, f2) = (&self.mlp.fc1, &self.mlp.fc2);
            let (w1, b1) = (g.param(&f1.weight), f1.bias.as_ref().map(|b| g.param(b)));
            let (w2, b2) = (g.param(&f2.weight), f2.bias.as_ref().map(|b| g.param(b)));
            return g.mlp_scale_residual(
                &h,
                LinearVars {
                    w: &w1,
                    b: b1.as_ref(),
                },
                LinearVars {
                    w: &w2,
                    b: b2.as_ref(),
                },
                &g.param(&self.ls2),
                &x,
            );
        }
        let h = self.proj.forward(g, &h)?;
        let mut h = g.layer_scale(&h, &g.param(&self.ls1))?;
        if let Some((p, s)) = drop {
            h = g.drop_path(&h, p, s)?;
        }
        let x = g.add(x, &h)?;
        let h = self.norm2.forward(g, &x)?;
        let h = self.mlp.forward(g, &h)?;
        let mut h = g.layer_scale(&h, &g.param(&self.ls2))?;
        if let Some((p, s)) = drop {
            h = g.drop_path(&h, p, s.derive(1))?;
        }
        g.add(&x, &h)
    }
}

impl Module for Block {
    fn params(&self) -> Vec<&Param> {
        let mut p = self.norm1.params();
        p.extend(self.qkv.params());
        p.extend(self.proj.params());
        p.push(&self.ls1);
        p.extend(self.norm2.params());
        p.extend(self.mlp.params());
        p.push(&self.ls2);
        p
    }
}
