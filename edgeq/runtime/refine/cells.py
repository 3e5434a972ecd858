"""Cell re-scoring: the float twin on the few output cells that can change the decision.

A fully convolutional network without pooling or upsampling inside (the FCN family) computes
each output cell from a fixed square of its input, the cell's receptive field. So the float Q
of a block of ``m x m`` output cells can be computed from a crop of the rotated input instead
of the whole rotation:

- the crop's origin lies on the network's stride grid (cell ``i`` <- input ``stride * i - pad``),
  its side is ``field + stride * (m - 1)``;
- every conv runs with padding 0 (*valid*), and the activations that feed a padded conv are
  multiplied by a 0/1 mask that keeps what lies inside that layer's full feature map. A full
  pass pads each conv's input with zeros; the mask puts those zeros exactly where the full pass
  has them, so border cells are exact too (the input crop is zero-extended past the image, as
  the first conv's own padding is).

The graph that does this (``X.cells.onnx``) is made by the toolchain from the float twin
(:mod:`edgeq.quant.cells_graph`), with its layer geometry in the ``edgeq.cells`` metadata; this
module reads that geometry and builds crops and masks with numpy only. Torch-free, Python 3.8.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ...errors import EdgeqError

#: The largest block side a cells graph may take (a 20 x 20 map is covered by one block of 20).
MAX_BLOCK = 64
MAX_LAYERS = 256
MAX_SIDE = 4096


@dataclass(frozen=True)
class ConvGeometry:
    """One conv of the chain: kernel, stride, padding (the same on all four sides), dilation,
    the side of its full input map, channels in/out and groups (for the MAC count), and whether
    its input is masked in the cells graph (every padded conv)."""

    kernel: int
    stride: int
    pad: int
    dilation: int
    in_size: int
    c_in: int
    c_out: int
    groups: int = 1

    @property
    def out_size(self) -> int:
        return (self.in_size + 2 * self.pad - self.dilation * (self.kernel - 1) - 1) // self.stride + 1

    @property
    def masked(self) -> bool:
        return self.pad > 0

    @property
    def macs_per_pixel(self) -> int:
        return self.c_in * self.c_out // self.groups * self.kernel * self.kernel

    def to_dict(self) -> Dict[str, int]:
        return {
            "kernel": self.kernel,
            "stride": self.stride,
            "pad": self.pad,
            "dilation": self.dilation,
            "in_size": self.in_size,
            "c_in": self.c_in,
            "c_out": self.c_out,
            "groups": self.groups,
        }


def _whole(entry: Dict[str, Any], key: str, lo: int, hi: int, where: str) -> int:
    v = entry.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise EdgeqError(f"'{where}': edgeq.cells {key} {str(v)[:40]!r} is not a whole number {lo} .. {hi}")
    return v


@dataclass(frozen=True)
class CellGeometry:
    """The receptive-field geometry of a conv chain and the block size of its cells graph."""

    layers: Tuple[ConvGeometry, ...]
    block: int

    def __post_init__(self) -> None:
        if not self.layers:
            raise EdgeqError("a cells graph needs at least one conv")
        for a, b in zip(self.layers, self.layers[1:]):
            if a.out_size != b.in_size or a.c_out != b.c_in:
                raise EdgeqError(
                    f"conv chain does not fit together: a {a.out_size}-wide map of {a.c_out} channels "
                    f"feeds a conv that takes {b.in_size} x {b.c_in}"
                )
        if not 1 <= self.block <= min(MAX_BLOCK, self.output_size):
            raise EdgeqError(
                f"cells block {self.block} is not accepted; expected 1 .. {min(MAX_BLOCK, self.output_size)}"
            )

    # -- sizes --------------------------------------------------------------------------------
    @property
    def input_size(self) -> int:
        return self.layers[0].in_size

    @property
    def output_size(self) -> int:
        return self.layers[-1].out_size

    def sides(self, m: int) -> List[int]:
        """Side of each conv's input crop (index l) and of the output block (last), for m x m cells."""
        out = [m]
        for g in reversed(self.layers):
            out.append((out[-1] - 1) * g.stride + g.dilation * (g.kernel - 1) + 1)
        return out[::-1]

    def origins(self, i0: int) -> List[int]:
        """Origin (first row) of each conv's input crop, in that map's coordinates, for a block at
        output row ``i0`` (may be negative: the crop reaches past the map; the mask zeros it)."""
        out = [int(i0)]
        for g in reversed(self.layers):
            out.append(out[-1] * g.stride - g.pad)
        return out[::-1]

    @property
    def crop(self) -> int:
        """Side of the input crop of one block."""
        return self.sides(self.block)[0]

    @property
    def field(self) -> int:
        """Receptive field of one output cell, in input pixels."""
        return self.sides(1)[0]

    @property
    def stride(self) -> int:
        return int(np.prod([g.stride for g in self.layers]))

    @property
    def margin(self) -> int:
        """How far a crop can reach past the input's edge (the zero border it is cut from)."""
        lo = -self.origins(0)[0]
        hi = self.origins(self.output_size - self.block)[0] + self.crop - self.input_size
        return max(0, lo, hi)

    def block_macs(self, m: int = 0) -> int:
        """MACs of one m x m block (default: the graph's block)."""
        sides = self.sides(m or self.block)
        return int(sum(g.macs_per_pixel * sides[i + 1] ** 2 for i, g in enumerate(self.layers)))

    @property
    def rotation_macs(self) -> int:
        """MACs of one full rotation through the same convs (the float twin's per-image cost)."""
        return int(sum(g.macs_per_pixel * g.out_size**2 for g in self.layers))

    @functools.cached_property
    def block_cost(self) -> float:
        """One block as a share of one rotation's float work (the rotation-equivalent unit; worked
        out once, as every refined step asks for it)."""
        return self.block_macs() / self.rotation_macs

    # -- metadata -----------------------------------------------------------------------------
    def to_dict(self) -> Dict[str, Any]:
        return {
            "format": 1,
            "block": self.block,
            "crop": self.crop,
            "field": self.field,
            "stride": self.stride,
            "layers": [g.to_dict() for g in self.layers],
        }

    @classmethod
    def from_dict(cls, entry: Any, where: str) -> CellGeometry:
        """The ``edgeq.cells`` metadata of a cells graph, checked field by field."""
        if not isinstance(entry, dict):
            raise EdgeqError(f"'{where}': edgeq.cells is {type(entry).__name__}; expected an object")
        if entry.get("format") != 1:
            raise EdgeqError(f"'{where}': edgeq.cells format {str(entry.get('format'))[:20]!r} is not 1")
        raw = entry.get("layers")
        if not isinstance(raw, list) or not 1 <= len(raw) <= MAX_LAYERS:
            raise EdgeqError(f"'{where}': edgeq.cells layers is not a list of 1 .. {MAX_LAYERS} convs")
        layers = []
        for e in raw:
            if not isinstance(e, dict):
                raise EdgeqError(f"'{where}': edgeq.cells layer is {type(e).__name__}; expected an object")
            layers.append(
                ConvGeometry(
                    kernel=_whole(e, "kernel", 1, 64, where),
                    stride=_whole(e, "stride", 1, 64, where),
                    pad=_whole(e, "pad", 0, 64, where),
                    dilation=_whole(e, "dilation", 1, 64, where),
                    in_size=_whole(e, "in_size", 1, MAX_SIDE, where),
                    c_in=_whole(e, "c_in", 1, 1 << 16, where),
                    c_out=_whole(e, "c_out", 1, 1 << 16, where),
                    groups=_whole(e, "groups", 1, 1 << 16, where),
                )
            )
        geo = cls(tuple(layers), _whole(entry, "block", 1, MAX_BLOCK, where))
        if entry.get("crop") != geo.crop:
            raise EdgeqError(
                f"'{where}': edgeq.cells crop {str(entry.get('crop'))[:20]!r} does not follow from its "
                f"layers ({geo.crop})"
            )
        return geo


