"""The runtime's decision volume as torch ops, so a loss can see what the argmax will see.

:class:`DecisionVolume` maps a network output ``(K, 2, o, o)`` to the Q values on the candidate
rows and columns of :class:`~edgeq.runtime.postprocess.Postprocessor` (``(2, K, nr, nc)``): the
same nearest un-rotation (the runtime's OpenCV remap maps, read as gather indices; cells from
outside the rotated frame are 0) and the same bilinear upsampling matrices restricted to the rows
and columns where the full map's maxima lie, so its argmax is the runtime's action.

:func:`margin_loss` keeps the teacher's decision on top: every candidate ``c`` of the student
must stay below the student's value at the teacher's argmax ``j`` by at least ``keep`` times the
teacher's own gap, ``relu(S_c - S_j + keep (T_j - T_c))``; the mean of the ``top`` largest
violations is the loss (0 when the student ranks like the teacher).
"""

from __future__ import annotations

import numpy as np
import torch

from ..runtime.postprocess import Postprocessor


class DecisionVolume:
    """``(K, 2, o, o)`` network output -> ``(2, K, nr, nc)`` candidate Q values (differentiable)."""

    def __init__(self, post: Postprocessor) -> None:
        k, o = post.K, post.o
        idx = np.full((k, o, o), o * o, dtype=np.int64)  # o*o: the zero cell appended below
        for r, m in enumerate(post.maps):  # m[i, j] = (source col, source row), CV_16SC2
            col, row = m[..., 0].astype(np.int64), m[..., 1].astype(np.int64)
            ok = (row >= 0) & (row < o) & (col >= 0) & (col < o)
            idx[r][ok] = row[ok] * o + col[ok]
        self.K, self.o = k, o
        self.idx = torch.from_numpy(idx.reshape(k, 1, o * o)).expand(k, 2, o * o).contiguous()
        self.ay = torch.from_numpy(post.Ay_c.copy())
        self.axt = torch.from_numpy(post.AxT_c.copy())

    def __call__(self, out: torch.Tensor) -> torch.Tensor:
        k, o = self.K, self.o
        flat = torch.cat([out.reshape(k, 2, o * o), out.new_zeros(k, 2, 1)], dim=2)
        coarse = torch.gather(flat, 2, self.idx).reshape(k, 2, o, o).transpose(0, 1)  # (2, K, o, o)
        return torch.matmul(torch.matmul(self.ay, coarse), self.axt)


def margin_loss(
    student: torch.Tensor, teacher: torch.Tensor, keep: float = 0.5, top: int = 16
) -> torch.Tensor:
    """Hinge keeping the teacher's argmax on top of the student's volume (see the module docstring)."""
    s, t = student.reshape(-1), teacher.detach().reshape(-1)
    j = int(torch.argmax(t))
    v = torch.relu(s - s[j] + keep * (t[j] - t))
    v = v * (torch.arange(v.numel()) != j).to(v.dtype)
    return torch.topk(v, min(top, v.numel())).values.mean()
