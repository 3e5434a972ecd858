"""PNGs of what the robot sees: scene camera, colour and depth heightmaps, Q maps with the action.

Images are RGB uint8 arrays until :func:`write_png` encodes them (OpenCV) and writes atomically.
A Q map is drawn for each primitive at its best rotation, as a heat map over the colour
heightmap, with the chosen action on it: a push as an arrow 10 cm long along its angle, a grasp
as the jaw line across the pixel.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from ..errors import EdgeqError
from ..fileio import PathLike, atomic_path
from ..runtime.spec import DEFAULT_RESOLUTION, PUSH_LENGTH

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


def colour_bar(height: int, vmin: float, vmax: float, width: int = 16, label_w: int = 70) -> np.ndarray:
    """A vertical viridis bar (vmax at the top) with its top, middle and bottom values written beside it."""
    cv2 = _cv2()
    ramp = np.linspace(vmax, vmin, height)[:, None].repeat(width, axis=1)
    bar = colorize(ramp, vmin, vmax)
    panel = np.full((height, width + label_w, 3), 255, dtype=np.uint8)
    panel[:, :width] = bar
    for frac, value in ((0.0, vmax), (0.5, (vmin + vmax) / 2), (1.0, vmin)):
        y = int(round(frac * (height - 1)))
        cv2.line(panel, (width, y), (width + 4, y), (0, 0, 0), 1)
        cv2.putText(panel, f"{value:.3g}", (width + 6, min(max(y + 4, 10), height - 3)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.38, (0, 0, 0), 1, cv2.LINE_AA)
    return panel


def captioned(img: np.ndarray, lines: List[str], vmin: float, vmax: float, scale: int = 2) -> np.ndarray:
    """``img`` enlarged ``scale`` times, a colour bar of ``vmin .. vmax`` on its right, ``lines`` above it."""
    cv2 = _cv2()
    big = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    body = np.concatenate([big, np.full((big.shape[0], 6, 3), 255, np.uint8), colour_bar(big.shape[0], vmin, vmax)], axis=1)
    head = np.full((18 * len(lines) + 8, body.shape[1], 3), 255, dtype=np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(head, line, (4, 18 * (i + 1)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([head, body], axis=0)


def action_text(action: Any) -> str:
    """The chosen action as one line: ``grasp at pixel (row 112, col 80), 45.0 deg, x -0.564 y 0.000 z 0.021 m, Q 0.734``."""
    x, y, z = (float(v) for v in action.position)
    q = getattr(action, "q", None)
    return (f"{action.primitive} at pixel (row {action.pixel[0]}, col {action.pixel[1]}), rotation {action.rotation} "
            f"({float(action.angle_deg):.1f} deg), x {x:.3f} y {y:.3f} z {z:.3f} m"
            + (f", Q {float(q):.3f}" if q is not None else ""))


def save_views(env: Any, out_dir: PathLike, policy: Optional[Any] = None) -> Dict[str, Any]:
    """Save scene.png, color.png, depth.png, heightmap.png (and with a policy that has
    ``step`` and ``last_q``, q_push.png and q_grasp.png: each primitive's Q map at its best
    rotation with a colour bar, its rotation and best Q, and the chosen action drawn) into
    ``out_dir``. Returns the written paths by view name, and with a policy ``"action"``: the
    chosen action as a dict (``text`` the line the command prints)."""
    out = Path(out_dir)
    color, depth = env.heightmap()
    paths: Dict[str, Any] = {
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
    n_rot = q.shape[1]
    chosen_q = float(q[0 if action.primitive == "push" else 1, action.rotation, action.pixel[0], action.pixel[1]])
    for index, name in enumerate(("push", "grasp")):
        k = int(np.unravel_index(int(np.argmax(q[index])), q[index].shape)[0])
        if action.primitive == name:
            k = int(action.rotation)
        qmap = q[index, k]
        img = q_map_image(qmap, color)
        r, c = np.unravel_index(int(np.argmax(qmap)), qmap.shape)
        if action.primitive == name:
            img = draw_action(img, name, action.pixel, math.radians(float(action.angle_deg)), env.resolution)
            state = f"CHOSEN: Q {chosen_q:.3f} at (row {action.pixel[0]}, col {action.pixel[1]})"
        else:  # the best pixel of this primitive, as a hint
            img = draw_action(img, name, (int(r), int(c)), 2 * math.pi * k / n_rot, env.resolution)
            state = f"not chosen: best Q {float(qmap[r, c]):.3f} < {chosen_q:.3f} ({action.primitive})"
        lines = [f"{name} Q, rotation {k} of {n_rot} ({360.0 * k / n_rot:.1f} deg), this rotation's range",
                 state]
        paths[f"q_{name}"] = write_png(out / f"q_{name}.png", captioned(img, lines, float(qmap.min()), float(qmap.max())))
    x, y, z = (float(v) for v in action.position)
    paths["action"] = {"primitive": action.primitive, "rotation": int(action.rotation), "angle_deg": float(action.angle_deg),
                       "pixel": [int(action.pixel[0]), int(action.pixel[1])], "position": [x, y, z], "q": chosen_q,
                       "text": action_text(action).split(", Q ")[0] + f", Q {chosen_q:.3f}"}
    return paths
