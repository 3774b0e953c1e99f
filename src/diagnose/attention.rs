//! The scene tokens' attention in the encoder's last ViT block (the paper's Figure 1).
//!
//! The block's own LayerNorm and qkv Linear (LoRA on q and v included) run on the GPU on the
//! block's input (`Encoder::forward_traced`); the probabilities, which the attention kernels
//! never materialise, follow on the host in f64: per head softmax(q k^T / sqrt(Dh)) over
//! every key the encoder's key mask lets through (padding gets 0), averaged over heads.
use crate::autodiff::Graph;
use crate::error::shape_err;
use crate::model::encoder::Encoder;
use crate::tensor::Tensor;
use crate::Result;

/// Head-averaged attention rows of the scene tokens of some camera sequences.
#[derive(Clone, Debug)]
pub struct SceneAttention {
    pub sequences: usize,
    pub scene_tokens: usize,
    /// Keys per sequence: the real tokens and the padding.
    pub keys: usize,
    /// Key index of the first patch, and the patch count.
    pub first_patch: usize,
    pub patches: usize,
    /// [sequences, scene_tokens, keys]; each row sums to 1, padding keys are 0.
    pub probs: Vec<f64>,
}

impl SceneAttention {
    /// Attention of scene token `token` of sequence `seq` over all keys.
    pub fn row(&self, seq: usize, token: usize) -> &[f64] {
        let at = (seq * self.scene_tokens + token) * self.keys;
        &self.probs[at..at + self.keys]
    }

    /// The same row's patch columns (row-major over the patch grid).
    pub fn patch_weights(&self, seq: usize, token: usize) -> Vec<f32> {
        let r = self.row(seq, token);
        r[self.first_patch..self.first_patch + self.patches]
            .iter()
            .map(|&p| p as f32)
            .collect()
    }
}

/// The scene tokens' attention in `encoder`'s last block, from that block's input
/// `last_input` [S, T + pad, D] (sequences `seqs` of it: the cameras of the samples to draw).
pub fn scene_attention(
    encoder: &Encoder,
    last_input: &Tensor,
    seqs: std::ops::Range<usize>,
) -> Result<SceneAttention> {
    let Some(block) = encoder.blocks.last() else {
        return shape_err("scene attention", "the encoder has no ViT block");
    };
    let mask = encoder.key_mask_row();
    let (keys, d) = (mask.len(), encoder.dim);
    match *last_input.shape() {
        [s, t, dd] if t == keys && dd == d && seqs.end <= s && !seqs.is_empty() => {}
        ref shape => {
            return shape_err(
                "scene attention",
                format!(
                "last block input {shape:?}: need [S >= {}, {keys}, {d}] for sequences {seqs:?}",
                seqs.end
            ),
            )
        }
    }
    // the block's own norm1 and qkv (with LoRA), on a graph of their own
    let g = Graph::new();
    let x = g.input(last_input);
    let qkv = block.qkv.forward(&g, &block.norm1.forward(&g, &x)?)?;
    let qkv = qkv.value.to_vec();
    let (heads, ns) = (block.heads, encoder.scene_tokens);
    let dh = d / heads;
    let scale = 1.0 / (dh as f64).sqrt();
    let at = |s: usize, j: usize, col: usize| qkv[(s * keys + j) * 3 * d + col] as f64;
    let mut probs = vec![0.0f64; seqs.len() * ns * keys];
    let mut logits = vec![0.0f64; keys];
    for (si, s) in seqs.clone().enumerate() {
        for i in 0..ns {
            let row = &mut probs[(si * ns + i) * keys..][..keys];
            for h in 0..heads {
                let mut max = f64::NEG_INFINITY;
                for (j, l) in logits.iter_mut().enumerate() {
                    *l = if mask[j] == 1 {
                        let dot: f64 = (0..dh)
                            .map(|e| at(s, i, h * dh + e) * at(s, j, d + h * dh + e))
                            .sum();
                        dot * scale
                    } else {
                        f64::NEG_INFINITY
                    };
                    max = max.max(*l);
                }
                let sum: f64 = logits.iter().map(|l| (l - max).exp()).sum();
                for (p, l) in row.iter_mut().zip(&logits) {
                    *p += (l - max).exp() / sum / heads as f64;
                }
            }
        }
    }
    Ok(SceneAttention {
        sequences: seqs.len(),
        scene_tokens: ns,
        keys,
        first_patch: encoder.first_patch(),
        patches: encoder.patches,
        probs,
    })
}