class CellPlan:
    """Crops and masks for the blocks of one model's cells graph (numpy tables, made once)."""

    def __init__(self, geometry: CellGeometry) -> None:
        self.geometry = g = geometry
        self.block = g.block
        self.o = g.output_size
        self.crop = g.crop
        self.margin = g.margin
        self.sides = g.sides(g.block)
        self.masked = [i for i, layer in enumerate(g.layers) if layer.masked]
        n_origin = self.o - self.block + 1
        # masks[l][i0] = (side_l,) 0/1 for a block at output row (or column) i0
        self.masks: List[np.ndarray] = []
        for li in self.masked:
            layer = g.layers[li]
            tab = np.zeros((n_origin, self.sides[li]), dtype=np.float32)
            for i0 in range(n_origin):
                o = g.origins(i0)[li]
                idx = np.arange(o, o + self.sides[li])
                tab[i0] = (idx >= 0) & (idx < layer.in_size)
            self.masks.append(tab)
        self.input_origin = np.array([g.origins(i0)[0] for i0 in range(n_origin)], dtype=np.intp)
        # the same tables in the shapes the graph takes them: (n_origin, 1, side, 1) and (.., 1, side)
        self._mask_feeds = [
            (f"mask{li}_rows", tab[:, None, :, None].copy(), f"mask{li}_cols", tab[:, None, None, :].copy())
            for li, tab in zip(self.masked, self.masks)
        ]

    def input_names(self) -> List[str]:
        """The cells graph's inputs, in order: the crops, then a row and a column mask per masked conv."""
        names = ["crops"]
        for li in self.masked:
            names += [f"mask{li}_rows", f"mask{li}_cols"]
        return names

    def padded(self, batch: np.ndarray) -> np.ndarray:
        """``(K, C, R, R)`` rotated inputs with a zero border wide enough for every crop."""
        m = self.margin
        if m == 0:
            return batch
        k, c, r, _ = batch.shape
        out = np.zeros((k, c, r + 2 * m, r + 2 * m), dtype=np.float32)
        out[:, :, m : m + r, m : m + r] = batch
        return out

    def feeds(self, batch: np.ndarray, windows: np.ndarray) -> Dict[str, np.ndarray]:
        """Inputs of the cells graph for ``windows`` = ``(n, 3)`` rows of (rotation, i0, j0): each
        crop cut from the ``(K, C, R, R)`` rotated inputs, zero where it reaches past the image
        (the first conv's own padding); a batch from :meth:`padded` (margin added) works too.

        Origins and clipped extents of all crops are one array expression; the crops are then one
        slice copy each: a single gather over all of them would first need the rotations copied
        into a zero border (AMD Zen 3: 1.6-2.5x the time of the slice copies at 1-8 crops)."""
        n = len(windows)
        c, side = batch.shape[1], batch.shape[2]
        off = (side - self.geometry.input_size) // 2  # 0, or the margin of a padded batch
        s = self.crop
        y, x = self.input_origin[windows[:, 1]] + off, self.input_origin[windows[:, 2]] + off
        y0, x0 = np.maximum(y, 0), np.maximum(x, 0)
        y1, x1 = np.minimum(y + s, side), np.minimum(x + s, side)
        fits = (y1 > y0) & (x1 > x0)
        crops = np.zeros((n, c, s, s), dtype=np.float32)
        f = np.flatnonzero(fits)
        boxes = np.stack([f, windows[f, 0], y0[f], y1[f], x0[f], x1[f], y[f], x[f]], axis=1)
        for w, k, a0, a1, b0, b1, dy, dx in boxes.tolist():
            crops[w, :, a0 - dy : a1 - dy, b0 - dx : b1 - dx] = batch[k, :, a0:a1, b0:b1]
        out = {"crops": crops}
        i, j = windows[:, 1], windows[:, 2]
        for rows_name, rows, cols_name, cols in self._mask_feeds:
            out[rows_name] = rows.take(i, axis=0)
            out[cols_name] = cols.take(j, axis=0)
        return out

    def scatter(self, net: np.ndarray, exact: np.ndarray, windows: np.ndarray, q: np.ndarray) -> None:
        """Write the cells graph's ``(n, 2, m, m)`` output into ``net`` ``(K, 2, o, o)`` and mark
        those cells in ``exact`` ``(K, o, o)``."""
        b = self.block
        for (k, i0, j0), block in zip(windows, q):
            net[k, :, i0 : i0 + b, j0 : j0 + b] = block
            exact[k, i0 : i0 + b, j0 : j0 + b] = True


