"""Cell re-scoring: the float Q of a block of ``m x m`` output cells from a crop of the rotated
input (docs/design.md §6.5): the crop's origin on the network's stride grid, every conv with
padding 0 and the activations feeding a padded conv multiplied by a 0/1 mask of what lies inside
that layer's full map. The graph that does this (``X.cells.onnx``) is made from the float twin by
:mod:`edgeq.quant.cells_graph`, its layer geometry in the ``edgeq.cells`` metadata; this module
reads that geometry, builds crops and masks, and covers the cells a step needs with windows
(numpy only). Torch-free, Python 3.8.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from ...errors import EdgeqError
from ..records import array, check_record, declared, encode, integer, obj, record

#: The largest block side a cells graph may take (a 20 x 20 map is covered by one block of 20).
MAX_BLOCK = 64
MAX_LAYERS = 256
MAX_SIDE = 4096


SMALL = integer(1, 64)
CHANNELS = integer(1, 1 << 16)


@dataclass(frozen=True)
class ConvGeometry:
    """One conv of the chain: kernel, stride, padding (the same on all four sides), dilation,
    the side of its full input map, channels in/out and groups (for the MAC count); its input is
    masked in the cells graph when it pads."""

    kernel: int = declared(SMALL)
    stride: int = declared(SMALL)
    pad: int = declared(integer(0, 64))
    dilation: int = declared(SMALL)
    in_size: int = declared(integer(1, MAX_SIDE))
    c_in: int = declared(CHANNELS)
    c_out: int = declared(CHANNELS)
    groups: int = declared(CHANNELS, default=1)

    @property
    def out_size(self) -> int:
        return (self.in_size + 2 * self.pad - self.dilation * (self.kernel - 1) - 1) // self.stride + 1

    @property
    def masked(self) -> bool:
        return self.pad > 0

    @property
    def macs_per_pixel(self) -> int:
        return self.c_in * self.c_out // self.groups * self.kernel * self.kernel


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
            "layers": [encode(g) for g in self.layers],
        }

    @classmethod
    def from_dict(cls, entry: Any, where: str) -> CellGeometry:
        """The ``edgeq.cells`` metadata of a cells graph (untrusted), checked field by field."""
        meta = check_record(entry, METADATA, f"'{where}' edgeq.cells")
        geo = cls(tuple(meta["layers"]), meta["block"])
        for name in ("crop", "field", "stride"):
            if name in meta and meta[name] != getattr(geo, name):
                raise EdgeqError(
                    f"'{where}' edgeq.cells: '{name}' is {meta[name]}; expected {getattr(geo, name)}, "
                    "as its layers give"
                )
        return geo


#: The ``edgeq.cells`` metadata of a cells graph (crop, field and stride follow from the layers
#: and are checked against them on reading).
METADATA = obj(
    {
        "format": integer(1, 1),
        "block": integer(1, MAX_BLOCK),
        "crop": integer(1, 1 << 20),
        "field": integer(1, 1 << 20),
        "stride": integer(1, 1 << 20),
        "layers": array(record(ConvGeometry), MAX_LAYERS, min_len=1),
    },
    optional=("field", "stride"),
)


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
        starts = np.array([g.origins(i0) for i0 in range(self.o - self.block + 1)], dtype=np.intp)
        self.input_origin = starts[:, 0]  # the input crop's origin for a block at output row i0
        # per masked conv, 0/1 over its input crop for a block at output row (or column) i0, in the
        # shapes the graph takes them: (n_origin, 1, side, 1) and (n_origin, 1, 1, side)
        self._mask_feeds = []
        for li in self.masked:
            idx = starts[:, li, None] + np.arange(self.sides[li])
            tab = ((idx >= 0) & (idx < g.layers[li].in_size)).astype(np.float32)
            self._mask_feeds.append(
                (
                    f"mask{li}_rows",
                    tab[:, None, :, None].copy(),
                    f"mask{li}_cols",
                    tab[:, None, None, :].copy(),
                )
            )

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
        (the first conv's own padding); a batch from :meth:`padded` (margin added) works too. One
        slice copy a crop: a single gather would first copy the rotations into a zero border (AMD
        Zen 3: 1.6-2.5x the time at 1-8 crops)."""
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
    """Origins of ``block x block`` windows that cover every True cell of one ``(o, o)`` map (the
    greedy cover of :func:`plan_windows`, one map)."""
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
