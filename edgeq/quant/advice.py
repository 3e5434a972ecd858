"""What to deploy on this machine: the last lines of ``edgeq calibrate``.

The INT8 file is opened as robot code opens it (``Runtime(path, backend="auto")``), so the
advice is the path the robot would run here, with the ratio that decided it
(:func:`edgeq.runtime.refine.refiner.choose_path`), and where INT8 does not pay here, for which targets the
file is still the right one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, List, Optional

from ..errors import EdgeqError, first_line


def bound_line(cells: Any) -> Optional[str]:
    """A line when the file's cells bound is the largest of its held-out gaps (too few states for
    the coverage: one state sets it, and the bound varies a lot from one draw to the next), with
    how many states make it a quantile; None otherwise or when the file does not say."""
    from ..runtime.refine import conformal_index

    n, cov = getattr(cells, "states", None), getattr(cells, "coverage", None)
    if not isinstance(n, int) or not isinstance(cov, float) or n < 1:
        return None
    if conformal_index(n, cov) < n - 1:
        return None
    need = next((m for m in range(n, 10**6) if conformal_index(m, cov) < m - 1), None)
    more = f"; at least {need} held-out states make it a quantile" if need else ""
    return (
        f"cells bound: the largest of {n} held-out pixel gaps at coverage {cov:g}, so one state sets "
        f"it and it varies from draw to draw{more} (docs/quantization.md)"
    )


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
        if mode.kind == "twin" and rt.refiner.file.draft:
            lines = [
                f"deploy here: {what} runs the fp32 twin alone on {twin} (decisions exact); {rt.path_note}",
                "the draft's bound names too many cells to be cheaper than the twin here (the fidelity "
                "above gives its float work)",
            ]
        elif mode.kind == "twin":
            lines = [
                f"deploy here: {what} runs the fp32 twin alone on {twin} (decisions exact); {rt.path_note}",
                "INT8 does not pay on this CPU; the INT8 file is still the one for CPUs with VNNI or AMX "
                "and for Jetson (TensorRT INT8), where INT8 runs 2-10x fp32: deploy the INT8 file, its twin "
                "and its cells graph together, and the Runtime picks the faster exact path on each machine",
            ]
        elif mode.refines:
            runs = "the draft proposing" if mode.draft else f"{mode.label} refined INT8"
            lines = [
                f"deploy here: {what} runs {runs} on {backend} (twin on {twin})"
                + (f"; {rt.path_note}" if rt.path_note else "")
            ]
        else:
            lines = [
                f"deploy here: {what} runs plain INT8 on {backend} (no float twin named: decisions may "
                "differ from fp32; see the fidelity above)"
            ]
        entry = rt.refiner.entry
        note = bound_line(entry.cells) if entry is not None and entry.cells is not None else None
        if note is not None and mode.kind in ("cells", "twin"):
            lines.append(note)
        return lines
    finally:
        rt.close()
