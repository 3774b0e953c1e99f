#!/usr/bin/env python3
"""The NTR model of ntr-model.md in PyTorch, in one file (in the spirit of llm.c's train_gpt2.py).

An independent implementation of the function ntr trains, written from the spec
(../shared/reference/ntr-model.md), not from the Rust code. Two modes:

  python3 benches/peer/ntr_small.py check DUMP.safetensors [--dtype float64]
      Recompute a dump written by `ntr grad-dump` (any arm): the teacher latents, every loss
      term, every gradient (autograd; the scorer input held at batch.scorer_input, the score
      targets from batch.score_targets), one AdamW step (torch.optim.AdamW on the dump's
      gradients) and the EMA. Prints max abs / rel error per group; exits 1 above tolerance.

  python3 benches/peer/ntr_small.py bench [--steps N] [--threads 2] [--batch 8] [--dump D] [--device cuda]
      Time the same training step as `cargo bench --bench model` (small preset, NTR arm:
      Omega, teacher, masked forward, losses, backward, AdamW, EMA) on this CPU; prints one
      JSON line with the median ms/step.

Installs torch, safetensors and numpy with pip when they are missing.
"""
import argparse
import json
import math
import os
import re
import statistics
import subprocess
import sys
import time


def ensure_packages():
    """pip-install what is missing: torch from the CPU wheel index when it is reachable
    (CPU code only), else PyPI's default wheel (it pulls the CUDA libraries: ~3 GB here)."""
    missing = []
    for mod in ("numpy", "safetensors", "torch"):
        try:
            __import__(mod)
        except ImportError:
            missing.append(mod)
    if not missing:
        return
    pip = [sys.executable, "-m", "pip", "install", "--quiet"]
    rest = [m for m in missing if m != "torch"]
    if rest:
        subprocess.run(pip + rest, check=True)
    if "torch" in missing:
        cpu = subprocess.run(pip + ["--index-url", "https://download.pytorch.org/whl/cpu", "torch"])
        if cpu.returncode != 0:
            print("ntr_small: the CPU wheel index is unreachable; installing torch from PyPI",
                  file=sys.stderr)
            subprocess.run(pip + ["torch"], check=True)


ensure_packages()
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from safetensors import safe_open  # noqa: E402
from safetensors.numpy import load_file  # noqa: E402

SUBSCORES = ["nc", "dac", "ddc", "ttc", "ep", "c"]
IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]
LOSS_TERMS = ["total", "plan", "traj", "score"] + [f"score_{k}" for k in SUBSCORES] + ["rec"]
# docs/model.md#deviations: the imitation head, in a model with imitation_weight > 0


def imitates(m):
    return m.get("imitation_weight", 0.0) > 0
HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))


# ---------------------------------------------------------------- parameters (names, shapes)

def decoder_shapes(prefix, e, hidden):
    s = {}
    for ln in ("self_attn_norm", "cross_attn_norm_q", "cross_attn_norm_kv", "mlp_norm"):
        s[f"{prefix}.{ln}.weight"] = (e,)
        s[f"{prefix}.{ln}.bias"] = (e,)
    for att in ("self_attn", "cross_attn"):
        s[f"{prefix}.{att}.in_proj_weight"] = (3 * e, e)
        s[f"{prefix}.{att}.in_proj_bias"] = (3 * e,)
        s[f"{prefix}.{att}.out_proj.weight"] = (e, e)
        s[f"{prefix}.{att}.out_proj.bias"] = (e,)
    s.update(linear_shapes(f"{prefix}.mlp.fc1", e, hidden))
    s.update(linear_shapes(f"{prefix}.mlp.fc2", hidden, e))
    return s


def linear_shapes(name, inp, out):
    return {f"{name}.weight": (out, inp), f"{name}.bias": (out,)}


def head_shapes(name, inp, hidden, out):
    return {**linear_shapes(f"{name}.lin0", inp, hidden), **linear_shapes(f"{name}.lin1", hidden, out)}


