"""VPG's heightmap files, one implementation for the trainer's logger and the data readers.

VPG (logger.py, docs/design.md §8) stores each state as two PNGs: the colour heightmap as BGR
uint8 and the depth heightmap as uint16 with ``value = round(metres * 100000)`` (10 um steps,
at most 0.65535 m). Names are ``%06d.<mode>.color.png`` / ``%06d.<mode>.depth.png`` under
``data/color-heightmaps`` and ``data/depth-heightmaps`` (``mode`` is ``0`` for the state an
action was chosen on). Everything here is numpy + OpenCV.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Tuple

import cv2
import numpy as np

from ..errors import EdgeqError
from ..fileio import PathLike, atomic_write_bytes

#: VPG: depth PNG value = round(metres * DEPTH_SCALE).
DEPTH_SCALE = 100000.0
COLOR_DIR = "color-heightmaps"
DEPTH_DIR = "depth-heightmaps"
COLOR_NAME = re.compile(r"^(\d+)\.(\w+)\.color\.png$")
DEPTH_NAME = re.compile(r"^(\d+)\.(\w+)\.depth\.png$")


def file_names(index: int, mode: str = "0") -> Tuple[str, str]:
    """VPG's (colour, depth) file names of state ``index``."""
    return f"{index:06d}.{mode}.color.png", f"{index:06d}.{mode}.depth.png"


def encode_depth(depth: np.ndarray) -> np.ndarray:
    """Metres -> VPG's uint16 depth image (clipped to 0 .. 65535 / DEPTH_SCALE m)."""
    return np.clip(np.rint(np.asarray(depth, dtype=np.float64) * DEPTH_SCALE), 0, 65535).astype(np.uint16)


def decode_depth(raw: np.ndarray) -> np.ndarray:
    """VPG's uint16 depth image -> float32 metres."""
    return raw.astype(np.float32) / np.float32(DEPTH_SCALE)


def quantize_depth(depth: np.ndarray) -> np.ndarray:
    """Depth as it reads back from its PNG (10 um steps), so replayed states equal acted ones."""
    return decode_depth(encode_depth(depth))


def _png(image: np.ndarray, dest: Path) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise EdgeqError(f"could not encode '{dest}' ({image.shape} {image.dtype}) as PNG")
    return buf.tobytes()


def write_pair(color_path: PathLike, depth_path: PathLike, color: np.ndarray, depth: np.ndarray) -> None:
    """Write RGB uint8 ``color`` as a BGR PNG and ``depth`` metres as VPG's uint16 PNG, atomically."""
    color_path, depth_path = Path(color_path), Path(depth_path)
    atomic_write_bytes(
        color_path, _png(cv2.cvtColor(np.ascontiguousarray(color), cv2.COLOR_RGB2BGR), color_path)
    )
    atomic_write_bytes(depth_path, _png(encode_depth(depth), depth_path))


def read_pair(color_path: PathLike, depth_path: PathLike) -> Tuple[np.ndarray, np.ndarray]:
    """(RGB uint8 (H, W, 3), float32 metres (H, W)) of one VPG heightmap pair; a bad file is named."""
    bgr = cv2.imread(str(color_path), cv2.IMREAD_UNCHANGED)
    if bgr is None:
        raise EdgeqError(f"cannot read '{color_path}' as an image (expected a BGR uint8 PNG)")
    if bgr.dtype != np.uint8 or bgr.ndim != 3 or bgr.shape[2] != 3:
        raise EdgeqError(
            f"'{color_path}' is {bgr.dtype} with shape {bgr.shape}; expected a 3-channel uint8 PNG"
        )
    raw = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise EdgeqError(
            f"cannot read '{depth_path}' as an image (expected a uint16 PNG, metres * {DEPTH_SCALE:g})"
        )
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise EdgeqError(
            f"'{depth_path}' is {raw.dtype} with shape {raw.shape}; expected a 1-channel uint16 PNG"
        )
    if raw.shape != bgr.shape[:2]:
        raise EdgeqError(
            f"'{depth_path}' is {raw.shape[0]}x{raw.shape[1]} but its colour image is "
            f"{bgr.shape[0]}x{bgr.shape[1]}"
        )
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), decode_depth(raw)


def write_state(
    data_dir: PathLike, index: int, color: np.ndarray, depth: np.ndarray, mode: str = "0"
) -> None:
    """Write state ``index`` into a VPG log's ``data/`` folder, as VPG's logger does."""
    data_dir = Path(data_dir)
    cname, dname = file_names(index, mode)
    write_pair(data_dir / COLOR_DIR / cname, data_dir / DEPTH_DIR / dname, color, depth)
