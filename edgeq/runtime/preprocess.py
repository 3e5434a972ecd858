"""Heightmap -> network input batch: normalise, pad, resample, 16 rotations (DESIGN.md §2.2-2.4).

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

from typing import List, Optional, Tuple

import cv2
import numpy as np

from ..errors import EdgeqError
from .geometry import affine_before, cv_remap_map, nearest_map, rotation_angles
from .spec import ModelSpec


def check_heightmap(color: object, depth: object, size: Tuple[int, int]) -> Tuple[np.ndarray, np.ndarray]:
    """Validate a heightmap pair; returns (uint8 HxWx3, float32 HxW) with VPG's depth cleanup."""
    h, w = size
    if not isinstance(color, np.ndarray):
        raise EdgeqError(f"color must be a numpy array, got {type(color).__name__}")
    if not isinstance(depth, np.ndarray):
        raise EdgeqError(f"depth must be a numpy array, got {type(depth).__name__}")
    if color.dtype != np.uint8:
        raise EdgeqError(f"color dtype {color.dtype} is not accepted; expected uint8 RGB (H, W, 3)")
    if color.shape != (h, w, 3):
        raise EdgeqError(f"color shape {color.shape} does not match the model's heightmap; expected ({h}, {w}, 3) uint8 RGB")
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.shape != (h, w):
        raise EdgeqError(f"depth shape {depth.shape} does not match the model's heightmap; expected ({h}, {w}) float metres")
    if not np.issubdtype(depth.dtype, np.floating):
        raise EdgeqError(f"depth dtype {depth.dtype} is not accepted; expected float32/float64 metres above the table")
    depth = depth.astype(np.float32, copy=False)
    if np.isinf(depth).any():
        n = int(np.isinf(depth).sum())
        raise EdgeqError(f"depth has {n} infinite value(s); expected finite metres (NaN is read as 0 = empty)")
    if np.isnan(depth).any() or (depth < 0).any():
        depth = np.nan_to_num(depth, nan=0.0)
        depth = np.maximum(depth, 0.0)
    return color, depth


class Preprocessor:
    """Turns one heightmap into the ``(K, 4, R, R)`` float32 batch of its K rotations."""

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
        self._maps = self._rotation_maps()

    def _rotation_maps(self) -> List[np.ndarray]:
        """K OpenCV CV_16SC2 ``(R, R)`` maps, one per rotation, shared by the 4 planes.

        One small map per rotation stays in cache while the 4 planes are resampled with it,
        which measured ~1.5 ms for the K*4 planes at R = 160 against ~2.6 ms for a single
        ``cv2.remap`` over a stacked ``(K*4*R, R)`` map (6.5 MB of map to read).
        """
        R = self.R
        return [cv_remap_map(*nearest_map(affine_before(t), R, self.spec.align_corners), R) for t in self.angles]

    @property
    def batch_shape(self) -> Tuple[int, int, int, int]:
        return (self.K, 4, self.R, self.R)

    def normalized(self, color: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Normalised, padded and resampled ``(R, R, 4)`` float32 image, before rotation."""
        h, w = self.spec.heightmap_size
        raw = self._raw
        raw[:, :, :3] = color
        raw[:, :, 3] = depth
        f = self._factor
        if f:
            small = cv2.resize(raw, (w // f, h // f), interpolation=cv2.INTER_AREA)
            small *= self.scale
            small += self.offset
            image = np.empty((self.R, self.R, 4), dtype=np.float32)
            image[...] = self.offset
            t, lf = self.top // f, self.left // f
            image[t : t + h // f, lf : lf + w // f] = small
            return image
        padded = np.zeros((self.P, self.P, 4), dtype=np.float32)
        padded[self.top : self.top + h, self.left : self.left + w] = raw
        if self.R != self.P:
            interp = cv2.INTER_NEAREST if self.R > self.P else cv2.INTER_AREA
            padded = cv2.resize(padded, (self.R, self.R), interpolation=interp)
        padded *= self.scale
        padded += self.offset
        return padded

    def __call__(self, color: np.ndarray, depth: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        """Validated heightmap -> ``(K, 4, R, R)`` float32 network input (rotation k at index k)."""
        color, depth = check_heightmap(color, depth, self.spec.heightmap_size)
        return self.rotate(self.normalized(color, depth), out)

    def rotate(self, image: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        """All K rotations of a normalised ``(R, R, 4)`` image, as ``(K, 4, R, R)`` float32."""
        if out is None:
            out = np.empty(self.batch_shape, dtype=np.float32)
        elif out.shape != self.batch_shape or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise EdgeqError(f"out buffer {out.shape} {out.dtype} must be C-contiguous float32 {self.batch_shape}")
        planes = np.ascontiguousarray(image.transpose(2, 0, 1))  # (4, R, R)
        for k, m in enumerate(self._maps):
            for c in range(4):
                cv2.remap(planes[c], m, None, cv2.INTER_NEAREST, dst=out[k, c],
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return out
