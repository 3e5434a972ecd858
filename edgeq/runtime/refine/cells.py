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

from dataclasses import dataclass
from typing import Any, Dict, List, Sequence, Tuple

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

    @property
    def block_cost(self) -> float:
        """One block as a share of one rotation's float work (the rotation-equivalent unit)."""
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
        (the first conv's own padding); a batch from :meth:`padded` (margin added) works too."""
        n = len(windows)
        c, side = batch.shape[1], batch.shape[2]
        off = (side - self.geometry.input_size) // 2  # 0, or the margin of a padded batch
        s = self.crop
        crops = np.zeros((n, c, s, s), dtype=np.float32)
        for w, (k, i0, j0) in enumerate(windows):
            y, x = int(self.input_origin[i0]) + off, int(self.input_origin[j0]) + off
            y0, x0, y1, x1 = max(y, 0), max(x, 0), min(y + s, side), min(x + s, side)
            if y1 > y0 and x1 > x0:
                crops[w, :, y0 - y : y1 - y, x0 - x : x1 - x] = batch[k, :, y0:y1, x0:x1]
        out = {"crops": crops}
        for li, tab in zip(self.masked, self.masks):
            out[f"mask{li}_rows"] = tab[windows[:, 1]][:, None, :, None]
            out[f"mask{li}_cols"] = tab[windows[:, 2]][:, None, None, :]
        return out

    def scatter(self, net: np.ndarray, exact: np.ndarray, windows: np.ndarray, q: np.ndarray) -> None:
        """Write the cells graph's ``(n, 2, m, m)`` output into ``net`` ``(K, 2, o, o)`` and mark
        those cells in ``exact`` ``(K, o, o)``."""
        b = self.block
        for (k, i0, j0), block in zip(windows, q):
            net[k, :, i0 : i0 + b, j0 : j0 + b] = block
            exact[k, i0 : i0 + b, j0 : j0 + b] = True


def cover(needed: np.ndarray, block: int) -> List[Tuple[int, int]]:
    """Origins of ``block x block`` windows that cover every True cell of one ``(o, o)`` map.

    Greedy, row-major: the first uncovered cell becomes the top row of a window whose columns
    start at that cell, clamped inside the map; then everything the window covers is marked.
    Deterministic; on the few small clusters a decision step has, near the minimum."""
    o = needed.shape[0]
    left = needed.copy()
    out: List[Tuple[int, int]] = []
    hi = o - block
    while left.any():
        i, j = np.unravel_index(int(np.argmax(left)), left.shape)
        cols = np.flatnonzero(left[i : i + block].any(axis=0))
        j = int(min(j, cols.min()))
        i0, j0 = min(int(i), hi), min(j, hi)
        out.append((i0, j0))
        left[i0 : i0 + block, j0 : j0 + block] = False
    return out


def plan_windows(needed: np.ndarray, block: int, block_cost: float) -> Tuple[np.ndarray, List[int]]:
    """Windows for ``needed`` ``(K, o, o)`` cells: ``(n, 3)`` (rotation, i0, j0) rows, and the
    rotations cheaper to re-score whole (their windows would cost at least one rotation)."""
    rows: List[Tuple[int, int, int]] = []
    whole: List[int] = []
    for k in range(needed.shape[0]):
        if not needed[k].any():
            continue
        wins = cover(needed[k], block)
        if len(wins) * block_cost >= 1.0:
            whole.append(k)
        else:
            rows += [(k, i, j) for i, j in wins]
    return np.asarray(rows, dtype=np.intp).reshape(-1, 3), whole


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
