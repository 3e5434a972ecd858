"""The executed-pixel Q value and its Huber loss, differentiable, in the runtime's conventions.

The runtime's :class:`edgeq.runtime.postprocess.Postprocessor` turns the coarse ``(K, 2, o, o)`` network
output into ``Q (2, K, H, W)``: undo rotation k (nearest sampling map), upsample bilinearly
(matrices ``Ay``, ``Ax``) and crop. Each Q pixel is therefore a fixed weighted sum of at most
four coarse cells of one rotation and one primitive. :class:`PixelQ` reads those cells and
weights from the very Postprocessor the runtime uses, so the value trained is exactly the value
the deployed policy maximises, and the loss gradient reaches the network only through the
executed pixel's Q (VPG: a label map with weight 1 at that pixel and 0 elsewhere).
"""

from __future__ import annotations

from typing import Dict, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from ..runtime.postprocess import Postprocessor


class PixelQ:
    """``Q[p, k, row, col]`` of a batch of network outputs, as torch ops (gradients flow)."""

    def __init__(self, post: Postprocessor) -> None:
        self.post = post
        self.o = post.o
        self._cache: Dict[Tuple[int, int, int], Tuple[np.ndarray, np.ndarray]] = {}

    def terms(self, k: int, row: int, col: int) -> Tuple[np.ndarray, np.ndarray]:
        """Flat coarse-cell indices (in rotation k's network frame) and their weights."""
        key = (int(k), int(row), int(col))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        o, m = self.o, self.post.maps[key[0]]  # m[i, j] = (src col, src row), CV_16SC2
        cells: Dict[int, float] = {}
        for i in np.nonzero(self.post.Ay[key[1]])[0]:
            for j in np.nonzero(self.post.Ax[key[2]])[0]:
                c, r = int(m[i, j, 0]), int(m[i, j, 1])
                if 0 <= r < o and 0 <= c < o:  # outside the rotated frame: a zero sample
                    w = float(self.post.Ay[key[1], i]) * float(self.post.Ax[key[2], j])
                    cells[r * o + c] = cells.get(r * o + c, 0.0) + w
        flat = np.array(sorted(cells), dtype=np.int64)
        weights = np.array([cells[f] for f in flat], dtype=np.float32)
        self._cache[key] = (flat, weights)
        return flat, weights

    def __call__(self, out: torch.Tensor, keys: Sequence[Tuple[int, int, int, int]]) -> torch.Tensor:
        """``out`` (B, 2, o, o) of the rotations in ``keys`` ((p, k, row, col) each) -> Q (B,)."""
        values = []
        for b, (p, k, row, col) in enumerate(keys):
            flat, w = self.terms(k, row, col)
            plane = out[b, int(p)].reshape(-1)
            if flat.size == 0:
                values.append(plane.sum() * 0.0)  # pixel outside every valid sample: Q is 0
                continue
            values.append((plane[torch.from_numpy(flat)] * torch.from_numpy(w)).sum())
        return torch.stack(values)


def huber_loss(q: torch.Tensor, target: torch.Tensor, beta: float = 1.0) -> torch.Tensor:
    """Sum of the Huber (smooth L1) losses of the executed pixels (VPG: SmoothL1Loss, summed)."""
    return F.smooth_l1_loss(q, target, reduction="sum", beta=beta)
