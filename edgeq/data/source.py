"""The heightmap source abstraction: an indexable, rewindable set of RGB-D heightmaps.

Calibration, the decision-fidelity comparison and anything else that needs "N heightmaps drawn
at random" takes a :class:`HeightmapSource`: a VPG log folder, a folder of ``.npz`` files
(:mod:`edgeq.data.readers`) or synthetic tabletops (:mod:`edgeq.data.synth`). Items are read
on demand by index, so a source can be walked any number of times in any order (calibration
readers rewind by starting over), and the random draw is a pure function of the seed.
Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

from typing import Iterator, List, Optional, Sequence, Tuple

import numpy as np

from ..errors import EdgeqError

Heightmap = Tuple[np.ndarray, np.ndarray]  # color uint8 (H, W, 3) RGB, depth float32 (H, W) metres


class HeightmapSource:
    """Base class: ``len(source)`` heightmaps, ``source[i]`` -> validated ``(color, depth)``.

    Subclasses implement :meth:`_load` and :meth:`name_of`, and set :attr:`description` (one
    line naming where the data comes from, stored in calibrated models' metadata).
    """

    description = "heightmaps"

    def __len__(self) -> int:
        raise NotImplementedError

    def _load(self, index: int) -> Heightmap:
        raise NotImplementedError

    def name_of(self, index: int) -> str:
        """Where item ``index`` comes from (a file name), for error messages."""
        return f"{self.description}[{index}]"

    def __getitem__(self, index: int) -> Heightmap:
        n = len(self)
        if not isinstance(index, (int, np.integer)) or not -n <= int(index) < n:
            raise EdgeqError(
                f"heightmap index {index!r} is out of range for {self.description} ({n} heightmaps)"
            )
        index = int(index) % n
        color, depth = self._load(index)
        return check_pair(color, depth, self.name_of(index))

    def __iter__(self) -> Iterator[Heightmap]:
        for i in range(len(self)):
            yield self[i]

    def check(self, index: int, size: Tuple[int, int]) -> Heightmap:
        """Item ``index``, refused with the file's name unless it is ``size`` (rows, cols)."""
        color, depth = self[index]
        if color.shape[:2] != tuple(size):
            h, w = color.shape[:2]
            raise EdgeqError(
                f"'{self.name_of(index)}': heightmap is {h}x{w}, but the model expects "
                f"{size[0]}x{size[1]} (all heightmaps must match the model's heightmap_size)"
            )
        return color, depth

    # -- random draws ----------------------------------------------------------------------
    def draw(self, n: int, seed: int, exclude: Optional[Sequence[int]] = None) -> List[int]:
        """``n`` distinct indices drawn at random with ``seed``, none of them in ``exclude``."""
        pool = np.setdiff1d(np.arange(len(self)), np.asarray(list(exclude or []), dtype=np.int64))
        if n > len(pool):
            raise EdgeqError(
                f"asked for {n} heightmaps but {self.description} has only {len(pool)}"
                + (f" (of {len(self)}, the rest set aside)" if exclude else "")
            )
        rng = np.random.default_rng(seed)
        return [int(i) for i in rng.choice(pool, size=n, replace=False)]

    def split(self, n: int, n_heldout: int, seed: int) -> Tuple[List[int], List[int]]:
        """Disjoint random (calibration, held-out) index lists; held-out gets what is left, up to
        ``n_heldout``."""
        if n < 1:
            raise EdgeqError(f"number of heightmaps {n} must be >= 1")
        first = self.draw(n, seed)
        left = len(self) - n
        second = self.draw(min(max(n_heldout, 0), left), seed + 1, exclude=first) if left > 0 else []
        return first, second


class Subset(HeightmapSource):
    """A view of some items of another source, in a fixed order."""

    def __init__(self, source: HeightmapSource, indices: Sequence[int]) -> None:
        self.source = source
        self.indices = [int(i) for i in indices]
        self.description = source.description

    def __len__(self) -> int:
        return len(self.indices)

    def _load(self, index: int) -> Heightmap:
        return self.source[self.indices[index]]

    def name_of(self, index: int) -> str:
        return self.source.name_of(self.indices[index])


def check_pair(color: object, depth: object, where: str) -> Heightmap:
    """Validate one heightmap pair read from ``where``: uint8 RGB (H, W, 3) and float (H, W) metres."""
    if not isinstance(color, np.ndarray) or color.dtype != np.uint8 or color.ndim != 3 or color.shape[2] != 3:
        got = f"{color.dtype} {color.shape}" if isinstance(color, np.ndarray) else type(color).__name__
        raise EdgeqError(f"'{where}': color is {got}; expected uint8 (H, W, 3) RGB")
    if not isinstance(depth, np.ndarray) or not np.issubdtype(depth.dtype, np.floating) or depth.ndim != 2:
        got = f"{depth.dtype} {depth.shape}" if isinstance(depth, np.ndarray) else type(depth).__name__
        raise EdgeqError(f"'{where}': depth is {got}; expected float (H, W) metres")
    if depth.shape != color.shape[:2]:
        raise EdgeqError(f"'{where}': color {color.shape[:2]} and depth {depth.shape} differ in size")
    if np.isinf(depth).any():
        raise EdgeqError(f"'{where}': depth has infinite values; expected finite metres")
    return color, depth.astype(np.float32, copy=False)
