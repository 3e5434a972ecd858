"""``edgeq calibrate`` as the command and the recipe's calibrate stage run it: the INT8 file (one
:class:`~edgeq.quant.ptq.CalibrationOptions`, taken whole), its fidelity, and what to deploy; and
every file it writes (:func:`calibrate_outputs`), which both declare to the output guard."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

from .ptq import CalibrationOptions

Outcome = Tuple[str, Dict[str, Any], Path, bool]


def calibrate_outputs(
    model: Union[str, Path], output: Union[str, Path], refine: Any = "auto", option: str = "-o"
) -> Dict[str, Tuple[Any, Any]]:
    """Every file calibrating ``model`` into the INT8 file ``output`` writes, as
    :func:`edgeq.outputs.check_outputs` takes them (``option``: the name the INT8 file goes by):
    the INT8 file; with a float twin (every ``refine`` but 0 / off,
    :func:`~edgeq.quant.ptq.refine_on`) the twin's copy beside it under the fp32 file's name
    (none when that is the model itself, :func:`~edgeq.quant.ptq.twin_copy`) and the twin's cells
    graph ``<model stem>.cells.onnx`` beside it (:func:`~edgeq.quant.ptq.cells_copy`; declared
    even where the network turns out to have none); and the activation ranges a dying run keeps
    beside it (:mod:`edgeq.ranges_cache`, removed once the file is written)."""
    from ..outputs import Matching, same_file
    from ..ranges_cache import ranges_pattern
    from .ptq import refine_on

    model, output = Path(model), Path(output)
    files: Dict[str, Tuple[Any, Any]] = {option: (output, ".onnx")}
    if refine_on(CalibrationOptions(refine=str(refine))):
        twin = output.parent / model.name
        if not same_file(twin, model):
            files[f"the float twin (copied beside {option} under the fp32 file's name)"] = (twin, ".onnx")
        cells = output.parent / f"{model.stem}.cells.onnx"
        files[f"the cells graph (written beside {option} as {cells.name})"] = (cells, ".onnx")
    ranges = Matching(output.parent, ranges_pattern(output), f"{output.stem}.calib-<key>.ranges.json")
    files[f"the ranges kept beside {option}"] = (ranges, ".ranges.json")
    return files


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