@functools.lru_cache(maxsize=8)
def _cover_tables(o: int, block: int) -> Tuple[np.ndarray, np.ndarray]:
    """For ``(o, o)`` maps flattened row-major: ``band[i]``, the cells of rows ``i .. i + block - 1``,
    and ``outside[i0, j0]``, the cells outside the window at (i0, j0)."""
    span = np.arange(o)
    rows = (span[:, None] <= span[None, :]) & (span[None, :] < span[:, None] + block)  # [first row, row]
    band = np.repeat(rows, o, axis=1)  # (o, o * o)
    hi = o - block
    inside = rows[: hi + 1, None, :, None] & rows[None, : hi + 1, None, :]  # (i0, j0, row, col)
    outside = ~inside.reshape(hi + 1, hi + 1, o * o)
    band.setflags(write=False)
    outside.setflags(write=False)
    return band, outside


def _greedy(needed: np.ndarray, block: int, most: Optional[int]) -> Tuple[np.ndarray, np.ndarray]:
    """The row-major greedy cover of every ``(o, o)`` map of ``needed`` ``(R, o, o)`` at once:
    ``(n, 3)`` (map, i0, j0) rows, map by map in the order each map's windows were placed, and the
    windows per map ``(R,)``. ``most``: stop covering a map once it has that many windows.

    Each round places one window in every map with cells left: its first uncovered cell (row-major)
    gives the top row, the leftmost uncovered column of rows ``i .. i + block - 1`` the first column,
    both clamped inside the map; the window's cells are then covered. A map needs as many rounds
    as it gets windows, so the rounds are the most windows of any map, not their sum."""
    r, o = needed.shape[0], needed.shape[1]
    band, outside = _cover_tables(o, block)
    hi = o - block
    flat = needed.reshape(r, o * o)
    todo = np.flatnonzero(flat.any(axis=1))
    left = flat[todo].astype(bool)  # the maps still being covered, one row each (a copy)
    count = np.zeros(r, dtype=np.intp)
    found: List[Tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    while len(todo):
        i = np.argmax(left, axis=1) // o  # row of the first uncovered cell
        j = np.argmax((left & band[i]).reshape(len(todo), o, o).any(axis=1), axis=1)
        i0, j0 = np.minimum(i, hi), np.minimum(j, hi)
        left &= outside[i0, j0]
        found.append((todo, i0, j0))
        count[todo] += 1
        keep = left.any(axis=1)
        if most is not None:
            keep &= count[todo] < most
        todo, left = todo[keep], left[keep]
    if not found:
        return np.zeros((0, 3), dtype=np.intp), count
    rows = np.concatenate([np.stack(f, axis=1) for f in found])
    placed = np.concatenate([np.full(len(f[0]), n) for n, f in enumerate(found)])
    return rows[np.lexsort((placed, rows[:, 0]))].astype(np.intp), count  # by map, then as placed


def cover(needed: np.ndarray, block: int) -> List[Tuple[int, int]]:
    """Origins of ``block x block`` windows that cover every True cell of one ``(o, o)`` map.

    Greedy, row-major: the first uncovered cell becomes the top row of a window whose columns
    start at the leftmost uncovered cell of that row band, clamped inside the map; then everything
    the window covers is marked. Deterministic; on the few small clusters a decision step has,
    near the minimum."""
    rows, _ = _greedy(needed[None], block, None)
    return [(int(i), int(j)) for _, i, j in rows]


def _most_windows(block_cost: float) -> Optional[int]:
    """The fewest windows that cost at least one rotation (``n * block_cost >= 1``, the plan's own
    float test); None when no count does (a cost of 0)."""
    if not block_cost > 0:
        return None
    n = max(1, int(math.floor(1.0 / block_cost)))
    while n > 1 and (n - 1) * block_cost >= 1.0:
        n -= 1
    while n * block_cost < 1.0:
        n += 1
    return n


def plan_windows(needed: np.ndarray, block: int, block_cost: float) -> Tuple[np.ndarray, List[int]]:
    """Windows for ``needed`` ``(K, o, o)`` cells: ``(n, 3)`` (rotation, i0, j0) rows, rotation by
    rotation, and the rotations cheaper to re-score whole (their windows would cost at least one
    rotation: covering such a rotation stops at that many windows)."""
    most = _most_windows(block_cost)
    rows, count = _greedy(needed, block, most)
    whole = count >= most if most is not None else np.zeros(len(count), dtype=bool)
    return rows[~whole[rows[:, 0]]], [int(k) for k in np.flatnonzero(whole)]


def group_supports(a: np.ndarray) -> List[Tuple[int, ...]]:
    """The distinct supports (coarse indices with nonzero weight) of an upsampling matrix's rows:
    every output pixel row is a convex combination of the coarse rows of one of these groups."""
    seen: Dict[Tuple[int, ...], None] = {}
    for row in a:
        seen[tuple(int(i) for i in np.flatnonzero(row))] = None
    return list(seen)


def support_matrix(groups: Sequence[Tuple[int, ...]], o: int) -> np.ndarray:
    """``(G, o)`` 0/1: which coarse indices each group uses."""
    out = np.zeros((len(groups), o), dtype=bool)
    for g, idx in enumerate(groups):
        out[g, list(idx)] = True
    return out


def rotation_equivalents(n_windows: int, n_whole: int, block_cost: float) -> float:
    """Float work of one step in units of one rotation's float pass."""
    return float(n_windows) * block_cost + float(n_whole)


def check_finite(q: np.ndarray, what: str) -> None:
    if not np.isfinite(q).all():
        raise EdgeqError(
            f"{what} returned {int(q.size - np.isfinite(q).sum())} non-finite Q value(s) (NaN/inf)"
        )


__all__ = [
    "CellGeometry",
    "CellPlan",
    "ConvGeometry",
    "cover",
    "plan_windows",
    "rotation_equivalents",
    "group_supports",
    "support_matrix",
]
