//! The composed check of issue #2: a 2-block pre-norm ViT (LayerNorm, packed-qkv attention
//! with LoRA on q and v, LayerScale, GELU MLP) built through the autodiff; the loss gradient
//! w.r.t. every trainable parameter against central finite differences of the GPU forward
//! (f32, eps 1e-2; tolerance atol 1e-3 + rtol 1e-2, see common::check_params); and the same
//! blocks under gradient checkpointing, bit for bit against the plain tape.
mod common;
use common::*;
use ntr::autodiff::{Graph, Param};
use ntr::nn::vit::{Block, VitConfig};
use ntr::nn::Module;
use ntr::rng::Rng as ParamRng;

fn tiny(train_base: bool) -> VitConfig {
    VitConfig {
        dim: 16,
        depth: 2,
        heads: 2,
        mlp_hidden: 24,
        patch: 2,
        in_chans: 3,
        grid: (2, 2),
        registers: 1,
        scene_tokens: 2,
        views: 1,
        lora_rank: 2,
        ln_eps: 1e-6,
        // large enough that both residual branches matter for the gradients
        layerscale_init: 0.5,
        train_base,
    }
}

fn blocks(cfg: &VitConfig) -> Vec<Block> {
    let rng = ParamRng::new(5);
    let blocks: Vec<Block> = (0..cfg.depth)
        .map(|i| Block::new(&format!("blocks.{i}"), cfg, &rng))
        .collect();
    // LoRA B starts at zero, which would make dA vanish: give it values for the check.
    let mut r = Rng::new(6);
    for b in &blocks {
        for l in &b.qkv.lora {
            let n = l.b.value.numel();
            l.b.value.write(&to_f32(&r.vec(n, 0.3))).unwrap();
        }
    }
    blocks
}

/// `t` tokens: on CPU adapters (`Tuning::attn_scores`; head dim 8) a multiple of 4 runs the
/// scores path as it is and 7 runs it with the keys padded to 8; with NTR_ATTN_SCORES=0
/// (`.ci/test` reruns this file so) both run the fused attention kernel.
fn check(train_base: bool, t: usize) {
    let cfg = tiny(train_base);
    let blocks = blocks(&cfg);
    let mut rng = Rng::new(7);
    let (b, d) = (2, cfg.dim);
    let x = upload(&rng.vec(b * t * d, 1.0), &[b, t, d]);
    let target = upload(&rng.vec(b * t * d, 1.0), &[b, t, d]);
    let forward = || {
        let g = Graph::new();
        let mut h = g.input(&x);
        for blk in &blocks {
            h = blk.forward(&g, &h, None).unwrap();
        }
        let l = loss_of(&g, &h, &target);
        (g, l)
    };
    let params: Vec<&Param> = blocks.iter().flat_map(|b| b.params()).collect();
    let trainable = params.iter().filter(|p| p.trainable).count();
    assert_eq!(
        trainable,
        if train_base { params.len() } else { 2 * 4 },
        "trainable count"
    );
    check_params(&params, &forward);
}

#[test]
fn every_parameter_of_a_two_block_vit() {
    check(true, 7);
}

#[test]
fn every_parameter_through_the_scores_attention_path() {
    check(true, 8);
}

#[test]
fn frozen_base_trains_only_lora() {
    check(false, 7);
}

/// Gradient checkpointing (`Graph::checkpoint`) per block, with drop-path on: the loss and
/// every gradient (trainable parameters and the input) equal the op-by-op tape's bit for bit,
/// since the re-run repeats the same kernels and the same counter-based masks.
fn check_checkpointed(train_base: bool) {
    use ntr::autodiff::DropSeed;
    let cfg = tiny(train_base);
    let blocks = blocks(&cfg);
    let mut rng = Rng::new(8);
    let (b, t, d) = (2, 7, cfg.dim);
    let x = Param::new("x", upload(&rng.vec(b * t * d, 1.0), &[b, t, d]), true);
    let target = upload(&rng.vec(b * t * d, 1.0), &[b, t, d]);
    let drop = |i: usize| Some((0.5, DropSeed { seed: 3, step: 1 }.derive(i as u64)));
    let run = |checkpointed: bool| {
        let g = Graph::new();
        let mut h = g.param(&x);
        for (i, blk) in blocks.iter().enumerate() {
            h = if checkpointed {
                let blk2 = blk.clone();
                g.checkpoint(&[&h], &blk.params(), move |g, xs| {
                    blk2.forward(g, &xs[0], drop(i))
                })
                .unwrap()
            } else {
                blk.forward(&g, &h, drop(i)).unwrap()
            };
        }
        let l = loss_of(&g, &h, &target);
        let grads = g.backward(&l).unwrap();
        let mut out = vec![l.value.to_vec()];
        out.push(grads.param(&x).unwrap().to_vec());
        for p in blocks.iter().flat_map(|b| b.params()) {
            assert_eq!(grads.param(p).is_some(), p.trainable, "{}", p.name);
            if let Some(gp) = grads.param(p) {
                out.push(gp.to_vec());
            }
        }
        out
    };
    assert_bitwise(&run(false), &run(true));
}

/// Values of the plain tape and the checkpointed one, equal bit for bit.
fn assert_bitwise(plain: &[Vec<f32>], ckpt: &[Vec<f32>]) {
    assert_eq!(plain.len(), ckpt.len());
    for (i, (a, c)) in plain.iter().zip(ckpt).enumerate() {
        assert_eq!(a.len(), c.len());
        let diff = a
            .iter()
            .zip(c)
            .position(|(x, y)| x.to_bits() != y.to_bits());
        assert!(
            diff.is_none(),
            "value {i} (0: loss, 1: input gradient), element {diff:?}: {:?} vs {:?}",
            diff.map(|j| a[j]),
            diff.map(|j| c[j])
        );
    }
}

