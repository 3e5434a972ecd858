"""Heightmap -> network input batch: normalise, pad, resample, 16 rotations (docs/design.md §2.2-2.4).

One implementation serves inference (``edgeq.Runtime``), calibration and training, so the network
always sees exactly the same inputs. Torch-free, Python 3.8 compatible.

Conventions (pinned by tests against VPG's torch code):
- colour ``(c/255 - mean) / std`` per channel, depth ``(d - depth_mean) / depth_std``;
- padding to the diagonal size ``P`` is filled with the normalised value of a raw 0 (black,
  empty table), as VPG padded the raw heightmaps with zeros before normalising;
- resampling ``P -> R``: nearest when enlarging (VPG's ``zoom(order=0)``), block average
  (``INTER_AREA``) when shrinking;
- rotation ``k`` samples with VPG's ``affine_grid`` matrix for ``theta = k * 360 / K`` degrees,
  nearest neighbour, zero (normalised) outside the image;
- depth: NaN -> 0 and negatives -> 0 (VPG's get_heightmap rules for missing / below-table
  points); infinite values are refused.
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Tuple

import cv2
import numpy as np

from ..errors import EdgeqError
from .bounds import depth_range_error, max_heightmap_depth
from .geometry import affine_before, cv_remap_map, nearest_map, rotation_angles
from .spec import ModelSpec


def check_heightmap(
    color: object, depth: object, size: Tuple[int, int], workspace: Any = None
) -> Tuple[np.ndarray, np.ndarray]:
    """Validate a heightmap pair; returns (uint8 HxWx3, float32 HxW) with VPG's depth cleanup.

    NaN and cells a ``numpy.ma`` mask hides read as 0 (empty); with ``workspace``, a depth max
    beyond :func:`~.bounds.max_heightmap_depth` is refused (checked on the values as given, so a
    float64 1e300 is named as it is, never cast to float32 first)."""
    h, w = size
    if not isinstance(color, np.ndarray):
        raise EdgeqError(f"color must be a numpy array, got {type(color).__name__}")
    if not isinstance(depth, np.ndarray):
        raise EdgeqError(f"depth must be a numpy array, got {type(depth).__name__}")
    if np.ma.isMaskedArray(color):
        raise EdgeqError("color is a numpy masked array; expected a plain uint8 RGB (H, W, 3) array")
    if color.dtype != np.uint8:
        raise EdgeqError(f"color dtype {color.dtype} is not accepted; expected uint8 RGB (H, W, 3)")
    if color.shape != (h, w, 3):
        raise EdgeqError(
            f"color shape {color.shape} does not match the model's heightmap; expected ({h}, "
            f"{w}, 3) uint8 RGB"
        )
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.shape != (h, w):
        raise EdgeqError(
            f"depth shape {depth.shape} does not match the model's heightmap; expected ({h}, "
            f"{w}) float metres"
        )
    if not np.issubdtype(depth.dtype, np.floating):
        raise EdgeqError(
            f"depth dtype {depth.dtype} is not accepted; expected float32/float64 metres above the table"
        )
    if np.ma.isMaskedArray(depth):  # a hidden cell is empty, as NaN is
        depth = np.ma.filled(depth, np.nan)
    if np.isinf(depth).any():
        n = int(np.isinf(depth).sum())
        raise EdgeqError(
            f"depth has {n} infinite value(s); expected finite metres (NaN is read as 0 = empty)"
        )
    if workspace is not None:
        seen = ~np.isnan(depth)
        top = float(depth[seen].max()) if seen.any() else 0.0
        if top > max_heightmap_depth(workspace):
            raise EdgeqError(depth_range_error(top, workspace))
    depth = depth.astype(np.float32, copy=False)
    if np.isnan(depth).any() or (depth < 0).any():
        depth = np.nan_to_num(depth, nan=0.0)
        depth = np.maximum(depth, 0.0)
    return color, depth


class Preprocessor:
    """Turns one heightmap into the ``(K, 4, R, R)`` float32 batch of its K rotations.

    The fast path (measured, docs/design.md §2 conventions unchanged, bit-identical to a remap per
    plane): the normalised image lives in a reused ``(4, R, R)`` buffer whose padding is filled
    once; only rotations ``k < K/4`` are resampled with their nearest maps, the others are exact
    quarter turns of those (``cv2.rotate``/``cv2.flip``, ~3x cheaper than a remap), verified
    against their own maps when the Preprocessor is built, with the few differing pixels (none for
    the zoo's specs) patched from a list.
    """

    def __init__(self, spec: ModelSpec) -> None:
        self.spec = spec
        h, w = spec.heightmap_size
        self.P = spec.pad_size
        self.R = spec.input_size
        self.K = spec.num_rotations
        self.top = (self.P - h) // 2
        self.left = (self.P - w) // 2
        mean = np.array(spec.color_mean, dtype=np.float32)
        std = np.array(spec.color_std, dtype=np.float32)
        # x_norm = x * scale + offset, per channel (colour on 0..255, depth in metres)
        self.scale = np.concatenate([1.0 / (255.0 * std), [1.0 / spec.depth_std]]).astype(np.float32)
        self.offset = np.concatenate([-mean / std, [-spec.depth_mean / spec.depth_std]]).astype(np.float32)
        self.angles = rotation_angles(spec.num_rotations)
        # Shrinking by an integer factor that divides the padding: average the unpadded
        # heightmap directly (averaging commutes with the affine normalisation).
        f = self.P // self.R if self.R < self.P and self.P % self.R == 0 else 0
        self._factor = f if f and all(v % f == 0 for v in (self.top, self.left, h, w)) else 0
        self._raw = np.empty((h, w, 4), dtype=np.float32)
        self._planes = np.empty((4, self.R, self.R), dtype=np.float32)
        self._planes[...] = self.offset[:, None, None]  # the padding: normalised raw 0, never rewritten
        self._maps = self._rotation_maps()
        self._plan = _rotation_plan(self._maps, self.R)
        self._groups = _groups(self._plan)

    def _rotation_maps(self) -> List[np.ndarray]:
        """K OpenCV CV_16SC2 ``(R, R)`` maps, one per rotation, shared by the 4 planes.

        One small map per rotation stays in cache while the 4 planes are resampled with it,
        which measured ~1.5 ms for the K*4 planes at R = 160 against ~2.6 ms for a single
        ``cv2.remap`` over a stacked ``(K*4*R, R)`` map (6.5 MB of map to read).
        """
        R = self.R
        return [
            cv_remap_map(*nearest_map(affine_before(t), R, self.spec.align_corners), R) for t in self.angles
        ]

    @property
    def batch_shape(self) -> Tuple[int, int, int, int]:
        return (self.K, 4, self.R, self.R)

    def planes(self, color: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Normalised, padded and resampled ``(4, R, R)`` float32 planes (a reused buffer).

        The buffer is overwritten by the next call; copy it to keep it.
        """
        f = self._factor
        planes = self._planes
        if f:  # block average of the heightmap only; the padding stays as filled in __init__
            h, w = self.spec.heightmap_size
            size = (w // f, h // f)
            t, lf = self.top // f, self.left // f
            rows, cols = slice(t, t + h // f), slice(lf, lf + w // f)
            # uint8 sums are exact in float32, so colour averaged apart from depth is bit-identical
            small = cv2.resize(color.astype(np.float32), size, interpolation=cv2.INTER_AREA)
            for c in range(3):
                np.multiply(small[:, :, c], self.scale[c], out=planes[c, rows, cols])
            np.multiply(
                cv2.resize(depth, size, interpolation=cv2.INTER_AREA),
                self.scale[3],
                out=planes[3, rows, cols],
            )
            for c in range(4):
                planes[c, rows, cols] += self.offset[c]
            return planes
        planes[...] = self._padded(color, depth).transpose(2, 0, 1)
        return planes

    def _padded(self, color: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """The general path: pad the raw heightmap, resample to R, normalise; ``(R, R, 4)``."""
        h, w = self.spec.heightmap_size
        raw = self._raw
        raw[:, :, :3] = color
        raw[:, :, 3] = depth
        padded = np.zeros((self.P, self.P, 4), dtype=np.float32)
        padded[self.top : self.top + h, self.left : self.left + w] = raw
        if self.R != self.P:
            interp = cv2.INTER_NEAREST if self.R > self.P else cv2.INTER_AREA
            padded = cv2.resize(padded, (self.R, self.R), interpolation=interp)
        padded *= self.scale
        padded += self.offset
        return padded

    def normalized(self, color: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Normalised, padded and resampled ``(R, R, 4)`` image, before rotation.

        A view of :meth:`planes`' reused buffer (no copy; overwritten by the next call), which
        :meth:`rotate` recognises and reads in place.
        """
        return self.planes(color, depth).transpose(1, 2, 0)

    def __call__(self, color: np.ndarray, depth: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        """Validated heightmap -> ``(K, 4, R, R)`` float32 network input (rotation k at index k)."""
        color, depth = check_heightmap(color, depth, self.spec.heightmap_size, self.spec.workspace)
        return self.rotate_planes(self.planes(color, depth), out)

    def rotate(self, image: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        """All K rotations of a normalised ``(R, R, 4)`` image, as ``(K, 4, R, R)`` float32."""
        return self.rotate_planes(np.ascontiguousarray(image.transpose(2, 0, 1), dtype=np.float32), out)

    def rotate_planes(self, planes: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        """All K rotations of C-contiguous ``(4, R, R)`` planes, as ``(K, 4, R, R)`` float32."""
        if out is None:
            out = np.empty(self.batch_shape, dtype=np.float32)
        elif out.shape != self.batch_shape or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise EdgeqError(
                f"out buffer {out.shape} {out.dtype} must be C-contiguous float32 {self.batch_shape}"
            )
        flat = planes.reshape(4, -1)
        # plane by plane, each base rotation then its quarter turns: the source plane and the
        # freshly written base stay in cache while the turned copies are made from it
        for group in self._groups:
            for c in range(4):
                for k in group:
                    base, code, m, _ = self._plan[k]
                    if m is not None:
                        cv2.remap(
                            planes[c],
                            m,
                            None,
                            cv2.INTER_NEAREST,
                            dst=out[k, c],
                            borderMode=cv2.BORDER_CONSTANT,
                            borderValue=0,
                        )
                    elif code is None:
                        np.copyto(out[k, c], planes[c])
                    elif code == _FLIP:
                        cv2.flip(out[base, c], -1, dst=out[k, c])
                    else:
                        cv2.rotate(out[base, c], code, dst=out[k, c])
            for k in group:
                fix = self._plan[k][3]
                if fix is not None:
                    dst, src, inside = fix
                    patch = out[k].reshape(4, -1)
                    patch[:, dst] = np.where(inside, flat[:, src], 0.0)
        return out


_FLIP = -1  # a half turn, done with cv2.flip(-1)

# one step of the plan: (base rotation, quarter-turn code, remap map, patch (dst, src, inside))
_Step = Tuple[int, Optional[int], Optional[np.ndarray], Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]]]


def _groups(plan: List[_Step]) -> List[List[int]]:
    """Rotations grouped by the one they are made from, that one first: ``[[0, 4, 8, 12], ...]``."""
    groups: Dict[int, List[int]] = {}
    for k, (base, code, m, _) in enumerate(plan):
        groups.setdefault(k if m is not None or code is None else base, []).append(k)
    return [sorted(g, key=lambda k: (k != b, k)) for b, g in sorted(groups.items())]


def _rotation_plan(maps: List[np.ndarray], size: int) -> List[_Step]:
    """How to make each rotation: a copy (identity map), a remap, or a quarter turn of an earlier one.

    Rotation ``k + K/4`` samples the input at the points of rotation ``k`` turned by 90 degrees,
    so its output is rotation ``k``'s output turned. That holds exactly when the turned map of
    ``k`` equals the map of ``k + K/4`` pixel for pixel; pixels where rounding makes them differ
    are listed and patched from the input, so the batch equals a remap of every plane.
    """
    valid = [(m[..., 0] >= 0) & (m[..., 0] < size) & (m[..., 1] >= 0) & (m[..., 1] < size) for m in maps]
    norm = [np.where(v[..., None], m.astype(np.int32), np.int32(-1)) for m, v in zip(maps, valid)]
    ident = np.stack(np.meshgrid(np.arange(size), np.arange(size)), axis=-1)
    K = len(maps)
    quarter = K // 4 if K % 4 == 0 else 0
    codes = {1: cv2.ROTATE_90_COUNTERCLOCKWISE, 2: _FLIP, 3: cv2.ROTATE_90_CLOCKWISE}
    plan: List[_Step] = []
    for k, m in enumerate(maps):
        if np.array_equal(norm[k], ident):
            plan.append((k, None, None, None))
            continue
        if not quarter or k < quarter:
            plan.append((k, None, m, None))
            continue
        base, turns = k % quarter, k // quarter
        code = codes[turns]
        turned = cv2.flip(norm[base], -1) if code == _FLIP else cv2.rotate(norm[base], code)
        diff = np.nonzero((turned != norm[k]).any(axis=-1).ravel())[0]
        if diff.size > size * size // 20:  # not a quarter turn after all: remap it
            plan.append((k, None, m, None))
            continue
        fix = None
        if diff.size:
            src = norm[k].reshape(-1, 2)[diff]
            inside = src[:, 0] >= 0
            flat_src = np.where(inside, src[:, 1] * size + src[:, 0], 0)
            fix = (diff, flat_src, inside)
        plan.append((base, code, None, fix))
    return plan
