"""edgeq.sim.show: the metric frame, the robot's target, one colour scale for push and grasp.

The scene and policy are made here (no simulator): a hand-made heightmap with one cube and a
policy whose Q maps and action are fixed, so every number the figures carry is known on paper.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional, Tuple

import numpy as np
import pytest

from edgeq.errors import EdgeqError
from edgeq.runtime.action import Action
from edgeq.runtime.spec import DEFAULT_WORKSPACE, ModelSpec

pytest.importorskip("matplotlib")
from edgeq.sim.show import Frame, save_views  # noqa: E402

PNG = b"\x89PNG\r\n\x1a\n"
XMIN, YMIN, ZMIN = DEFAULT_WORKSPACE[0][0], DEFAULT_WORKSPACE[1][0], DEFAULT_WORKSPACE[2][0]


def cube_scene() -> Tuple[np.ndarray, np.ndarray]:
    """A 3 cm cube over cells rows 100..114, cols 90..104 (centre cell 107, 97), nothing else."""
    depth = np.zeros((224, 224), np.float32)
    depth[100:115, 90:105] = 0.03
    color = np.full((224, 224, 3), 60, np.uint8)
    color[depth > 0] = (200, 40, 40)
    return color, depth


class FakeEnv:
    workspace = DEFAULT_WORKSPACE
    resolution = 0.002

    def heightmap(self) -> Tuple[np.ndarray, np.ndarray]:
        return cube_scene()

    def camera_image(self) -> np.ndarray:
        return np.full((48, 64, 3), 128, np.uint8)


class FakePolicy:
    """Grasps at the cube's corner cell (100, 90), rotation 4 of 16 (90 deg); Q known everywhere:
    push maps in -1 .. 0.5 (best at rotation 3, cell (30, 40)), grasp maps in 0.2 .. 2.0: one shared
    scale is -1 .. 2."""

    def __init__(self, target: Tuple[float, float, float], spec: Optional[ModelSpec] = None) -> None:
        self.spec = spec
        self.target = target
        q = np.zeros((2, 16, 224, 224), np.float32)
        q[0] = np.linspace(-1.0, 0.4, 224)[None, None, :]
        q[0, 3, 30, 40] = 0.5
        q[1] = 0.2
        q[1, 4, 100, 90] = 2.0
        self.last_q = q

    def reset(self) -> None:
        pass

    def step(self, color: np.ndarray, depth: np.ndarray) -> Action:
        return Action("grasp", 4, 90.0, (100, 90), 2.0, self.target)


def test_frame_is_metric_and_cell_centred() -> None:
    f = Frame.of(DEFAULT_WORKSPACE, 0.002, (224, 224))
    # 224 cells of 2 mm from xmin -0.724: right edge -0.724 + 0.448 = -0.276 (VPG's xmax), rows likewise
    assert f.extent() == pytest.approx((-0.724, -0.276, 0.224, -0.224))
    assert f.centre(0, 0) == pytest.approx((-0.723, -0.223))
    assert f.centre(107, 97) == pytest.approx((-0.724 + 0.195, -0.224 + 0.215))
    assert f.cells() == "224 x 224 cells of 2 mm"


def test_grasp_target_is_the_cube_centre_and_the_scale_is_shared(tmp_path: Path) -> None:
    centre = (
        XMIN + 97.5 * 0.002,
        YMIN + 107.5 * 0.002,
        0.03 + ZMIN,
    )  # what edgeq's rule gives (test_target.py)
    out = save_views(FakeEnv(), tmp_path, FakePolicy(centre))
    for name in ("scene", "color", "depth", "heightmap", "q_push", "q_grasp", "decision"):
        assert Path(out[name]).read_bytes()[:8] == PNG, name
    a = out["action"]
    assert a["position"] == pytest.approx(list(centre)) and a["position_rule"] == "object"
    assert a["target"] == "the centre of the object under the cell"
    assert a["q_scale"] == pytest.approx([-1.0, 2.0])  # one scale: push's minimum, grasp's maximum
    assert "target: the centre of the object under the cell" in a["text"] and "Q 2.000" in a["text"]


def test_a_grasp_at_its_cell_says_so(tmp_path: Path) -> None:
    cell = (XMIN + 90.5 * 0.002, YMIN + 100.5 * 0.002, 0.03 + ZMIN)
    a = save_views(FakeEnv(), tmp_path, FakePolicy(cell))["action"]
    assert a["target"] == "the cell: no object the open jaws can take there"


def test_vpg_position_rule(tmp_path: Path) -> None:
    """VPG's primitive_position of cell (100, 90): x = 90 * 0.002 + xmin, y = 100 * 0.002 + ymin,
    z = depth + zmin, whatever position the policy returned."""
    a = save_views(FakeEnv(), tmp_path, FakePolicy((0.0, 0.0, 0.0)), position="vpg")["action"]
    assert a["position"] == pytest.approx([-0.724 + 0.18, -0.224 + 0.2, 0.03 - 0.0001])
    assert a["position_rule"] == "vpg" and a["target"] == "VPG's rule: the cell's corner"
    with pytest.raises(EdgeqError, match=r"position 'centre' is not accepted; expected one of: object, vpg"):
        save_views(FakeEnv(), tmp_path, FakePolicy((0.0, 0.0, 0.0)), position="centre")


def test_unchosen_push_target(tmp_path: Path) -> None:
    """The push not taken: its best rotation and cell, and where the robot would go. With a spec, the
    runtime's rule: the cell's centre at VPG's safe z (the table here: nothing within 1 cm)."""
    x, y = XMIN + 40.5 * 0.002, YMIN + 30.5 * 0.002
    for spec in (ModelSpec(arch="fcn-160-4l"), None):
        o = save_views(FakeEnv(), tmp_path, FakePolicy((0.0, 0.0, 0.0), spec))["action"]["other"]
        assert (o["primitive"], o["rotation"], o["pixel"]) == ("push", 3, [30, 40]) and o[
            "q"
        ] == pytest.approx(0.5)
        assert o["position"] == pytest.approx([x, y, ZMIN])
    o = save_views(FakeEnv(), tmp_path, FakePolicy((0.0, 0.0, 0.0), spec), position="vpg")["action"]["other"]
    assert o["position"] == pytest.approx([XMIN + 40 * 0.002, YMIN + 30 * 0.002, ZMIN])


def test_cli_rejects_a_bad_position(run_cli: Any, tmp_path: Path) -> None:
    code, _, err = run_cli(
        ["sim", "show", "--scenario", "cross", "--position", "centre", "-o", tmp_path / "v"]
    )
    assert code == 2 and err.startswith(
        "error: position 'centre' is not accepted; expected one of: object, vpg"
    )
    assert len(err.strip().splitlines()) == 1
