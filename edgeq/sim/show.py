"""PNGs of what the robot sees and why it acts: scene camera, heightmaps, Q maps with the action.

``color.png`` and ``depth.png`` are the raw heightmaps (one pixel per cell). ``heightmap.png``,
``q_push.png``, ``q_grasp.png`` and ``decision.png`` are annotated figures (matplotlib): axes in
metres in the robot frame (x along the columns, y along the rows, downwards as in the heightmap:
cell ``(row, col)`` spans ``x = xmin + col * res`` .. ``+ res``), a colour bar on every map, and
on the Q maps the action: the chosen cell, the robot's target (``Action.position``: for a grasp
by edgeq's rule the centre of the object under the cell) and the primitive's white line, drawn
from the target: a push's 10 cm path along its angle, a grasp's open jaws (9 cm, the gripper's
largest opening) along the closing axis. Each primitive is shown at its best rotation (the chosen
one for the chosen primitive); the push and grasp maps share ONE colour scale, so their colours
compare.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from ..errors import EdgeqError
from ..fileio import PathLike, atomic_path, save_figure
from ..runtime.spec import PUSH_LENGTH
from ..runtime.target import MAX_OPENING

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


@dataclass(frozen=True)
class Frame:
    """The metric frame of a heightmap: cell ``(row, col)`` spans ``x = xmin + col * res .. + res``
    and ``y = ymin + row * res .. + res`` (VPG's ``get_heightmap``: rows are y, columns are x)."""

    workspace: Tuple[Tuple[float, float], ...]
    resolution: float
    shape: Tuple[int, int]  # (rows, cols)

    @classmethod
    def of(cls, workspace: Any, resolution: float, shape: Tuple[int, ...]) -> Frame:
        return cls(
            tuple((float(a), float(b)) for a, b in workspace),
            float(resolution),
            (int(shape[0]), int(shape[1])),
        )

    def extent(self) -> Tuple[float, float, float, float]:
        """imshow's (left, right, bottom, top): row 0 at the top, as the heightmap is stored."""
        (x0, _), (y0, _) = self.workspace[0], self.workspace[1]
        h, w = self.shape
        return (x0, x0 + w * self.resolution, y0 + h * self.resolution, y0)

    def centre(self, row: float, col: float) -> Tuple[float, float]:
        """Robot-frame (x, y) of the centre of cell ``(row, col)``."""
        return (
            self.workspace[0][0] + (col + 0.5) * self.resolution,
            self.workspace[1][0] + (row + 0.5) * self.resolution,
        )

    def cells(self) -> str:
        return f"{self.shape[0]} x {self.shape[1]} cells of {1000 * self.resolution:g} mm"


@dataclass
class Mark:
    """One primitive's action drawn on its Q map: the cell, the robot's target, the angle."""

    primitive: str
    pixel: Tuple[int, int]
    angle_deg: float
    target: Tuple[float, float, float]  # robot-frame metres
    chosen: bool
    rule: str  # the position rule that made ``target`` (edgeq.runtime.target.POSITION_RULES)


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _metric_axes(ax: Any, frame: Frame, title: str) -> None:
    ax.set_xlabel("x (m, robot frame; columns)", fontsize=8)
    ax.set_ylabel("y (m, robot frame; rows, downwards)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.set_title(title, fontsize=8.5, loc="left")


def heightmap_figure(
    color: np.ndarray, depth: np.ndarray, frame: Frame, path: PathLike, max_m: float = DEPTH_RANGE_M
) -> Path:
    """heightmap.png: the colour and depth heightmaps side by side on metric axes, the depth with
    its colour bar (cm above the table; ``max_m`` and higher at the top colour)."""
    plt = _plt()
    fig, (a, b, bar) = plt.subplots(1, 3, figsize=(11, 5.0), gridspec_kw={"width_ratios": [1, 1, 0.05]})
    a.imshow(color, extent=frame.extent(), interpolation="nearest")
    _metric_axes(a, frame, f"colour heightmap, {frame.cells()}")
    im = b.imshow(
        depth * 100.0,
        extent=frame.extent(),
        cmap="viridis",
        vmin=0.0,
        vmax=max_m * 100.0,
        interpolation="nearest",
    )
    _metric_axes(b, frame, f"depth heightmap: height above the table (max {100 * float(depth.max()):.1f} cm)")
    fig.colorbar(im, cax=bar).set_label(
        f"height above the table (cm; {100 * max_m:g} and higher: top colour)", fontsize=8
    )
    bar.tick_params(labelsize=7)
    return save_figure(fig, path, dpi=100)


def _draw_mark(ax: Any, m: Mark, frame: Frame) -> List[Any]:
    """Draw the action of ``m`` on ``ax``; returns the legend handles (what each mark is)."""
    from matplotlib.lines import Line2D

    a = math.radians(m.angle_deg)
    d = (math.cos(a), math.sin(a))  # (x, y): the rotation angle in the robot frame
    x, y, z = m.target
    style = "-" if m.chosen else "--"
    handles = []
    if m.primitive == "push":
        end = (x + PUSH_LENGTH * d[0], y + PUSH_LENGTH * d[1])
        ax.annotate(
            "",
            xy=end,
            xytext=(x, y),
            arrowprops={
                "arrowstyle": "-|>",
                "color": "white",
                "lw": 2,
                "linestyle": style,
                "mutation_scale": 14,
            },
        )
        what = f"push path: from the target {100 * PUSH_LENGTH:g} cm along {m.angle_deg:.1f} deg"
    else:
        h = MAX_OPENING / 2
        ax.plot(
            [x - h * d[0], x + h * d[0]],
            [y - h * d[1], y + h * d[1]],
            color="white",
            lw=2.5,
            ls=style,
            solid_capstyle="butt",
        )
        what = f"open jaws: {100 * MAX_OPENING:g} cm across the target, closing along {m.angle_deg:.1f} deg"
    handles.append(Line2D([], [], color="white", lw=2.5, ls=style, label=what))
    _marker(
        ax,
        handles,
        (x, y),
        _Dot("X", 12, "#ff2fd0", 1.0, 4),
        f"{'robot target' if m.chosen else 'its target'} ({target_rule(m, frame)}): "
        f"x {x:.3f} y {y:.3f} z {z:.4f} m",
    )
    cx, cy = frame.centre(*m.pixel)
    _marker(
        ax,
        handles,
        (cx, cy),
        _Dot("o", 4.5, "red", 0.7, 5),
        f"{'chosen' if m.chosen else 'best'} cell (row {m.pixel[0]}, col {m.pixel[1]}): "
        f"centre x {cx:.3f} y {cy:.3f} m",
    )
    return handles


def target_rule(m: Mark, frame: Frame) -> str:
    """How ``m.target`` was made, in words: which rule, and for edgeq's grasp whether it is the object's
    centre or (no object the open jaws can take there) the cell itself."""
    if m.rule == "vpg":
        return "VPG's rule: the cell's corner" + (", VPG's safe z" if m.primitive == "push" else "")
    if m.primitive == "push":
        return "the cell's centre, VPG's safe z"
    cx, cy = frame.centre(*m.pixel)
    if abs(m.target[0] - cx) < 1e-9 and abs(m.target[1] - cy) < 1e-9:
        return "the cell: no object the open jaws can take there"
    return "the centre of the object under the cell"


def q_figure(
    panels: List[Dict[str, Any]],
    color: np.ndarray,
    frame: Frame,
    scale: Tuple[float, float],
    path: PathLike,
    alpha: float = 0.6,
) -> Path:
    """Q maps side by side (each ``{"q": (H, W), "title": str, "mark": Mark}``), blended over the
    colour heightmap on metric axes, with ONE colour bar ``scale`` (vmin, vmax) shared by every panel."""
    vmin, vmax = scale
    plt = _plt()
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    n = len(panels)
    fig, axes = plt.subplots(
        1, n + 1, figsize=(5.6 * n + 0.9, 6.6), gridspec_kw={"width_ratios": [1] * n + [0.05]}
    )
    norm = Normalize(vmin=vmin, vmax=vmax if vmax > vmin else vmin + 1e-9)
    for ax, panel in zip(axes[:n], panels):
        ax.imshow(color, extent=frame.extent(), interpolation="nearest")
        ax.imshow(
            panel["q"], extent=frame.extent(), cmap="viridis", norm=norm, alpha=alpha, interpolation="nearest"
        )
        _metric_axes(ax, frame, panel["title"])
        handles = _draw_mark(ax, panel["mark"], frame)
        (x0, x1), (y0, y1) = (frame.extent()[0], frame.extent()[1]), (frame.extent()[3], frame.extent()[2])
        ax.set_xlim(x0, x1)
        ax.set_ylim(y1, y0)
        leg = ax.legend(
            handles=handles,
            loc="upper left",
            bbox_to_anchor=(0.0, -0.1),
            fontsize=7,
            frameon=True,
            facecolor="#4a4a4a",
            edgecolor="none",
            labelcolor="white",
            borderaxespad=0.0,
        )
        leg.get_frame().set_alpha(1.0)
    bar = fig.colorbar(ScalarMappable(norm=norm, cmap="viridis"), cax=axes[n])
    bar.set_label(
        "Q: one scale for the push and grasp maps (min .. max of both; q_push, q_grasp, decision.png)"
        if n > 1 or panels[0].get("shared")
        else "Q",
        fontsize=8,
    )
    axes[n].tick_params(labelsize=7)
    return save_figure(fig, path, dpi=100)


def action_text(action: Any) -> str:
    """The chosen action as one line: ``grasp at pixel (row 112, col 80), rotation 2 (45.0 deg),
    x -0.564 y 0.000 z 0.0209 m, Q 0.734``."""
    x, y, z = (float(v) for v in action.position)
    q = getattr(action, "q", None)
    return (
        f"{action.primitive} at pixel (row {action.pixel[0]}, col {action.pixel[1]}), "
        f"rotation {action.rotation} "
        f"({float(action.angle_deg):.1f} deg), x {x:.3f} y {y:.3f} z {z:.4f} m"
        + (f", Q {float(q):.3f}" if q is not None else "")
    )


@dataclass(frozen=True)
class _Placing:
    """What a target is placed from: the ``depth`` heightmap in its ``frame``, the policy's model
    ``spec`` (None: a policy without one) and the position ``rule``."""

    depth: np.ndarray
    frame: Frame
    spec: Any
    rule: str


def _hint_target(
    name: str, pixel: Tuple[int, int], angle_deg: float, placing: _Placing
) -> Tuple[float, float, float]:
    """Where the robot would go for the unchosen primitive's best cell, by the same position rule."""
    from ..runtime.target import coarse_spacing, position_by_rule, vpg_position

    (row, col), depth, spec, frame, rule = pixel, placing.depth, placing.spec, placing.frame, placing.rule

    if rule == "vpg":
        return vpg_position(name, row, col, depth, frame.workspace, frame.resolution)
    if spec is None:  # a policy without a model spec: the cell's centre at its height
        x, y = frame.centre(row, col)
        return (x, y, float(depth[row, col]) + frame.workspace[2][0])
    cell_px = coarse_spacing(spec.pad_size, spec.output_size, spec.align_corners)
    return position_by_rule(
        rule, name, row, col, angle_deg, depth, frame.workspace, frame.resolution, cell_px
    )


def save_views(
    env: Any, out_dir: PathLike, policy: Optional[Any] = None, position: str = "object"
) -> Dict[str, Any]:
    """Save scene.png, color.png, depth.png, heightmap.png (and with a policy that has ``step``
    and ``last_q``: q_push.png, q_grasp.png and decision.png, each primitive's Q map at its best
    rotation on one shared colour scale, with the chosen action and the robot's target drawn) into
    ``out_dir``. ``position``: the position rule of the target (``"object"``, edgeq's; ``"vpg"``,
    VPG's ``primitive_position``, :func:`edgeq.runtime.target.vpg_position`). Returns the written
    paths by view name, and with a policy ``"action"``: the chosen action as a dict (``text`` the
    line the command prints)."""
    from ..runtime.target import check_position_rule, vpg_position

    check_position_rule(position)
    out = Path(out_dir)
    color, depth = env.heightmap()
    spec = getattr(policy, "spec", None)
    ws, res = (spec.workspace, spec.resolution) if spec is not None else (env.workspace, env.resolution)
    frame = Frame.of(ws, res, depth.shape)
    paths: Dict[str, Any] = {
        "scene": write_png(out / "scene.png", env.camera_image()),
        "color": write_png(out / "color.png", color),
        "depth": write_png(out / "depth.png", depth_image(depth)),
        "heightmap": heightmap_figure(color, depth, frame, out / "heightmap.png"),
    }
    if policy is None:
        return paths
    policy.reset()
    action = policy.step(color, depth)
    if position == "vpg":  # the same as the runtime's own when it applies the rule; here for any runtime
        action = replace(
            action,
            position=vpg_position(
                action.primitive,
                int(action.pixel[0]),
                int(action.pixel[1]),
                depth,
                frame.workspace,
                frame.resolution,
            ),
        )
    q = np.asarray(policy.last_q)  # (2 primitives, rotations, H, W)
    n_rot = q.shape[1]
    chosen_q = float(
        q[0 if action.primitive == "push" else 1, action.rotation, action.pixel[0], action.pixel[1]]
    )
    panels: List[Dict[str, Any]] = []
    for index, name in enumerate(("push", "grasp")):
        chosen = action.primitive == name
        k = (
            int(action.rotation)
            if chosen
            else int(np.unravel_index(int(np.argmax(q[index])), q[index].shape)[0])
        )
        qmap = q[index, k]
        angle = 360.0 * k / n_rot
        if chosen:
            mark = Mark(
                name,
                (int(action.pixel[0]), int(action.pixel[1])),
                float(action.angle_deg),
                tuple(float(v) for v in action.position),
                True,
                position,
            )  # type: ignore[arg-type]
            state = f"CHOSEN, Q {chosen_q:.3f}"
        else:
            r, c = (int(v) for v in np.unravel_index(int(np.argmax(qmap)), qmap.shape))
            mark = Mark(
                name,
                (r, c),
                angle,
                _hint_target(name, (r, c), angle, _Placing(depth, frame, spec, position)),
                False,
                position,
            )
            state = f"not chosen: best Q {float(qmap[r, c]):.3f} < {chosen_q:.3f} ({action.primitive})"
        best = ", its best" if not chosen else ""
        title = f"{name} Q at rotation {k} of {n_rot} ({angle:.1f} deg{best})\n{state}"
        panels.append({"q": qmap, "title": title, "mark": mark, "shared": True})
    vmin = min(float(p["q"].min()) for p in panels)
    vmax = max(float(p["q"].max()) for p in panels)
    for p in panels:
        paths[f"q_{p['mark'].primitive}"] = q_figure(
            [p], color, frame, (vmin, vmax), out / f"q_{p['mark'].primitive}.png"
        )
    paths["decision"] = q_figure(panels, color, frame, (vmin, vmax), out / "decision.png")
    x, y, z = (float(v) for v in action.position)
    other = panels[1 - action.primitive_index]["mark"]
    paths["action"] = {
        "primitive": action.primitive,
        "rotation": int(action.rotation),
        "angle_deg": float(action.angle_deg),
        "pixel": [int(action.pixel[0]), int(action.pixel[1])],
        "position": [x, y, z],
        "position_rule": position,
        "q": chosen_q,
        "q_scale": [vmin, vmax],
        "target": target_rule(panels[action.primitive_index]["mark"], frame),
        "other": {
            "primitive": other.primitive,
            "rotation": int(round(other.angle_deg * n_rot / 360.0)),
            "pixel": list(other.pixel),
            "position": [float(v) for v in other.target],
            "q": float(q[1 - action.primitive_index].max()),
        },
        "text": action_text(action).split(", Q ")[0]
        + f", Q {chosen_q:.3f}; target: "
        + target_rule(panels[action.primitive_index]["mark"], frame),
    }
    return paths


@dataclass(frozen=True)
class _Dot:
    """How a point is drawn: matplotlib ``marker``, size ``ms``, face ``color``, white edge of width
    ``mew``, at ``zorder``."""

    marker: str
    ms: float
    color: str
    mew: float
    zorder: int


def _marker(ax: Any, handles: List[Any], xy: Tuple[float, float], dot: _Dot, label: str) -> None:
    """One point on the map and its legend entry (the legend's marker a little smaller)."""
    from matplotlib.lines import Line2D

    ms = dot.ms
    ax.plot([xy[0]], [xy[1]], dot.marker, ms=ms, mfc=dot.color, mec="white", mew=dot.mew, zorder=dot.zorder)
    handles.append(
        Line2D(
            [],
            [],
            ls="none",
            marker=dot.marker,
            ms=ms * 0.85 if dot.marker == "X" else ms + 0.5,
            mfc=dot.color,
            mec="white",
            label=label,
        )
    )
