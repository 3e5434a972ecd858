"""Independent references for QDQ convolution networks: exact integer arithmetic, and the AVX2 one.

:func:`qdq_reference` evaluates an edgeq QAT QDQ file (``edgeq.qat.export``: ``l<i>.*`` layers)
with numpy in int64 / float64, as the ONNX operators define it: ``q = clamp(round_half_even(x / s)
+ z)``, ``y = s_x * s_w * sum((q_x - z_x) * q_w) + b``, ReLU. ``pairs="saturate"`` models the int8
kernels of CPUs without VNNI (``edgeq.runtime.cpu.SATURATING``): activations are held as u8 (s8
ones shifted by +128, their zero point with them), each product of neighbours along the reduction
axis, ordered (kernel row, kernel column, input channel) as the channels-last kernels lay it out,
is summed in pairs into a saturating int16 (VPMADDUBSW), then in int32.
"""

from __future__ import annotations

from typing import Dict

import numpy as np

INT16 = (-32768, 32767)


def _im2col(x: np.ndarray, k: int, stride: int, pad: int, fill: int) -> np.ndarray:
    """(n, ho, wo, k * k * c) patches, ordered (kernel row, kernel column, channel); padding = ``fill``."""
    n, c, h, w = x.shape
    xp = np.pad(x, ((0, 0), (0, 0), (pad, pad), (pad, pad)), constant_values=fill)
    ho, wo = (h + 2 * pad - k) // stride + 1, (w + 2 * pad - k) // stride + 1
    cols = np.empty((n, ho, wo, k, k, c), dtype=x.dtype)
    for i in range(k):
        for j in range(k):
            cols[:, :, :, i, j, :] = xp[
                :, :, i : i + stride * ho : stride, j : j + stride * wo : stride
            ].transpose(0, 2, 3, 1)
    return cols.reshape(n, ho, wo, k * k * c)


def _dot(cols: np.ndarray, w: np.ndarray, pairs: str) -> np.ndarray:
    """sum_k cols[..., k] * w[o, k] in int64; ``saturate``: neighbour pairs clipped to int16 first."""
    if pairs == "exact":
        return np.einsum("nhwk,ok->nhwo", cols, w)
    if cols.shape[-1] % 2:
        cols = np.concatenate([cols, np.zeros(cols.shape[:-1] + (1,), cols.dtype)], -1)
        w = np.concatenate([w, np.zeros((w.shape[0], 1), w.dtype)], -1)
    out = np.zeros(cols.shape[:-1] + (w.shape[0],), dtype=np.int64)
    for o in range(w.shape[0]):
        prod = cols * w[o]
        out[..., o] = np.clip(prod[..., 0::2] + prod[..., 1::2], *INT16).sum(-1)
    return out


def qdq_reference(path: str, x: np.ndarray, pairs: str = "exact") -> np.ndarray:
    """The file's output on ``x`` (float32 ``(n, 4, R, R)``) by exact integer arithmetic (see module doc)."""
    import onnx
    from onnx import helper, numpy_helper

    m = onnx.load(path)
    init: Dict[str, np.ndarray] = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
    names = {n.name for n in m.graph.node}
    y = x.astype(np.float64)
    i = 0
    while f"l{i}.conv" in names:
        p = f"l{i}"
        node = next(n for n in m.graph.node if n.name == f"{p}.conv")
        at = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        W, b = init[f"{p}.weight"].astype(np.float64), init[f"{p}.bias"].astype(np.float64)
        k, stride, pad = W.shape[-1], at["strides"][0], at["pads"][0]
        wmat = lambda v: v.transpose(0, 2, 3, 1).reshape(v.shape[0], -1)  # noqa: E731  (row, col, channel)
        if f"{p}.x_scale" in init:
            sx, zx = float(init[f"{p}.x_scale"]), int(init[f"{p}.x_zero"])
            lo, hi = (-128, 127) if init[f"{p}.x_zero"].dtype == np.int8 else (0, 255)
            q = np.clip(np.round(y / sx) + zx, lo, hi).astype(np.int64)
            sw = init[f"{p}.w_scale"].astype(np.float64)
            qw = np.clip(np.round(W / sw[:, None, None, None]), -128, 127).astype(np.int64)
            if pairs == "saturate" and lo < 0:  # s8 activations run as u8 + 128
                q, zx = q + 128, zx + 128
            wm = wmat(qw)
            acc = _dot(_im2col(q, k, stride, pad, zx), wm, pairs) - zx * wm.sum(1)
            out = acc * sx * sw + b
        else:
            out = np.einsum("nhwk,ok->nhwo", _im2col(y, k, stride, pad, 0), wmat(W)) + b
        y = out.transpose(0, 3, 1, 2)
        if f"{p}.relu" in names:
            y = np.maximum(y, 0.0)
        i += 1
    return y.astype(np.float32)
