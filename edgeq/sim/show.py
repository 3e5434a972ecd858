"""PNGs of what the robot sees: scene camera, colour and depth heightmaps, Q maps with the action.

Images are RGB uint8 arrays until :func:`write_png` encodes them (OpenCV) and writes atomically.
A Q map is drawn for each primitive at its best rotation, as a heat map over the colour
heightmap, with the chosen action on it: a push as an arrow 10 cm long along its angle, a grasp
as the jaw line across the pixel.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

import numpy as np

from ..errors import EdgeqError
from ..fileio import atomic_path
from ..runtime.spec import DEFAULT_RESOLUTION, PUSH_LENGTH

PathLike = Union[str, "os.PathLike[str]"]
DEPTH_RANGE_M = 0.06  # depth colour scale: 0 .. 6 cm above the table


def _cv2() -> Any:
    import cv2  # a core dependency; imported here to keep `import edgeq.sim` light

    return cv2


def write_png(path: PathLike, rgb: np.ndarray) -> Path:
    """Write an RGB (or grey) uint8 image as PNG, atomically; returns the path."""
    cv2 = _cv2()
    img = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise EdgeqError(f"could not encode a PNG for '{path}'")
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())
    return Path(path)


def colorize(values: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """Map a float image to RGB uint8 with the viridis colour map (vmin dark, vmax yellow)."""
    cv2 = _cv2()
    span = max(vmax - vmin, 1e-12)
    grey = np.clip((values.astype(np.float64) - vmin) / span * 255.0, 0, 255).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(grey, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)


def depth_image(depth: np.ndarray, max_m: float = DEPTH_RANGE_M) -> np.ndarray:
    """Depth heightmap as RGB: 0 m dark, ``max_m`` and above yellow."""
    return colorize(depth, 0.0, max_m)


def heightmap_pair(color: np.ndarray, depth: np.ndarray, gap: int = 4) -> np.ndarray:
    """Colour and depth heightmaps side by side (the scenario previews)."""
    sep = np.full((color.shape[0], gap, 3), 255, dtype=np.uint8)
    return np.concatenate([color, sep, depth_image(depth)], axis=1)


def draw_action(img: np.ndarray, primitive: str, pixel: Tuple[int, int], angle_rad: float,
                resolution: float = DEFAULT_RESOLUTION) -> np.ndarray:
    """Copy of ``img`` with the action drawn: push arrow or grasp jaw line, centre circle."""
    cv2 = _cv2()
    out = np.ascontiguousarray(img.copy())
    row, col = int(pixel[0]), int(pixel[1])
    dx, dy = math.cos(angle_rad), math.sin(angle_rad)  # columns are x, rows are y
    if primitive == "push":
        n = PUSH_LENGTH / resolution
        cv2.arrowedLine(out, (col, row), (int(round(col + dx * n)), int(round(row + dy * n))),
                        (255, 255, 255), 2, tipLength=0.2)
    else:
        n = 0.045 / resolution  # the open jaw's half width
        cv2.line(out, (int(round(col - dx * n)), int(round(row - dy * n))),
                 (int(round(col + dx * n)), int(round(row + dy * n))), (255, 255, 255), 2)
    cv2.circle(out, (col, row), 4, (255, 0, 0), -1)
    return out


def q_map_image(q: np.ndarray, color: np.ndarray, alpha: float = 0.6) -> np.ndarray:
    """One (H, W) Q map as a heat map blended over the colour heightmap."""
    heat = colorize(q, float(q.min()), float(q.max()))
    return (alpha * heat + (1 - alpha) * color).astype(np.uint8)


def save_views(env: Any, out_dir: PathLike, policy: Optional[Any] = None) -> Dict[str, Path]:
    """Save scene.png, color.png, depth.png, heightmap.png (and with a policy that has
    ``step`` and ``last_q``, q_push.png and q_grasp.png with its chosen action) into ``out_dir``.
    Returns the written paths by view name."""
    out = Path(out_dir)
    color, depth = env.heightmap()
    paths = {
        "scene": write_png(out / "scene.png", env.camera_image()),
        "color": write_png(out / "color.png", color),
        "depth": write_png(out / "depth.png", depth_image(depth)),
        "heightmap": write_png(out / "heightmap.png", heightmap_pair(color, depth)),
    }
    if policy is None:
        return paths
    policy.reset()
    action = policy.step(color, depth)
    q = np.asarray(policy.last_q)  # (2 primitives, rotations, H, W)
    for index, name in enumerate(("push", "grasp")):
        k = int(np.unravel_index(int(np.argmax(q[index])), q[index].shape)[0])
        img = q_map_image(q[index, k], color)
        if action.primitive == name:
            img = draw_action(img, name, action.pixel, math.radians(float(action.angle_deg)), env.resolution)
        else:  # the best pixel of this primitive, as a hint
            r, c = np.unravel_index(int(np.argmax(q[index, k])), q[index, k].shape)
            img = draw_action(img, name, (int(r), int(c)), 2 * math.pi * k / q.shape[1], env.resolution)
        paths[f"q_{name}"] = write_png(out / f"q_{name}.png", img)
    return paths
