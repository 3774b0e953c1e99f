"""Independent reference for ntr's pos_embed resize.

usage: bicubic_ref.py IN OUT HF WF HT WT DIM MODE BACKEND
IN: little-endian f32, a (HF*WF, DIM) row-major grid. OUT: little-endian f64, (HT*WT, DIM).
MODE: `bicubic` (F.interpolate antialias=False) or `antialias` (antialias=True).
BACKEND: `numpy` builds the dense 1-D interpolation matrices from PyTorch's definition
(align_corners=False) in float64; `torch64` / `torch32` call torch.nn.functional.interpolate
itself on a float64 / float32 tensor (timm resizes in float32).
"""
import sys

import numpy as np


def keys_cubic(x, a):
    x = np.abs(x)
    near = (a + 2) * x**3 - (a + 3) * x**2 + 1
    far = a * x**3 - 5 * a * x**2 + 8 * a * x - 4 * a
    return np.where(x <= 1, near, np.where(x < 2, far, 0.0))


def matrix_plain(n_in, n_out):
    """antialias=False: 4 taps around the source coordinate, indices clamped to the grid."""
    m = np.zeros((n_out, n_in))
    for i in range(n_out):
        s = (i + 0.5) * n_in / n_out - 0.5
        f = int(np.floor(s))
        for j in range(f - 1, f + 3):
            m[i, min(max(j, 0), n_in - 1)] += keys_cubic(s - j, -0.75)
    return m


def matrix_antialias(n_in, n_out):
    """antialias=True: PIL cubic (a=-0.5) stretched by the scale when shrinking; taps
    outside the grid are dropped and each row renormalised."""
    scale = n_in / n_out
    stretch = max(scale, 1.0)
    m = np.zeros((n_out, n_in))
    for i in range(n_out):
        center = (i + 0.5) * scale
        j = np.arange(n_in)
        m[i] = keys_cubic((j + 0.5 - center) / stretch, -0.5)
        m[i] /= m[i].sum()
    return m


def main():
    src, dst = sys.argv[1], sys.argv[2]
    hf, wf, ht, wt, dim = (int(v) for v in sys.argv[3:8])
    mode, backend = sys.argv[8], sys.argv[9]
    x = np.fromfile(src, dtype="<f4").reshape(hf, wf, dim)
    if backend == "numpy":
        make = matrix_plain if mode == "bicubic" else matrix_antialias
        y = np.einsum("ai,bj,ijd->abd", make(hf, ht), make(wf, wt), x.astype(np.float64))
    else:
        import torch
        import torch.nn.functional as F

        dtype = torch.float64 if backend == "torch64" else torch.float32
        t = torch.from_numpy(x.copy()).to(dtype).permute(2, 0, 1).unsqueeze(0)
        t = F.interpolate(t, size=(ht, wt), mode="bicubic", align_corners=False,
                          antialias=(mode == "antialias"))
        y = t.squeeze(0).permute(1, 2, 0).numpy().astype(np.float64)
    y.astype("<f8").tofile(dst)
    print("ok", y.shape)


main()
