"""The diffusion head's 1D U-Net at inference, compiled (numba): the same function as
`ConditionalUnet1D.forward` (to float32 rounding, a test pins it), in about a third of the time
for the policy's chunk sizes.

At inference the U-Net runs 10 times a decision on 16 samples of an 8-step chunk: tensors of a
few thousand numbers, where torch spends most of its time between kernels (a convolution at 0.2
ms, a Mish at 0.15 ms). Here a convolution is one BLAS product on the rows' neighbours (channels
last: row b * L + l is sample b at step l), a group norm, its Mish and the FiLM modulation one
pass, and Mish's exponential a polynomial the compiler vectorizes. The FiLM projections need no
U-Net: `film_terms` computes, for every DDIM step at once, the condition's part (per sample) and
the timestep's part (per step) of each block's scale and shift.

Weights are read from the module (`pack`) and kept while its parameters are unchanged.
"""

from __future__ import annotations

import ctypes
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from numba import njit
from numba.typed import List
from torch import nn

_F = np.float32


def _one_blas_thread() -> None:
    """numba's matrix products call scipy's OpenBLAS, which runs a thread per core on products this
    size: one thread, as torch at inference (coa_hybrid.policy.loading.INFERENCE_THREADS), so that
    episodes run side by side do not fight over the cores with spinning BLAS threads."""
    import scipy

    for lib in sorted((Path(scipy.__file__).parent.parent / "scipy.libs").glob("libscipy_openblas*.so*")):
        setter = getattr(ctypes.CDLL(str(lib)), "scipy_openblas_set_num_threads", None)
        if setter is not None:
            setter(1)


_one_blas_thread()
# exp(x) = 2^k * e^r, r = x - k ln 2 in [-ln2/2, ln2/2] (Cody-Waite, ln 2 in two parts), e^r by
# its Taylor polynomial to r^7 (relative error < 2e-7 there)
_LOG2E, _LN2_HI, _LN2_LO = _F(1.4426950408889634), _F(0.693359375), _F(-2.12194440e-4)
_E0, _E1, _E2, _E3, _E4, _E5, _E6, _E7 = (_F(c) for c in (1.0, 1.0, 1 / 2, 1 / 6, 1 / 24, 1 / 120, 1 / 720, 1 / 5040))
# Mish(x) = x tanh(softplus(x)) = x a / (a + 2), a = e^x (e^x + 2); beyond 20 it is x to float32's
# last bit (torch's softplus threshold), below -80 it is 0 to 1e-33
_LO, _HI, _HALF, _TWO = _F(-80.0), _F(20.0), _F(0.5), _F(2.0)
#: the compiler may reorder sums and fuse multiply-adds (vectorized loops), but not assume the
#: numbers finite: a NaN in the weights or the condition comes out as NaN, as from torch (the
#: checkpoint check counts those predictions), and a division never raises (numpy's error model)
_FAST = {"reassoc", "contract", "nsz", "arcp"}


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _mish(f: np.ndarray) -> None:
    """Mish in place on a flat float32 array."""
    n = f.size
    bits = np.empty(n, np.int32)
    poly = np.empty(n, np.float32)
    for i in range(n):
        x = f[i]
        x = x if x < _HI else _HI  # a NaN clamps to _HI here; f[i] itself carries it to the output
        x = x if x > _LO else _LO
        k = np.floor(x * _LOG2E + _HALF)
        r = (x - k * _LN2_HI) - k * _LN2_LO
        poly[i] = _E0 + r * (_E1 + r * (_E2 + r * (_E3 + r * (_E4 + r * (_E5 + r * (_E6 + r * _E7))))))
        bits[i] = (np.int32(k) + np.int32(127)) << np.int32(23)
    scale = bits.view(np.float32)
    for i in range(n):
        e = poly[i] * scale[i]
        a = e * (e + _TWO)
        f[i] = f[i] * (a / (a + _TWO))


