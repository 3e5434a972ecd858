"""What to deploy on this machine: the last lines of ``edgeq calibrate``.

The INT8 file is opened as robot code opens it (``Runtime(path, backend="auto")``), so the
advice is the path the robot would run here, with the ratio that decided it
(:mod:`edgeq.runtime.refine.choice`), and where INT8 does not pay here, for which targets the
file is still the right one.
"""

from __future__ import annotations

from pathlib import Path
from typing import List

from ..errors import EdgeqError, first_line


def deploy_lines(int8_path: Path) -> List[str]:
    """Two or three lines: which file, mode and backend to deploy here, and why."""
    from ..runtime import Runtime

    try:
        rt = Runtime(int8_path, backend="auto")
    except EdgeqError as e:
        return [
            f"deploy: could not open '{int8_path.name}' here to measure its paths "
            f"({first_line(e, limit=160)})"
        ]
    try:
        mode, backend = rt.refine_mode, rt.backend.name
        twin = rt.refiner.twin.name if rt.refiner.twin is not None else ""
        what = f"edgeq.Runtime('{int8_path.name}')"
        if mode.kind == "twin":
            lines = [
                f"deploy here: {what} runs the fp32 twin alone on {twin} (decisions exact); {rt.path_note}",
                "INT8 does not pay on this CPU; the INT8 file is still the one for CPUs with VNNI or AMX "
                "and for Jetson (TensorRT INT8), where INT8 runs 2-10x fp32: deploy the INT8 file, its twin "
                "and its cells graph together, and the Runtime picks the faster exact path on each machine",
            ]
        elif mode.refines:
            lines = [
                f"deploy here: {what} runs {mode.label} refined INT8 on {backend} (twin on {twin})"
                + (f"; {rt.path_note}" if rt.path_note else "")
            ]
        else:
            lines = [
                f"deploy here: {what} runs plain INT8 on {backend} (no float twin named: decisions may "
                "differ from fp32; see the fidelity above)"
            ]
        return lines
    finally:
        rt.close()