/// `Graph::checkpoint_multi`: segments with two streams (h1, h2) -> (block(h1 + h2),
/// h2 + block(h1 + h2)), the loss on both streams but the last h2 (so one output of the last
/// segment gets no gradient), bit for bit against the plain tape.
fn check_checkpointed_two_streams(train_base: bool) {
    use ntr::autodiff::{DropSeed, Var};
    let cfg = tiny(train_base);
    let blocks = blocks(&cfg);
    let mut rng = Rng::new(9);
    let (b, t, d) = (2, 7, cfg.dim);
    let x1 = Param::new("x1", upload(&rng.vec(b * t * d, 1.0), &[b, t, d]), true);
    let x2 = Param::new("x2", upload(&rng.vec(b * t * d, 1.0), &[b, t, d]), true);
    let target = upload(&rng.vec(b * t * d, 1.0), &[b, t, d]);
    let drop = |i: usize| Some((0.5, DropSeed { seed: 4, step: 2 }.derive(i as u64)));
    let run = |checkpointed: bool| {
        let g = Graph::new();
        let (mut h1, mut h2) = (g.param(&x1), g.param(&x2));
        let mut losses = Vec::new();
        for (i, blk) in blocks.iter().enumerate() {
            let blk2 = blk.clone();
            let layer = move |g: &Graph, xs: &[Var]| -> ntr::Result<Vec<Var>> {
                let a = blk2.forward(g, &g.add(&xs[0], &xs[1])?, drop(i))?;
                let b = g.add(&xs[1], &a)?;
                Ok(vec![a, b])
            };
            let ys = if checkpointed {
                g.checkpoint_multi(&[&h1, &h2], &blk.params(), layer)
                    .unwrap()
            } else {
                layer(&g, &[h1.clone(), h2.clone()]).unwrap()
            };
            (h1, h2) = (ys[0].clone(), ys[1].clone());
            losses.push(loss_of(&g, &h1, &target));
            if i + 1 < blocks.len() {
                losses.push(loss_of(&g, &h2, &target));
            }
        }
        let l = losses
            .iter()
            .skip(1)
            .fold(losses[0].clone(), |acc, x| g.add(&acc, x).unwrap());
        let grads = g.backward(&l).unwrap();
        let mut out = vec![l.value.to_vec()];
        out.push(grads.param(&x1).unwrap().to_vec());
        out.push(grads.param(&x2).unwrap().to_vec());
        for p in blocks.iter().flat_map(|b| b.params()) {
            assert_eq!(grads.param(p).is_some(), p.trainable, "{}", p.name);
            if let Some(gp) = grads.param(p) {
                out.push(gp.to_vec());
            }
        }
        out
    };
    assert_bitwise(&run(false), &run(true));
}

#[test]
fn checkpointed_two_stream_segments_give_the_same_gradients() {
    check_checkpointed_two_streams(true);
    check_checkpointed_two_streams(false);
}

#[test]
fn checkpointed_blocks_give_the_same_gradients() {
    check_checkpointed(true);
    check_checkpointed(false);
}

#[test]
fn checkpoint_names_a_parameter_left_out() {
    let cfg = tiny(false);
    let blocks = blocks(&cfg);
    let x = upload(&[0.5; 2 * 7 * 16], &[2, 7, 16]);
    let g = Graph::new();
    let h = g.input(&x);
    let blk = blocks[0].clone();
    // every parameter but the LayerScale ls2
    let params: Vec<&Param> = blocks[0]
        .params()
        .into_iter()
        .filter(|p| !p.name.ends_with("ls2.gamma"))
        .collect();
    let err = g
        .checkpoint(&[&h], &params, move |g, xs| blk.forward(g, &xs[0], None))
        .expect_err("an unlisted parameter is an error");
    let msg = err.to_string();
    assert!(
        msg.contains("checkpoint") && msg.contains("blocks.0.ls2.gamma"),
        "{msg}"
    );
}

/// `Block::forward_rows` (the encoder's last block computing only the scene tokens' rows):
/// the same numbers as those rows of the full block, bit for bit (row-wise ops and per-row
/// dot products), and every trainable parameter's gradient against finite differences, with
/// the base frozen (the fused path) and trainable, on 7 tokens (padded keys) and 8.
#[test]
fn first_rows_of_a_block() {
    for (train_base, t) in [(false, 7), (true, 8)] {
        let cfg = tiny(train_base);
        let blocks = blocks(&cfg);
        let mut rng = Rng::new(9);
        let (b, d, rows) = (2, cfg.dim, 3);
        let x = upload(&rng.vec(b * t * d, 1.0), &[b, t, d]);
        let target = upload(&rng.vec(b * rows * d, 1.0), &[b, rows, d]);
        let g = Graph::new();
        let h = g.input(&x);
        let full = blocks[0].forward(&g, &h, None).unwrap();
        let full = g.slice_tokens(&full, 0, rows).unwrap().value.to_vec();
        let part = blocks[0]
            .forward_rows(&g, &h, None, None, Some(rows))
            .unwrap();
        assert_eq!(part.shape(), [b, rows, d]);
        assert_bitwise(&[full], &[part.value.to_vec()]);
        let forward = || {
            let g = Graph::new();
            let h = blocks[0].forward(&g, &g.input(&x), None).unwrap();
            let h = blocks[1]
                .forward_rows(&g, &h, None, None, Some(rows))
                .unwrap();
            let l = loss_of(&g, &h, &target);
            (g, l)
        };
        let params: Vec<&Param> = blocks.iter().flat_map(|b| b.params()).collect();
        check_params(&params, &forward);
    }
}
