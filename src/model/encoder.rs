//! The image encoder (online and teacher alike): ImageNet normalisation, patch embedding,
//! mask-token replacement at Omega (masked view only), positional embedding on the patches,
//! [scene, CLS, registers, patches] per camera, the ViT blocks with LoRA on q and v, and the
//! final norm. The B*V camera sequences of a batch go through the blocks as one batch.
//!
//! Sequences are padded with masked keys to a multiple of 4 tokens (the vec4 kernels' width;
//! the scores attention also pads its score rows itself); padding never changes the real
//! tokens' values.
use super::config::ModelConfig;
use crate::autodiff::{Graph, Param, Var};
use crate::kernels::patch_embed::{normalize_im2col, IMAGENET};
use crate::nn::vit::{Block, VitConfig};
use crate::nn::{Init, LayerNorm, Module};
use crate::rng::Rng;
use crate::tensor::Tensor;
use crate::Result;
use std::cell::RefCell;
use std::collections::HashMap;

#[derive(Clone)]
pub struct Encoder {
    pub patch_w: Param,
    pub patch_b: Param,
    pub pos_embed: Param,
    pub cls_token: Param,
    pub reg_token: Param,
    pub blocks: Vec<Block>,
    pub norm: LayerNorm,
    pub scene_embeds: Param,
    pub views: usize,
    pub scene_tokens: usize,
    pub registers: usize,
    pub patches: usize,
    pub dim: usize,
    /// Key masks and zero padding by batch size (created once, reused every step).
    pad_cache: RefCell<HashMap<usize, (Tensor, Tensor)>>,
}

/// Encoder outputs for B*V camera sequences.
pub struct EncoderOut {
    /// Scene tokens [B*V, N_s, D].
    pub scene: Var,
    /// Patch outputs [B*V, Np, D].
    pub patches: Var,
}

pub fn vit_config(cfg: &ModelConfig) -> VitConfig {
    VitConfig {
        dim: cfg.dim,
        depth: cfg.depth,
        heads: cfg.heads,
        mlp_hidden: cfg.mlp_hidden,
        patch: cfg.patch,
        in_chans: 3,
        grid: cfg.grid(),
        registers: cfg.registers,
        scene_tokens: cfg.scene_tokens,
        views: cfg.views(),
        lora_rank: cfg.lora_rank,
        ln_eps: 1e-6,
        layerscale_init: cfg.layerscale_init,
        train_base: cfg.train_base,
    }
}

impl Encoder {
    pub fn new(cfg: &ModelConfig, rng: &Rng) -> Encoder {
        let vc = vit_config(cfg);
        let (d, p, t) = (cfg.dim, cfg.patch, cfg.train_base);
        let np = cfg.patches();
        let patch_fan = 3 * p * p;
        Encoder {
            patch_w: Init::KaimingUniform { fan_in: patch_fan }.param(
                "patch_embed.proj.weight",
                &[d, 3, p, p],
                rng,
                t,
            ),
            patch_b: Init::FanInUniform { fan_in: patch_fan }.param(
                "patch_embed.proj.bias",
                &[d],
                rng,
                t,
            ),
            // timm: trunc_normal(std 0.02) for pos_embed, 1e-6 normal for cls / registers
            pos_embed: Init::Normal(0.02).param("pos_embed", &[1, np, d], rng, t),
            cls_token: Init::Normal(1e-6).param("cls_token", &[1, 1, d], rng, t),
            reg_token: Init::Normal(1e-6).param("reg_token", &[1, cfg.registers, d], rng, t),
            blocks: (0..cfg.depth)
                .map(|i| Block::new(&format!("blocks.{i}"), &vc, rng))
                .collect(),
            norm: LayerNorm::new("norm", d, 1e-6, rng, t),
            scene_embeds: Init::Normal(1e-6).param(
                "scene_embeds",
                &[cfg.views(), cfg.scene_tokens, d],
                rng,
                true,
            ),
            views: cfg.views(),
            scene_tokens: cfg.scene_tokens,
            registers: cfg.registers,
            patches: np,
            dim: d,
            pad_cache: RefCell::default(),
        }
    }

    /// Tokens per camera sequence before padding.
    pub fn tokens(&self) -> usize {
        self.scene_tokens + 1 + self.registers + self.patches
    }

    /// Masked padding tokens after the real ones (to a multiple of 4).
    pub fn padding(&self) -> usize {
        (4 - self.tokens() % 4) % 4
    }

