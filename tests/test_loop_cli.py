"""``edgeq loop``: a replayed folder end to end, and its bad input (one line, exit 2)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

FIXTURES = Path(__file__).resolve().parent / "fixtures"


def _frames(folder: Path) -> Path:
    data = np.load(FIXTURES / "scenes.npz")
    folder.mkdir()
    for i in range(2):
        np.savez(folder / f"{i:06d}.npz", color=data["color"][i], depth=data["depth"][i])
    return folder


def test_loop_replays_a_folder_and_writes_json(tmp_path: Path, run_cli) -> None:
    frames = _frames(tmp_path / "frames")
    out = tmp_path / "loop.json"
    code, stdout, err = run_cli(
        [
            "loop",
            FIXTURES / "tiny-160.onnx",
            "-b",
            "ort-fp32",
            "--frames",
            frames,
            "--hz",
            "20",
            "--seconds",
            "1",
            "--no-progress",
            "--json",
            out,
        ]
    )
    assert code == 0, err
    assert "frame age" in stdout and "dropped" in stdout and "load average" in stdout
    r = json.loads(out.read_text())
    loop = r["loop"]
    assert loop["decisions"] >= 2 and loop["frames"] >= loop["decisions"]
    assert loop["frames"] - loop["decisions"] - loop["dropped"] in (0, 1)
    assert set(loop["stages"]) >= {"preprocess", "inference", "postprocess", "total"}


def test_loop_bad_input_is_one_line(tmp_path: Path, run_cli) -> None:
    frames = _frames(tmp_path / "frames")
    model = FIXTURES / "tiny-160.onnx"
    one = "exactly one of --frames DIR, --sim, --bag FILE or --realsense SOURCE"
    for args, msg in (
        (["--frames", frames, "--sim"], one),
        ([], one),
        (["--frames", frames, "--plot", tmp_path / "x.png"], "--plot"),
        (["--frames", frames, "--seconds", "0"], "--seconds"),
        (["--frames", frames, "--track", "push"], "track 'push'"),
        (["--frames", frames, "--pos-beta", "-1"], "beta"),
        (["--frames", frames, "--hz", "0"], "camera rate"),
    ):
        code, _, err = run_cli(["loop", model, "-b", "ort-fp32", "--seconds", "1", "--no-progress", *args])
        assert code == 2, (args, err)
        assert msg in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
