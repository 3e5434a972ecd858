"""Rotation and upsampling geometry of one decision step, matching VPG's torch code.

VPG rotates the padded network input with ``F.affine_grid`` + ``F.grid_sample(mode="nearest")``
using ``[[cos(-t), sin(-t), 0], [-sin(-t), cos(-t), 0]]``, rotates the coarse output back with
``[[cos t, sin t, 0], [-sin t, cos t, 0]]`` and upsamples bilinearly. This module computes, once
per spec, the exact integer sampling maps and interpolation matrices those calls amount to, so
the runtime can apply them with OpenCV and numpy (no torch). ``align_corners`` selects PyTorch's
two conventions; VPG (PyTorch 0.3) had only the one now called ``align_corners=True``.

Python 3.8 compatible, torch-free.
"""

from __future__ import annotations

import math
from typing import List, Tuple

import numpy as np


def base_grid(n: int, align_corners: bool) -> np.ndarray:
    """Normalised coordinates of ``n`` pixel centres, as ``F.affine_grid`` builds them."""
    g = np.linspace(-1.0, 1.0, n, dtype=np.float64) if n > 1 else np.zeros(1)
    if not align_corners:
        g = g * (n - 1) / n
    return g


def unnormalize(u: np.ndarray, n: int, align_corners: bool) -> np.ndarray:
    """Normalised coordinate -> pixel index, as ``F.grid_sample`` does."""
    if align_corners:
        return (u + 1.0) / 2.0 * (n - 1)
    return ((u + 1.0) * n - 1.0) / 2.0


def affine_before(theta: float) -> np.ndarray:
    """VPG's sampling matrix that rotates the network input by ``theta`` (radians)."""
    return np.array([[math.cos(-theta), math.sin(-theta), 0.0], [-math.sin(-theta), math.cos(-theta), 0.0]])


def affine_after(theta: float) -> np.ndarray:
    """VPG's sampling matrix that rotates the network output back."""
    return np.array([[math.cos(theta), math.sin(theta), 0.0], [-math.sin(theta), math.cos(theta), 0.0]])


def nearest_map(theta_mat: np.ndarray, size: int, align_corners: bool) -> Tuple[np.ndarray, np.ndarray]:
    """Integer source (col, row) of every output pixel for grid_sample(nearest, zeros padding).

    Returns two ``(size, size)`` int arrays; indices outside ``[0, size)`` mean "zero".
    torch rounds with nearbyint (half to even), as ``np.rint`` does.
    """
    g = base_grid(size, align_corners).astype(np.float32)
    xo, yo = np.meshgrid(g, g)  # xo varies along columns, yo along rows
    m = theta_mat.astype(np.float32)
    xi = m[0, 0] * xo + m[0, 1] * yo + m[0, 2]
    yi = m[1, 0] * xo + m[1, 1] * yo + m[1, 2]
    col = np.rint(unnormalize(xi, size, align_corners)).astype(np.int64)
    row = np.rint(unnormalize(yi, size, align_corners)).astype(np.int64)
    return col, row


def cv_remap_map(col: np.ndarray, row: np.ndarray, size: int) -> np.ndarray:
    """An OpenCV CV_16SC2 map: in-range indices kept, out-of-range pushed far outside (-> 0)."""
    bad = (col < 0) | (col >= size) | (row < 0) | (row >= size)
    m = np.stack([col, row], axis=-1)
    m[bad] = -32768 // 2
    return np.ascontiguousarray(m.astype(np.int16))


def rotation_angles(num_rotations: int) -> List[float]:
    return [k * 2.0 * math.pi / num_rotations for k in range(num_rotations)]


def bilinear_matrix(n_in: int, n_out: int, align_corners: bool) -> np.ndarray:
    """(n_out, n_in) matrix of 1-D bilinear upsampling, as ``F.interpolate(mode="bilinear")``.

    For ``align_corners=False`` this is the scale-factor form (source index
    ``(i + 0.5) * n_in / n_out - 0.5`` clamped at 0), which VPG's ``Upsample(scale_factor=16)``
    used on PyTorch >= 0.4.
    """
    i = np.arange(n_out, dtype=np.float64)
    if align_corners:
        src = i * (n_in - 1) / (n_out - 1) if n_out > 1 else np.zeros(1)
    else:
        src = np.maximum((i + 0.5) * n_in / n_out - 0.5, 0.0)
    i0 = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    w1 = src - i0
    a = np.zeros((n_out, n_in), dtype=np.float64)
    a[np.arange(n_out), i0] += 1.0 - w1
    a[np.arange(n_out), i1] += w1
    return a


def candidate_rows(a: np.ndarray) -> np.ndarray:
    """Rows of an interpolation matrix where a max of the interpolated signal can lie.

    Between two coarse samples the bilinear interpolant is linear, so over the output samples
    falling in one coarse interval its maximum sits at the first or last of them. Taking those
    per interval (for rows and for columns) finds the exact maximum of the full map.
    """
    lo = np.argmax(a > 0, axis=1)  # first coarse index with weight, per output row
    keep = set()
    for j in np.unique(lo):
        rows = np.nonzero(lo == j)[0]
        keep.add(int(rows[0]))
        keep.add(int(rows[-1]))
    return np.array(sorted(keep), dtype=np.int64)