    /// One sequence's key mask, T + pad entries (u32, 1 = attend): the real tokens only.
    pub fn key_mask_row(&self) -> Vec<u32> {
        let t = self.tokens();
        (0..t + self.padding()).map(|i| (i < t) as u32).collect()
    }

    /// Index of the first patch token in a sequence (after scene, CLS and registers).
    pub fn first_patch(&self) -> usize {
        self.scene_tokens + 1 + self.registers
    }

    /// The key mask [sequences, T + pad] and the zero padding [1, pad, D].
    fn pad_for(&self, sequences: usize) -> Result<(Tensor, Tensor)> {
        if let Some(p) = self.pad_cache.borrow().get(&sequences) {
            return Ok(p.clone());
        }
        let (t, pad) = (self.tokens(), self.padding());
        let mask = self.key_mask_row().repeat(sequences);
        let mask = Tensor::kept_u32(&mask, &[sequences, t + pad])?;
        let zeros = Tensor::kept_zeros(&[1, pad.max(1), self.dim])?;
        let entry = (mask, zeros);
        self.pad_cache.borrow_mut().insert(sequences, entry.clone());
        Ok(entry)
    }

    /// images [B, V, 3, H, W] in [0, 1]; `mask` [B*V, Np] (u32, 1 = replaced by the mask
    /// token) for the masked view. Dropout and drop-path: none in the backbone.
    pub fn forward(
        &self,
        g: &Graph,
        images: &Tensor,
        mask: Option<(&Tensor, &Param)>,
    ) -> Result<EncoderOut> {
        Ok(self.forward_traced(g, images, mask)?.0)
    }

    /// `forward`, also returning the last block's input [B*V, T + pad, D] (padding
    /// included), from which `diagnose` computes that block's attention probabilities.
    pub fn forward_traced(
        &self,
        g: &Graph,
        images: &Tensor,
        mask: Option<(&Tensor, &Param)>,
    ) -> Result<(EncoderOut, Var)> {
        let cols = self.patch_cols(images)?;
        self.forward_cols_traced(g, &cols, mask)
    }

    /// The ImageNet-normalised patches of images [B, V, 3, H, W] in [0, 1] as im2col rows
    /// [B*V*Np, 3*P*P]: the patch embedding's input, which the teacher and the online encoder
    /// share (the mask token replaces embedded patches, after this).
    pub fn patch_cols(&self, images: &Tensor) -> Result<Tensor> {
        let [b, v, 3, h, w] = *images.shape() else {
            return crate::error::shape_err(
                "encoder",
                format!("images must be [B, V, 3, H, W], got {:?}", images.shape()),
            );
        };
        if v != self.views {
            return crate::error::shape_err(
                "encoder",
                format!(
                    "images {:?} have {v} cameras, the model {}",
                    images.shape(),
                    self.views
                ),
            );
        }
        let p = self.patch_w.value.shape()[2];
        let cols = normalize_im2col(&images.reshape(&[b * v, 3, h, w])?, p, &IMAGENET)?;
        if cols.rows() != b * v * self.patches {
            return crate::error::shape_err(
                "encoder",
                format!(
                    "images {h}x{w} give {} patches, the model has {}",
                    cols.rows() / (b * v),
                    self.patches
                ),
            );
        }
        Ok(cols)
    }

    /// `forward` from `patch_cols` of the images.
    pub fn forward_cols(
        &self,
        g: &Graph,
        cols: &Tensor,
        mask: Option<(&Tensor, &Param)>,
    ) -> Result<EncoderOut> {
        Ok(self.forward_cols_traced(g, cols, mask)?.0)
    }

    /// The scene tokens [B*V, N_s, D] alone from `patch_cols` (the online encoder in
    /// training, the planner at inference): the last block computes only their rows (every
    /// token still a key), the same numbers as `forward`'s `scene`.
    pub fn forward_scene(
        &self,
        g: &Graph,
        cols: &Tensor,
        mask: Option<(&Tensor, &Param)>,
    ) -> Result<Var> {
        let (mut x, km) = self.tokens_in(g, cols, mask)?;
        let (last, first) = self.blocks.split_last().expect("depth >= 1");
        for blk in first {
            x = blk.forward_masked(g, &x, None, km.as_ref())?;
        }
        let x = last.forward_rows(g, &x, None, km.as_ref(), Some(self.scene_tokens))?;
        self.norm.forward(g, &x)
    }

