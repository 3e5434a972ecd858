"""Network output -> Q maps -> action (docs/design.md §2.6-2.7). Torch-free, Python 3.8 compatible.

The network returns ``(K, 2, o, o)`` coarse maps (o = 20) of the K rotated inputs. Each is
rotated back (VPG's ``affine_grid`` matrix, nearest, zeros outside), upsampled bilinearly by
``P / o`` and cropped to the heightmap: ``Q (2, K, H, W)``. The action is the argmax over
(primitive, rotation, row, col); if it repeats the previous executed action, the second best.

The argmax does not need the full 1.6M-value volume: between two coarse samples the bilinear
interpolant is linear, so its maximum over the output pixels sits on the first or last pixel of
each coarse interval (``geometry.candidate_rows``). Evaluating Q on those rows and columns only
gives the exact argmax for a fraction of the work; the full maps are computed on demand.
"""

from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import numpy as np

from ..errors import EdgeqError
from .action import Action
from .geometry import (
    affine_after,
    bilinear_matrix,
    candidate_rows,
    cv_remap_map,
    nearest_map,
    rotation_angles,
)
from .spec import ModelSpec


class Postprocessor:
    """Decodes network output into Q maps and an :class:`Action` for one spec."""

    def __init__(self, spec: ModelSpec, position: str = "object") -> None:
        from .target import check_position_rule

        self.spec = spec
        self.position = check_position_rule(position)  # where an action goes: edgeq's rule or VPG's
        self.K = spec.num_rotations
        self.o = spec.output_size
        h, w = spec.heightmap_size
        P = spec.pad_size
        top, left = (P - h) // 2, (P - w) // 2
        a = bilinear_matrix(self.o, P, spec.align_corners)
        self.Ay = np.ascontiguousarray(a[top : top + h]).astype(np.float32)  # (H, o)
        self.Ax = np.ascontiguousarray(a[left : left + w]).astype(np.float32)  # (W, o)
        self.rows = candidate_rows(self.Ay)
        self.cols = candidate_rows(self.Ax)
        self.Ay_c = np.ascontiguousarray(self.Ay[self.rows])
        self.AxT_c = np.ascontiguousarray(self.Ax[self.cols].T)
        self.maps = [
            cv_remap_map(*nearest_map(affine_after(t), self.o, spec.align_corners), self.o)
            for t in rotation_angles(self.K)
        ]
        self._gather = _unrotate_index(self.maps, self.o)
        self._src = np.zeros(
            (2, self.K * self.o * self.o + 1), dtype=np.float32
        )  # last slot: the zero outside

    @property
    def output_shape(self) -> Tuple[int, int, int, int]:
        return (self.K, 2, self.o, self.o)

    def unrotate(self, net_out: np.ndarray) -> np.ndarray:
        """``(K, 2, o, o)`` network output -> ``(2, K, o, o)`` coarse maps in the heightmap frame.

        One gather with an index table made from the K nearest maps (the same values a
        ``cv2.remap`` per rotation gives, zeros outside), instead of K remaps and transposes.
        """
        if net_out.shape != self.output_shape:
            raise EdgeqError(f"network output shape {net_out.shape} != expected {self.output_shape}")
        src = self._src
        src[:, :-1].reshape(2, self.K, self.o * self.o)[...] = net_out.reshape(self.K, 2, -1).transpose(
            1, 0, 2
        )
        out = np.empty((2, self.K, self.o, self.o), dtype=np.float32)
        np.take(src, self._gather, axis=1, out=out.reshape(2, -1))
        return out

    def full_q(self, coarse: np.ndarray) -> np.ndarray:
        """``(2, K, o, o)`` coarse maps -> ``(2, K, H, W)`` Q maps (upsample + crop)."""
        # Two plain 2-D products (numpy's stacked matmul is far slower for many small maps).
        p, k, o, _ = coarse.shape
        h, w = self.Ay.shape[0], self.Ax.shape[0]
        cols = coarse.reshape(p * k * o, o).astype(np.float32, copy=False) @ self.Ax.T  # (p*k*o, W)
        cols = cols.reshape(p * k, o, w).transpose(0, 2, 1).reshape(p * k * w, o)
        q = (cols @ self.Ay.T).reshape(p * k, w, h).transpose(0, 2, 1)
        return np.ascontiguousarray(q).reshape(p, k, h, w)

    def candidates(self, coarse: np.ndarray) -> np.ndarray:
        """``(2, k, nr, nc)``: the upsampled Q on the candidate rows and columns, where every
        slice's maximum over the heightmap lies (see the module docstring)."""
        return np.matmul(np.matmul(self.Ay_c, coarse), self.AxT_c)

    def best(
        self,
        coarse: np.ndarray,
        exclude: Optional[Tuple[int, int, int, int]] = None,
        rotations: Optional[Sequence[int]] = None,
    ) -> Tuple[Tuple[int, int, int, int], float]:
        """Argmax ``(p, k, row, col)`` of the full Q volume and its value, optionally excluding one
        index; ``rotations``: consider only these rotations (the float-re-scored ones)."""
        if rotations is not None:
            sel = np.asarray(rotations, dtype=np.intp)
            if sel.size == 0:
                raise EdgeqError("best() needs at least one rotation")
            sub_exclude = None
            if exclude is not None and int(exclude[1]) in set(sel.tolist()):
                sub_exclude = (
                    exclude[0],
                    int(np.flatnonzero(sel == int(exclude[1]))[0]),
                    exclude[2],
                    exclude[3],
                )
            (p, j, r, c), value = self.best(np.ascontiguousarray(coarse[:, sel]), sub_exclude)
            return (p, int(sel[j]), r, c), value
        cand = self.candidates(coarse)  # (2, K, nr, nc)
        flat = int(np.argmax(cand))
        p, k, i, j = np.unravel_index(flat, cand.shape)
        key = (int(p), int(k), int(self.rows[i]), int(self.cols[j]))
        value = float(cand[p, k, i, j])
        if exclude is None or key != tuple(exclude):
            return key, value
        # Second best: best of the other (p, k) slices, or the same slice without that pixel.
        p0, k0, r0, c0 = key
        cand[p0, k0] = -np.inf
        flat = int(np.argmax(cand))
        p, k, i, j = np.unravel_index(flat, cand.shape)
        other_key, other_val = (int(p), int(k), int(self.rows[i]), int(self.cols[j])), float(cand[p, k, i, j])
        sl = self.Ay @ coarse[p0, k0] @ self.Ax.T
        sl[r0, c0] = -np.inf
        r, c = np.unravel_index(int(np.argmax(sl)), sl.shape)
        same_val = float(sl[r, c])
        if same_val > other_val:
            return (p0, k0, int(r), int(c)), same_val
        return other_key, other_val

    def action(self, key: Tuple[int, int, int, int], q: float, depth: np.ndarray) -> Action:
        """Build the Action for index ``(p, k, row, col)``; its position by :attr:`position`'s rule
        (``object``: :func:`edgeq.runtime.target.action_position`; ``vpg``: VPG's primitive_position)."""
        from .target import coarse_spacing, position_by_rule

        p, k, row, col = key
        s = self.spec
        x, y, z = position_by_rule(
            self.position,
            s.primitives[p],
            row,
            col,
            k * 360.0 / self.K,
            depth,
            s.workspace,
            s.resolution,
            coarse_spacing(s.pad_size, self.o, s.align_corners),
        )
        return Action(
            primitive=s.primitives[p],
            rotation=k,
            angle_deg=k * 360.0 / self.K,
            pixel=(row, col),
            q=q,
            position=(float(x), float(y), z),
        )

    def decide(
        self, net_out: np.ndarray, depth: np.ndarray, previous: Optional[Action] = None
    ) -> Tuple[Action, np.ndarray]:
        """Network output -> (action, coarse maps ``(2, K, o, o)``); second best if it repeats
        ``previous``."""
        coarse = self.unrotate(net_out)
        exclude = previous.key() if previous is not None else None
        key, q = self.best(coarse, exclude)
        return self.action(key, q, depth), coarse


def _unrotate_index(maps: List[np.ndarray], o: int) -> np.ndarray:
    """Flat source index into ``(K*o*o + 1)`` of every coarse output cell; ``K*o*o`` = outside (0)."""
    K = len(maps)
    idx = np.empty((K, o, o), dtype=np.intp)
    for k, m in enumerate(maps):
        col, row = m[..., 0].astype(np.intp), m[..., 1].astype(np.intp)
        inside = (col >= 0) & (col < o) & (row >= 0) & (row < o)
        idx[k] = np.where(inside, k * o * o + row * o + col, K * o * o)
    return idx.reshape(-1)