@njit(cache=True, error_model="numpy")
def _conv3(h: np.ndarray, length: int, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Conv1d, kernel 3, padding 1, on rows (B * L, C_in) -> (B * L, C_out); w (3 C_in, C_out)."""
    n, c = h.shape
    u = np.zeros((n, 3 * c), np.float32)
    for r in range(n):
        step = r % length
        if step > 0:
            u[r, :c] = h[r - 1]
        u[r, c: 2 * c] = h[r]
        if step < length - 1:
            u[r, 2 * c:] = h[r + 1]
    return u @ w + b


@njit(cache=True, fastmath=_FAST, error_model="numpy")
def _norm_mish(h: np.ndarray, length: int, groups: int, gamma: np.ndarray, beta: np.ndarray, eps: float,
               film_c: np.ndarray, film_t: np.ndarray) -> None:
    """In place: GroupNorm(groups) over each sample's (L, C / groups) block, Mish, and with a FiLM
    (film_c (B, 2C) + film_t (2C,): scale, then shift) h * (1 + scale) + shift."""
    n, c = h.shape
    cg = c // groups
    count = length * cg
    for b0 in range(0, n, length):
        block = h[b0: b0 + length]
        for g in range(groups):
            part = block[:, g * cg: (g + 1) * cg]
            s = 0.0
            for r in range(length):
                for j in range(cg):
                    s += part[r, j]
            mean = s / count
            v = 0.0
            for r in range(length):
                for j in range(cg):
                    d = part[r, j] - mean
                    v += d * d
            inv = _F(1.0 / np.sqrt(v / count + eps))
            m = _F(mean)
            for r in range(length):
                for j in range(cg):
                    part[r, j] = (part[r, j] - m) * inv * gamma[g * cg + j] + beta[g * cg + j]
    _mish(h.reshape(-1))
    if film_c.shape[0] == 0:
        return
    for r in range(n):
        fc = film_c[r // length]
        for j in range(c):
            h[r, j] = h[r, j] * (_F(1.0) + fc[j] + film_t[j]) + (fc[c + j] + film_t[c + j])


@njit(cache=True, error_model="numpy")
def _forward(x: np.ndarray, length: int, mats, vecs, film_c: np.ndarray, film_t: np.ndarray, n_down: int,
             groups: int, eps: float, out_w: np.ndarray, out_b: np.ndarray) -> np.ndarray:
    """The U-Net on rows x (B * L, A) with block k's weights mats[3k: 3k + 3] (conv1, conv2, skip
    or (0, 0)), vecs[7k: 7k + 7] (conv1 bias, norm1 weight and bias, the same for conv2, skip
    bias) and FiLM terms film_c (B, F), film_t (F,), block k's 2 C_k columns after those of the
    blocks before it."""
    none = np.zeros((0, 0), np.float32)
    h = x
    skips = List()
    start = 0
    for k in range(len(mats) // 3):
        if k > n_down:  # an up block: the matching down block's output beside
            h = np.hstack((h, skips[2 * n_down - k - 1]))
        c2 = 2 * mats[3 * k].shape[1]
        y = _conv3(h, length, mats[3 * k], vecs[7 * k])
        _norm_mish(y, length, groups, vecs[7 * k + 1], vecs[7 * k + 2], eps, film_c[:, start: start + c2],
                   film_t[start: start + c2])
        y = _conv3(y, length, mats[3 * k + 1], vecs[7 * k + 3])
        _norm_mish(y, length, groups, vecs[7 * k + 4], vecs[7 * k + 5], eps, none, film_t[:0])
        h = y + (h if mats[3 * k + 2].shape[0] == 0 else h @ mats[3 * k + 2] + vecs[7 * k + 6])
        start += c2
        if k < n_down:
            skips.append(h)
    return h @ out_w + out_b


def _conv_matrix(conv: nn.Conv1d) -> np.ndarray:
    """(C_out, C_in, k) -> (k C_in, C_out): row i * C_in + c multiplies input channel c at offset i - k // 2."""
    w = conv.weight.detach()
    return np.ascontiguousarray(w.permute(2, 1, 0).reshape(-1, w.shape[0]).numpy(), dtype=_F)


def _vector(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().numpy(), dtype=_F)


@dataclass
class Packed:
    """A U-Net's weights as the compiled forward reads them."""

    key: tuple
    mats: List
    vecs: List
    out_w: np.ndarray
    out_b: np.ndarray
    n_down: int
    groups: int
    eps: float


def _blocks(net) -> list:
    return [*net.down, net.mid, *net.up]


_PACKED: "weakref.WeakKeyDictionary[nn.Module, Packed]" = weakref.WeakKeyDictionary()


def pack(net) -> Packed:
    """`net`'s (a ConditionalUnet1D) weights for `forward`, kept while its parameters are the same
    tensors, unchanged since (an optimizer step or a load_state_dict packs them again)."""
    key = tuple((p.data_ptr(), p._version) for p in net.parameters())
    cached = _PACKED.get(net)
    if cached is not None and cached.key == key:
        return cached
    mats, vecs = List(), List()
    for blk in _blocks(net):
        mats.append(_conv_matrix(blk.conv1[0]))
        mats.append(_conv_matrix(blk.conv2[0]))
        skip = isinstance(blk.skip, nn.Conv1d)
        mats.append(_conv_matrix(blk.skip) if skip else np.zeros((0, 0), _F))
        for t in (blk.conv1[0].bias, blk.conv1[1].weight, blk.conv1[1].bias,
                  blk.conv2[0].bias, blk.conv2[1].weight, blk.conv2[1].bias):
            vecs.append(_vector(t))
        vecs.append(_vector(blk.skip.bias) if skip else np.zeros(0, _F))
    norm = net.down[0].conv1[1]
    _PACKED[net] = Packed(key, mats, vecs, _conv_matrix(net.out), _vector(net.out.bias), len(net.down),
                          norm.num_groups, float(norm.eps))
    return _PACKED[net]


def film_terms(net, cond: torch.Tensor, t_features: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Each block's FiLM Linear(Mish([cond, t_features])) split into the condition's part with the
    bias, (B, F), and the timestep's, (steps, F) for the timestep features (steps, t_dim) of the
    DDIM steps (the net's `t_mlp` of their embedding); block k's 2 C_k columns come after those of
    the blocks before it."""
    c = nn.functional.mish(cond)
    t = nn.functional.mish(t_features)
    n = cond.shape[1]
    lins = [blk.film[1] for blk in _blocks(net)]
    by_cond = nn.functional.linear(c, torch.cat([lin.weight[:, :n] for lin in lins]),
                                   torch.cat([lin.bias for lin in lins]))
    by_step = t @ torch.cat([lin.weight[:, n:] for lin in lins]).T
    return _vector(by_cond), _vector(by_step)


def forward(packed: Packed, x: np.ndarray, by_cond: np.ndarray, by_step: np.ndarray, step: int) -> np.ndarray:
    """The predicted noise (B, H, A) for noisy actions x (B, H, A) at DDIM step `step` of
    `film_terms`."""
    b, length, a = x.shape
    out = _forward(np.ascontiguousarray(x.reshape(b * length, a), dtype=_F), length, packed.mats, packed.vecs,
                   by_cond, by_step[step], packed.n_down, packed.groups, packed.eps, packed.out_w, packed.out_b)
    return out.reshape(b, length, a)