    /// The patch outputs at `idx` (u32 [B*V, m], patch indices) alone from `patch_cols`:
    /// `gather_tokens(forward(..).patches, idx)`, the same numbers, with the last block
    /// computing only those rows. Forward only (the teacher's reconstruction targets).
    pub fn forward_patch_rows(&self, g: &Graph, cols: &Tensor, idx: &Tensor) -> Result<Var> {
        let (mut x, km) = self.tokens_in(g, cols, None)?;
        let (last, first) = self.blocks.split_last().expect("depth >= 1");
        for blk in first {
            x = blk.forward_masked(g, &x, None, km.as_ref())?;
        }
        let x = last.forward_gathered(g, &x, km.as_ref(), self.first_patch(), idx)?;
        self.norm.forward(g, &x)
    }

    /// The first block's input [B*V, T + pad, D] and the key mask (when padded).
    fn tokens_in(
        &self,
        g: &Graph,
        cols: &Tensor,
        mask: Option<(&Tensor, &Param)>,
    ) -> Result<(Var, Option<Tensor>)> {
        let n = cols.rows() / self.patches.max(1);
        let mut tok =
            g.patch_embed_cols(cols, n, &g.param(&self.patch_w), &g.param(&self.patch_b))?;
        if let Some((m, token)) = mask {
            let t = g.reshape(&g.param(token), &[self.dim])?;
            tok = g.mask_tokens(&tok, m, &t)?;
        }
        let tok = g.add_pos_embed(&tok, &g.param(&self.pos_embed), 0)?;
        let scene = g.param(&self.scene_embeds);
        let cls = g.param(&self.cls_token);
        let reg = g.param(&self.reg_token);
        let (key_mask, zeros) = self.pad_for(n)?;
        let pad = self.padding();
        let zeros = g.input(&zeros);
        let mut parts = vec![&scene, &cls, &reg, &tok];
        if pad > 0 {
            parts.push(&zeros);
        }
        let x = g.concat_tokens(&parts)?;
        Ok((x, (pad > 0).then_some(key_mask)))
    }

    fn forward_cols_traced(
        &self,
        g: &Graph,
        cols: &Tensor,
        mask: Option<(&Tensor, &Param)>,
    ) -> Result<(EncoderOut, Var)> {
        let (mut x, km) = self.tokens_in(g, cols, mask)?;
        let km = km.as_ref();
        let mut last_input = x.clone();
        for blk in &self.blocks {
            last_input = x.clone();
            x = blk.forward_masked(g, &x, None, km)?;
        }
        let x = self.norm.forward(g, &x)?;
        let first = self.first_patch();
        let out = EncoderOut {
            scene: g.slice_tokens(&x, 0, self.scene_tokens)?,
            patches: g.slice_tokens(&x, first, first + self.patches)?,
        };
        Ok((out, last_input))
    }
}

impl Module for Encoder {
    /// timm order for the backbone, then the scene tokens.
    fn params(&self) -> Vec<&Param> {
        let mut p = vec![
            &self.cls_token,
            &self.reg_token,
            &self.pos_embed,
            &self.patch_w,
            &self.patch_b,
        ];
        for b in &self.blocks {
            p.extend(b.params());
        }
        p.extend(self.norm.params());
        p.push(&self.scene_embeds);
        p
    }
}

impl Encoder {
    /// A deep copy (new buffers) with every tensor frozen: the teacher.
    pub fn frozen_copy(&self) -> Result<Encoder> {
        let mut t = self.clone();
        t.pad_cache = RefCell::default();
        let mut err = None;
        t.visit_params_mut(&mut |p| match super::copy_param(p, false) {
            Ok(c) => *p = c,
            Err(e) => err = Some(e),
        });
        err.map_or(Ok(t), Err)
    }

    /// Every parameter, mutably, in `params()` order.
    pub(crate) fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut Param)) {
        use super::pack::{linear, mlp, norm};
        f(&mut self.cls_token);
        f(&mut self.reg_token);
        f(&mut self.pos_embed);
        f(&mut self.patch_w);
        f(&mut self.patch_b);
        for b in &mut self.blocks {
            norm(&mut b.norm1, f);
            linear(&mut b.qkv, f);
            linear(&mut b.proj, f);
            f(&mut b.ls1);
            norm(&mut b.norm2, f);
            mlp(&mut b.mlp, f);
            f(&mut b.ls2);
        }
        norm(&mut self.norm, f);
        f(&mut self.scene_embeds);
    }
}
