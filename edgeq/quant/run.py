"""``edgeq calibrate`` as the command and the recipe's calibrate stage run it: the INT8 file (one
:class:`~edgeq.quant.ptq.CalibrationOptions`, taken whole), its fidelity, and what to deploy."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

from .ptq import CalibrationOptions

Outcome = Tuple[str, Dict[str, Any], Path, bool]


def run_calibrate(
    model: Union[str, Path],
    data: Any,
    options: CalibrationOptions,
    output: Optional[Union[str, Path]] = None,
    mixed: bool = False,
    progress: bool = False,
) -> Outcome:
    """Calibrate ``model`` on ``data`` with ``options`` (``mixed``: search the fewest float layers
    that meet the gate, :func:`edgeq.quant.mixed.search`): (text, JSON result, the INT8 file, gate failed)."""
    from .ptq import calibrate, result_dict

    if mixed:
        from .mixed import search

        result = search(model, data, options, output, progress=progress)
    else:
        result = calibrate(model, data, options, output, progress=progress)
    text = result.describe()
    if not result.failed:
        from .advice import deploy_lines

        advice = deploy_lines(Path(result.path))
        text += "\n" + "\n".join(advice)
        out = result_dict(result)
        out["deploy"] = advice
        return text, out, Path(result.path), False
    return text, result_dict(result), Path(result.path), bool(result.failed)