def param_shapes(m, reconstructs):
    """name -> (shape, trains) for the online model, from the spec's parameter table."""
    d, p, dp, v = m["dim"], m["patch"], m["planner_dim"], len(m["cameras"])
    np_ = (m["image_height"] // p) * (m["image_width"] // p)
    base = {
        "patch_embed.proj.weight": (d, 3, p, p), "patch_embed.proj.bias": (d,),
        "pos_embed": (1, np_, d), "cls_token": (1, 1, d), "reg_token": (1, m["registers"], d),
        "norm.weight": (d,), "norm.bias": (d,),
    }
    lora = {}
    for i in range(m["depth"]):
        b = f"blocks.{i}"
        for ln in ("norm1", "norm2"):
            base[f"{b}.{ln}.weight"] = (d,)
            base[f"{b}.{ln}.bias"] = (d,)
        base.update(linear_shapes(f"{b}.attn.qkv", d, 3 * d))
        base.update(linear_shapes(f"{b}.attn.proj", d, d))
        base.update(linear_shapes(f"{b}.mlp.fc1", d, m["mlp_hidden"]))
        base.update(linear_shapes(f"{b}.mlp.fc2", m["mlp_hidden"], d))
        base[f"{b}.ls1.gamma"] = (d,)
        base[f"{b}.ls2.gamma"] = (d,)
        if m["lora_rank"] > 0:
            for part in ("q", "v"):
                lora[f"{b}.attn.qkv.{part}.lora_a"] = (m["lora_rank"], d)
                lora[f"{b}.attn.qkv.{part}.lora_b"] = (d, m["lora_rank"])
    shapes = {k: (s, m["train_base"]) for k, s in base.items()}
    trained = {**lora, "scene_embeds": (v, m["scene_tokens"], d)}
    if reconstructs:
        trained["mask_token"] = (1, 1, d)
    trained.update(linear_shapes("neck", d, dp))
    trained.update(linear_shapes("ego", 11, dp))
    trained["traj_query.weight"] = (m["proposals"], dp)
    t3, hid = m["poses"] * 3, m["head_hidden"]
    for i in range(m["dec_layers"]):
        trained.update(decoder_shapes(f"traj_dec.layers.{i}", dp, m["planner_mlp"]))
    for i in range(m["dec_layers"] + 1):
        trained.update(head_shapes(f"traj_head.{i}", dp, hid, t3))
    trained.update(head_shapes("score_embed", t3, hid, dp))
    for i in range(m["scorer_layers"]):
        trained.update(decoder_shapes(f"score_dec.layers.{i}", dp, m["planner_mlp"]))
    for k in SUBSCORES:
        trained.update(head_shapes(f"score_head.{k}", dp, hid, 1))
    if imitates(m):
        trained.update(head_shapes("score_head.im", dp, hid, 1))
    if reconstructs:
        trained["rec.query"] = (d,)
        for i in range(m["rec_layers"]):
            trained.update(decoder_shapes(f"rec.layers.{i}", d, m["rec_mlp"]))
        trained["rec.norm.weight"], trained["rec.norm.bias"] = (d,), (d,)
        trained.update(linear_shapes("rec.out", d, d))
    shapes.update({k: (s, True) for k, s in trained.items()})
    return shapes


PLANNER_AND_DECODER = ("neck", "ego", "traj_query", "traj_dec", "traj_head", "score_embed",
                       "score_dec", "score_head", "rec")


def teacher_names(names):
    """The teacher holds the encoder's tensors: all but the planner, decoder and mask token."""
    return {k for k in names if k != "mask_token" and k.split(".")[0] not in PLANNER_AND_DECODER}


def init_params(m, reconstructs, seed):
    """PyTorch/timm default initialisation (the bench needs only the right shapes)."""
    gen = torch.Generator().manual_seed(seed)
    out = {}
    for name, (shape, _) in param_shapes(m, reconstructs).items():
        leaf = name.rsplit(".", 1)[-1]
        if leaf in ("bias", "in_proj_bias", "lora_b") or name == "mask_token":
            t = torch.zeros(shape)
        elif leaf == "weight" and re.search(r"norm(1|2|_q|_kv)?$", name[: -len(".weight")]):
            t = torch.ones(shape)
        elif leaf == "gamma":
            t = torch.full(shape, m["layerscale_init"])
        elif name in ("scene_embeds", "cls_token", "reg_token"):
            t = torch.randn(shape, generator=gen) * 1e-6
        elif name in ("pos_embed", "rec.query"):
            t = torch.randn(shape, generator=gen) * 0.02
        elif name == "traj_query.weight":
            t = torch.randn(shape, generator=gen)
        else:  # kaiming-uniform(a = sqrt 5) = U(+-1/sqrt(fan_in)), xavier for in_proj
            fan_in = math.prod(shape[1:])
            bound = math.sqrt(6 / (shape[0] + shape[1])) if leaf == "in_proj_weight" else 1 / math.sqrt(fan_in)
            t = (torch.rand(shape, generator=gen) * 2 - 1) * bound
        out[name] = t
    return out


# ---------------------------------------------------------------- the model (ntr-model.md)

def linear(P, name, x):
    return F.linear(x, P[f"{name}.weight"], P[f"{name}.bias"])


def layer_norm(P, name, x, eps):
    return F.layer_norm(x, x.shape[-1:], P[f"{name}.weight"], P[f"{name}.bias"], eps)


def attention(q, k, v, heads):
    """Scaled dot-product attention with heads of E/heads: q [B, Tq, E], k, v [B, Tk, E]."""
    b, tq, e = q.shape
    split = lambda x: x.reshape(b, x.shape[1], heads, e // heads).transpose(1, 2)  # noqa: E731
    o = F.scaled_dot_product_attention(split(q), split(k), split(v))
    return o.transpose(1, 2).reshape(b, tq, e)


def vit_block(P, b, x, m):
    """x += ls1 * proj(attn(qkv'(norm1 x))); x += ls2 * fc2(gelu(fc1(norm2 x))); LoRA on q, v."""
    h = layer_norm(P, f"{b}.norm1", x, 1e-6)
    qkv = linear(P, f"{b}.attn.qkv", h)
    if m["lora_rank"] > 0:
        lora = lambda part: F.linear(F.linear(h, P[f"{b}.attn.qkv.{part}.lora_a"]),  # noqa: E731
                                     P[f"{b}.attn.qkv.{part}.lora_b"])
        dq, dv = lora("q"), lora("v")
        qkv = qkv + torch.cat([dq, torch.zeros_like(dq), dv], -1)
    q, k, v = qkv.chunk(3, -1)
    a = linear(P, f"{b}.attn.proj", attention(q, k, v, m["heads"]))
    x = x + P[f"{b}.ls1.gamma"] * a
    h = layer_norm(P, f"{b}.norm2", x, 1e-6)
    h = linear(P, f"{b}.mlp.fc2", F.gelu(linear(P, f"{b}.mlp.fc1", h)))
    return x + P[f"{b}.ls2.gamma"] * h


def encoder(P, m, images, omega_mask=None):
    """images [B, V, 3, H, W] in [0, 1]; omega_mask [B*V, Np] bool (masked view) ->
    scene tokens [B*V, N_s, D], patch outputs [B*V, Np, D]."""
    bsz, v, _, h, w = images.shape
    p, d, ns = m["patch"], m["dim"], m["scene_tokens"]
    hp, wp = h // p, w // p
    x = images.reshape(bsz * v, 3, h, w)[:, :, : hp * p, : wp * p]
    mean = x.new_tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = x.new_tensor(IMAGENET_STD).view(1, 3, 1, 1)
    x = (x - mean) / std
    tok = F.conv2d(x, P["patch_embed.proj.weight"], P["patch_embed.proj.bias"], stride=p)
    tok = tok.flatten(2).transpose(1, 2)  # [B*V, Np, D], row-major patches
    if omega_mask is not None:
        tok = torch.where(omega_mask[..., None], P["mask_token"].reshape(1, 1, d), tok)
    tok = tok + P["pos_embed"]
    n = bsz * v
    seq = torch.cat([
        P["scene_embeds"].repeat(bsz, 1, 1),  # sequence b*V + v gets scene_embeds[v]
        P["cls_token"].expand(n, -1, -1),
        P["reg_token"].expand(n, -1, -1),
        tok,
    ], 1)
    for i in range(m["depth"]):
        seq = vit_block(P, f"blocks.{i}", seq, m)
    seq = layer_norm(P, "norm", seq, 1e-6)
    return seq[:, :ns], seq[:, -tok.shape[1]:]


def branch(h, drop):
    """Dropout on the branch output, then drop-path (per sample), in training only."""
    if drop is None:
        return h
    p_drop, p_path = drop
    h = F.dropout(h, p_drop, training=True)
    keep = (torch.rand(h.shape[0], 1, 1) >= p_path).to(h.dtype) / (1 - p_path)
    return h * keep


def mha(P, name, q, kv, heads):
    """nn.MultiheadAttention: in_proj_weight = [Wq; Wk; Wv], out_proj."""
    wq, wk, wv = P[f"{name}.in_proj_weight"].chunk(3, 0)
    bq, bk, bv = P[f"{name}.in_proj_bias"].chunk(3, 0)
    o = attention(F.linear(q, wq, bq), F.linear(kv, wk, bk), F.linear(kv, wv, bv), heads)
    return linear(P, f"{name}.out_proj", o)


def decoder_block(P, name, x, mem, heads, eps, drop=None):
    h = layer_norm(P, f"{name}.self_attn_norm", x, eps)
    x = x + branch(mha(P, f"{name}.self_attn", h, h, heads), drop)
    q = layer_norm(P, f"{name}.cross_attn_norm_q", x, eps)
    kv = layer_norm(P, f"{name}.cross_attn_norm_kv", mem, eps)
    x = x + branch(mha(P, f"{name}.cross_attn", q, kv, heads), drop)
    h = layer_norm(P, f"{name}.mlp_norm", x, eps)
    h = linear(P, f"{name}.mlp.fc2", F.gelu(linear(P, f"{name}.mlp.fc1", h)))
    return x + branch(h, drop)


def head(P, name, x):
    return linear(P, f"{name}.lin1", F.relu(linear(P, f"{name}.lin0", x)))


def planner(P, m, scene, ego, drop=None, scorer_input=None):
    """scene [B*V, N_s, D], ego [B, 11] -> proposals of every head [B, N, T, 3], logits [B, N, 6].
    `scorer_input` [B, N, T, 3] replaces stopgrad(P_last) as the scorer's input."""
    b = ego.shape[0]
    n, t, v, ns = m["proposals"], m["poses"], len(m["cameras"]), m["scene_tokens"]
    mem = linear(P, "neck", scene).reshape(b, v * ns, -1)
    et = linear(P, "ego", ego[:, None, :])
    x = P["traj_query.weight"][None] + et
    proposals = [head(P, "traj_head.0", x).reshape(b, n, t, 3)]
    for i in range(m["dec_layers"]):
        x = decoder_block(P, f"traj_dec.layers.{i}", x, mem, m["planner_heads"], 1e-5, drop)
        proposals.append(head(P, f"traj_head.{i + 1}", x).reshape(b, n, t, 3))
    s_in = proposals[-1].detach() if scorer_input is None else scorer_input
    s = head(P, "score_embed", s_in.reshape(b, n, t * 3))
    for i in range(m["scorer_layers"]):
        s = decoder_block(P, f"score_dec.layers.{i}", s, mem, m["planner_heads"], 1e-5, drop)
    s = s + et
    logits = torch.cat([head(P, f"score_head.{k}", s) for k in SUBSCORES], -1)
    im = head(P, "score_head.im", s) if imitates(m) else None
    return proposals, logits, im


def reconstruct(P, m, scene, omega):
    """q = rec.query + pos_embed[Omega] attends to the same camera's scene tokens only."""
    q = P["rec.query"] + P["pos_embed"][0][omega]  # [B*V, m, D]
    for i in range(m["rec_layers"]):
        q = decoder_block(P, f"rec.layers.{i}", q, scene, m["rec_heads"], 1e-6)
    return linear(P, "rec.out", layer_norm(P, "rec.norm", q, 1e-6))


def losses(P, m, batch, teacher_z, omega, reconstructs, drop=None, scorer_input=None):
    """Every loss term of ntr-model.md "Losses" (dict of scalars), P_last and, with
    reconstruction, (z_hat, target) of the L1 term (None without)."""
    images = batch["images"]
    bsz, v = images.shape[:2]
    omega_mask = None
    if reconstructs:
        omega_mask = torch.zeros(bsz * v, teacher_z.shape[1], dtype=torch.bool)
        omega_mask.scatter_(1, omega, True)
    scene, _ = encoder(P, m, images, omega_mask)
    proposals, logits, im = planner(P, m, scene, batch["ego"], drop, scorer_input)
    last = proposals[-1]
    L = {"traj": (last - batch["traj_gt"][:, None]).abs().mean((2, 3)).min(1).values.mean()}
    bce = F.binary_cross_entropy_with_logits(logits, batch["score_targets"], reduction="none")
    # ntr's weights: the mean over the samples with targets (weighted mean, sum w x / sum w;
    # 0 when no sample has any), which is the spec's mean when every weight is 1
    w = batch["score_weights"]
    for k, name in enumerate(SUBSCORES):
        L[f"score_{name}"] = (bce[..., k] * w[..., k]).sum() / w[..., k].sum().clamp_min(1e-30)
    L["score"] = sum(L[f"score_{k}"] for k in SUBSCORES)
    L["plan"] = L["traj"] + L["score"]
    if im is not None:
        # cross-entropy of the softmax over the proposals against softmax(-ADE / imitation_scale),
        # the mean over the samples
        y = batch["imitation_targets"][..., 0]
        L["score_im"] = -(y * F.log_softmax(im[..., 0], -1)).sum(-1).mean()
        L["plan"] = L["plan"] + L["score_im"]
    L["total"] = L["plan"]
    rec = None
    if reconstructs:
        z_hat = reconstruct(P, m, scene, omega)
        target = torch.gather(teacher_z, 1, omega[..., None].expand(-1, -1, teacher_z.shape[2]))
        L["rec"] = (z_hat - target).abs().mean()
        L["total"] = L["plan"] + m["lambda_rec"] * L["rec"]
        rec = (z_hat, target)
    return L, last, rec


def l1_kink_allowance(P, keys, z_hat, target, lam, tol):
    """Per parameter, how far the gradient may differ because of the L1 term's kinks: an
    element with |z_hat - z*| under `tol` (the two implementations' forward agreement) may
    take the other sign in ntr, which moves the gradient by 2 lam / N |d z_hat_i / d theta|.
    A trained state (`ntr grad-dump --checkpoint`) has a few such elements; a fresh one none.
    Returns ({key: allowance tensor}, number of such elements)."""
    d = (z_hat - target).detach()
    near = (d.abs() < tol).nonzero().tolist()
    allow = {k: torch.zeros_like(P[k], dtype=torch.float64) for k in keys}
    n = z_hat.numel()
    for idx in near[:256]:
        gs = torch.autograd.grad(z_hat[tuple(idx)], [P[k] for k in keys], retain_graph=True,
                                 allow_unused=True)
        for k, g in zip(keys, gs):
            if g is not None:
                allow[k] += (2.0 * lam / n) * g.detach().double().abs()
    if len(near) > 256:
        raise SystemExit(f"check: {len(near)} L1 elements within {tol:.1e} of their target")
    return allow, len(near)


def lr_at(base, step, total):
    """Warm-up + cosine; W = max(1, round(0.1 S)) with round half away from zero (Rust's)."""
    w = max(1, math.floor(0.1 * total + 0.5))
    if step < w:
        return base * (step + 1) / w
    return base * 0.5 * (1 + math.cos(math.pi * (step - w) / max(1, total - w)))


def adamw(params, tr):
    return torch.optim.AdamW(params, lr=tr["lr"], betas=(tr["beta1"], tr["beta2"]),
                             eps=tr["eps"], weight_decay=tr["weight_decay"])


def clip_grads(params, c):
    """g *= min(1, c / (||g||_2 + 1e-6)) over all trainable tensors (PyTorch's clip_grad_norm_)."""
    if c is not None:
        torch.nn.utils.clip_grad_norm_([p for p in params if p.grad is not None], c)


# the spec's defaults of the config fields a preset file may leave out (a dump has them all)
MODEL_DEFAULTS = {"lambda_rec": 0.5, "rho_rec": 0.3, "prior_noise": 0.4, "train_base": False,
                  "prior_alpha": [1.0, 1.0, 1.0, 0.5, 0.5, 1.0, 1.0, 1.0]}
TRAIN_DEFAULTS = {"arm": "ema-semantic", "beta1": 0.9, "beta2": 0.999, "eps": 1e-8,
                  "weight_decay": 0.01, "grad_clip": None, "ema_momentum": 0.999}

ARMS = {"none": (False, False, False), "frozen-random": (True, False, False),
        "frozen-semantic": (True, False, True), "ema-random": (True, True, False),
        "ema-semantic": (True, True, True)}  # arm -> (reconstructs, ema, semantic)


# ---------------------------------------------------------------- check

def report(rows, name, got, ref, tol_rel, tol_abs):
    """One group's max abs error and max rel error (abs error / max |ref| of that tensor);
    an error under tol_abs (a number, or a function of the tensor's name) always passes."""
    worst_abs, worst_rel, worst = 0.0, 0.0, ""
    for key in ref:
        g, r = got[key].detach().double(), ref[key].double()
        if g.shape != r.shape:
            raise SystemExit(f"check: {name} {key}: shape {tuple(g.shape)} vs the dump's {tuple(r.shape)}")
        err = (g - r).abs().max().item() if r.numel() else 0.0
        floor = tol_abs(key) if callable(tol_abs) else tol_abs
        rel = err / max(r.abs().max().item(), floor / tol_rel)
        if rel >= worst_rel:
            worst_rel, worst = rel, key
        worst_abs = max(worst_abs, err)
    ok = worst_rel <= tol_rel
    rows.append(ok)
    print(f"{name:<22} {len(ref):>4} {worst_abs:>11.3e} {worst_rel:>11.3e} {tol_rel:>9.0e}  "
          f"{'ok' if ok else 'FAIL'}  (worst: {worst})")


def check(args):
    dtype = getattr(torch, args.dtype)
    torch.set_num_threads(args.threads)
    if not os.path.isfile(args.dump):
        raise SystemExit(f"check: {args.dump}: no such file (write one with `ntr grad-dump`)")
    with safe_open(args.dump, "np") as f:
        meta = f.metadata() or {}
    if meta.get("format") != "ntr-grad-dump-1":
        raise SystemExit(f"check: {args.dump}: not an ntr grad dump (format {meta.get('format')!r})")
    raw = load_file(args.dump)
    T = {k: torch.from_numpy(v.astype(np.int64) if v.dtype.kind in "ui" else v) for k, v in raw.items()}
    group = lambda pre: {k[len(pre):]: t for k, t in T.items() if k.startswith(pre)}  # noqa: E731
    cfg = json.loads(meta["config"])
    m, tr = cfg["model"], cfg["train"]
    arm = meta["arm"]
    reconstructs, ema, _ = ARMS[arm]
    params, grads, teacher = group("param."), group("grad."), group("teacher.")
    batch, loss_ref = group("batch."), group("loss.")
    nxt, teacher_next = group("next."), group("teacher_next.")
    no_grad = set(filter(None, meta.get("no_grad", "").split(",")))
    need = ["images", "ego", "traj_gt", "score_targets", "scorer_input"]
    need += ["omega", "teacher_z"] if reconstructs else []
    need += ["imitation_targets"] if imitates(m) else []
    missing = [f"batch.{k}" for k in need if k not in batch]
    terms = LOSS_TERMS[:-1] + ["rec"] * reconstructs + ["score_im"] * imitates(m)
    missing += [f"loss.{k}" for k in terms if k not in loss_ref]
    if missing or not grads or not nxt:
        raise SystemExit(f"check: {args.dump}: missing {', '.join(missing) or 'grad.* or next.*'}")
    # the weights are ntr's extra (0 for a sample without scene geometry); the spec has none
    batch.setdefault("score_weights", torch.ones_like(batch["score_targets"]))
    print(f"dump {args.dump}: arm {arm}, batch {batch['images'].shape[0]}, "
          f"{len(params)} tensors ({len(grads)} trainable), lr {meta['lr']}, torch {torch.__version__}, "
          f"{args.dtype}")

    # the contract: names, shapes and the trainable set of the spec's parameter table
    findings = []
    spec = param_shapes(m, reconstructs)
    for k in sorted(set(spec) ^ set(params)):
        findings.append(f"parameter {k}: {'missing from the dump' if k in spec else 'not in the spec'}")
    for k in sorted(set(spec) & set(params)):
        if tuple(params[k].shape) != spec[k][0]:
            findings.append(f"parameter {k}: shape {tuple(params[k].shape)}, the spec {spec[k][0]}")
    want_trainable = {k for k, (_, t) in spec.items() if t}
    for k in sorted(want_trainable ^ set(grads)):
        findings.append(f"grad.{k}: {'missing' if k in want_trainable else 'present for a frozen tensor'}")
    want_teacher = teacher_names(spec) if reconstructs else set()
    for k in sorted(want_teacher ^ set(teacher)):
        findings.append(f"teacher.{k}: {'missing' if k in want_teacher else 'not an encoder tensor'}")
    want_lr = lr_at(tr["lr"], 0, tr["steps"])
    if abs(float(meta["lr"]) - want_lr) > 1e-6 * want_lr:
        findings.append(f"lr {meta['lr']}: the schedule's step 0 is {want_lr:e}")
    tg = batch["score_targets"]
    for k in (0, 2):
        if (tg[..., k] == 0.5).any():
            findings.append(f"batch.score_targets: {SUBSCORES[k]} has a 0.5 target (the spec maps it to 0)")
    if reconstructs:
        om = batch["omega"]
        np_ = params["pos_embed"].shape[1]
        if om.shape[-1] != math.floor(m["rho_rec"] * np_):
            findings.append(f"batch.omega: m = {om.shape[-1]}, floor(rho_rec Np) = {math.floor(m['rho_rec'] * np_)}")
        srt = om.sort(-1).values
        if (srt[..., 1:] == srt[..., :-1]).any() or om.min() < 0 or om.max() >= np_:
            findings.append("batch.omega: indices not distinct or out of range")

    # forward and autograd
    P = {k: t.to(dtype).clone().requires_grad_(k in grads) for k, t in params.items()}
    bt = {k: t.to(dtype) if t.is_floating_point() else t for k, t in batch.items()}
    bsz, v = bt["images"].shape[:2]
    rows = []
    print(f"{'group':<22} {'n':>4} {'max abs':>11} {'max rel':>11} {'tol rel':>9}")
    teacher_z = omega = None
    if reconstructs:
        Pt = {k: t.to(dtype) for k, t in teacher.items()}
        with torch.no_grad():
            _, teacher_z = encoder(Pt, m, bt["images"])
        report(rows, "teacher latents", {"z": teacher_z.reshape(bt["teacher_z"].shape)},
               {"z": batch["teacher_z"]}, args.tol_forward, 1e-6)
        omega = bt["omega"].reshape(bsz * v, -1)
        # the losses from the dump's own teacher latents (checked just above), so that the
        # gradients' L1 signs do not hang on the teacher's f32 rounding
        teacher_z = bt["teacher_z"].reshape(teacher_z.shape)
    L, last, rec = losses(P, m, bt, teacher_z, omega, reconstructs, scorer_input=bt["scorer_input"])
    report(rows, "proposals (P_last)", {"p": last}, {"p": batch["scorer_input"]}, args.tol_forward, 1e-6)
    report(rows, "loss terms", L, {k: loss_ref[k].reshape(()) for k in LOSS_TERMS + ["score_im"] if k in loss_ref},
           args.tol_forward, 1e-6)
    allow, kinks = ({}, 0)
    if rec is not None:
        z_hat, target = rec
        tol = args.tol_forward * max(target.abs().max().item(), 1e-30)
        keys = [k for k in grads if k not in no_grad]
        allow, kinks = l1_kink_allowance(P, keys, z_hat, target, m["lambda_rec"], tol)
    L["total"].backward()
    got = {k: (P[k].grad if P[k].grad is not None else torch.zeros_like(P[k])) for k in grads}
    if kinks:
        print(f"{'':<22} ({kinks} rec elements at an L1 kink: their sign may differ, allowed for)")
        for k, a in allow.items():
            diff = got[k].double() - grads[k].double()
            got[k] = grads[k].double() + diff.sign() * (diff.abs() - a).clamp_min(0)
    report(rows, "gradients", got, grads, args.tol_grad, 1e-6)
    for k in sorted(no_grad):
        if P[k].grad is not None and P[k].grad.abs().max() > 0:
            findings.append(f"no_grad lists {k}, but the loss reaches it")
    unreached = sorted(k for k in grads if P[k].grad is None)
    if set(unreached) != no_grad:
        findings.append(f"no_grad metadata {sorted(no_grad)}; autograd reaches all but {unreached}")

    # one AdamW step on the dump's own gradients (isolates the optimizer), then the EMA
    Q = {k: t.to(dtype).clone() for k, t in params.items()}
    opt_params = [Q[k] for k in grads]
    for k in grads:
        Q[k].grad = None if k in no_grad else grads[k].to(dtype)
    opt = adamw(opt_params, tr)
    for g_ in opt.param_groups:
        g_["lr"] = float(meta["lr"])
    clip_grads(opt_params, tr.get("grad_clip"))
    opt.step()
    report(rows, "AdamW step (next.*)", Q, nxt, args.tol_step, 1e-6)
    # the update itself (next - param, in f64): a wrong lr or bias correction shows here
    # although it hides under next.*'s magnitude; the f32 rounding of next.* bounds it, so
    # 2 ulp of the tensor's largest value always pass (a decay-only update is below that)
    upd = {k: Q[k].double() - params[k].double() for k in grads}
    upd_ref = {k: nxt[k].double() - params[k].double() for k in grads}
    ulp2 = lambda k: 2 * 2.0 ** -23 * max(params[k].abs().max().item(), 1e-30)  # noqa: E731
    report(rows, "AdamW update", upd, upd_ref, args.tol_update, ulp2)
    if reconstructs:
        mu = float(meta["ema_momentum"])
        ema_got = {k: (mu * t.to(dtype) + (1 - mu) * Q[k]) if ema else t for k, t in teacher.items()}
        report(rows, "EMA (teacher_next.*)", ema_got, teacher_next, args.tol_step, 1e-6)

    for f in findings:
        print(f"finding: {f}")
    ok = all(rows) and not findings
    print("check:", "ok" if ok else "FAILED")
    return 0 if ok else 1


# ---------------------------------------------------------------- bench

def bench(args):
    torch.set_num_threads(args.threads)
    # every tensor on the bench's device; the step's closing .item() waits for it, so the
    # step time is the device's (the forward/backward split is not synchronised on a GPU)
    torch.set_default_device(args.device)
    torch.manual_seed(0)
    if args.dump:
        with safe_open(args.dump, "np") as f:
            cfg = json.loads(f.metadata()["config"])
    else:
        import tomllib
        with open(os.path.join(REPO, "assets/configs/small.toml"), "rb") as f:
            cfg = tomllib.load(f)
        cfg = {"model": {**MODEL_DEFAULTS, **cfg["model"]}, "train": {**TRAIN_DEFAULTS, **cfg["train"]}}
    m, tr = cfg["model"], cfg["train"]
    reconstructs, ema, semantic = ARMS[tr["arm"]]
    b, v, k = args.batch, len(m["cameras"]), len(m["prior_alpha"])
    p = m["patch"]
    hp, wp = m["image_height"] // p, m["image_width"] // p
    np_, n, t = hp * wp, m["proposals"], m["poses"]
    msk = math.floor(m["rho_rec"] * np_)
    alpha = torch.tensor(m["prior_alpha"])
    # the Rust bench's inputs: random pixels and masks, a straight expert, no scene geometry
    batch = {
        "images": torch.rand(b, v, 3, m["image_height"], m["image_width"]),
        "ego": torch.zeros(b, 11).index_fill_(1, torch.tensor([3]), 8.0),
        "traj_gt": torch.stack([torch.arange(1, t + 1) * 4.0 * m["pose_dt"],
                                torch.zeros(t), torch.zeros(t)], -1).expand(b, t, 3).contiguous(),
        "score_targets": torch.rand(b, n, 6).round(),
        "score_weights": torch.ones(b, n, 6),
        "imitation_targets": torch.softmax(torch.randn(b, n, 1), 1),
    }
    masks = torch.rand(b * v, k, np_)
    P = {name: tns.requires_grad_(trains)
         for name, tns in init_params(m, reconstructs, 0).items()
         for trains in [param_shapes(m, reconstructs)[name][1]]}
    trainable = [tns for tns in P.values() if tns.requires_grad]
    teacher = {name: P[name].detach().clone() for name in teacher_names(P)}
    opt = adamw(trainable, tr)
    drop = (m["dropout"], m["drop_path"])
    mu = tr["ema_momentum"]

    def step(s):
        """One training step; returns its (forward, backward, optimizer) ms."""
        t0 = time.perf_counter()
        omega = teacher_z = None
        if reconstructs:  # Omega: top-m of the prior + noise
            noise = torch.randn(b * v, np_)
            if semantic:
                g = masks / masks.sum(1, keepdim=True).clamp_min(1e-30)
                score = (alpha[None, :, None] * g).sum(1) + m["prior_noise"] * noise
            else:
                score = noise
            omega = score.topk(msk, -1).indices.sort(-1).values
            with torch.no_grad():
                _, teacher_z = encoder(teacher, m, batch["images"])
        L, _, _ = losses(P, m, batch, teacher_z, omega, reconstructs, drop)
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        L["total"].backward()
        t2 = time.perf_counter()
        for g_ in opt.param_groups:
            g_["lr"] = lr_at(tr["lr"], s, tr["steps"])
        clip_grads(trainable, tr.get("grad_clip"))
        opt.step()
        if ema:
            with torch.no_grad():
                for name, tt in teacher.items():
                    tt.lerp_(P[name], 1 - mu)
        _ = L["total"].item()
        t3 = time.perf_counter()
        return (t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3

    quiet = os.environ.get("NTR_QUIET") == "1"
    times = []
    for s in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        split = step(s)
        ms = (time.perf_counter() - t0) * 1e3
        if s >= args.warmup:
            times.append((ms, split))
        if not quiet:
            print(f"\rstep {s + 1}/{args.warmup + args.steps} {ms:.0f} ms", end="", file=sys.stderr)
    if not quiet:
        print(file=sys.stderr)
    step_ms = statistics.median(x[0] for x in times)
    med = lambda i: statistics.median(x[1][i] for x in times)  # noqa: E731
    print(json.dumps({
        "name": "small (pytorch)", "batch": b, "threads": args.threads, "torch": torch.__version__,
        "device": args.device,
        "step_ms": round(step_ms, 2), "step_ms_min": round(min(x[0] for x in times), 2),
        "forward_ms": round(med(0), 2), "backward_ms": round(med(1), 2),
        "optimizer_ms": round(med(2), 2), "steps": args.steps,
    }))
    return 0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="mode", required=True)
    c = sub.add_parser("check", help="recompute an `ntr grad-dump` file")
    c.add_argument("dump")
    c.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    c.add_argument("--threads", type=int, default=2)
    c.add_argument("--tol-forward", type=float, default=2e-5, help="teacher latents, proposals, losses")
    c.add_argument("--tol-grad", type=float, default=1e-4, help="gradients")
    c.add_argument("--tol-step", type=float, default=1e-6, help="AdamW step and EMA")
    c.add_argument("--tol-update", type=float, default=2e-2, help="AdamW update (next - param)")
    bn = sub.add_parser("bench", help="time the small-preset training step")
    bn.add_argument("--steps", type=int, default=10)
    bn.add_argument("--warmup", type=int, default=2)
    bn.add_argument("--threads", type=int, default=2)
    bn.add_argument("--batch", type=int, default=8)
    bn.add_argument("--dump", help="take the config from a dump instead of assets/configs/small.toml")
    bn.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    args = ap.parse_args()
    sys.exit(check(args) if args.mode == "check" else bench(args))


if __name__ == "__main__":
    main()
