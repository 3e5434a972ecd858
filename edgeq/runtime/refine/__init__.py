"""INT8 proposes, a float model decides: the re-scoring stage of a decision step.

A refined step runs INT8 on all K rotations and lets the float twin (the fp32 model the INT8 file
was made from) re-score only what the INT8 error could confuse (docs/design.md §6.3): the cells
under every heightmap pixel whose INT8 Q lies within the file's calibrated bound of the INT8 best
(``cells``), whole rotations (``rotations``), or the twin alone (``twin``).

Where to look: the mode is decided in :func:`.mode.resolve` (the mode and its reason); the file's
refine record and its file set are :mod:`.twin`; which cells a step re-scores and the decision on
them are :mod:`.rule` and :mod:`.cells`; :class:`Refiner` and the measured path choice are
:mod:`.refiner`. Torch-free, Python 3.8.
"""

from .cells import CellGeometry, CellPlan, plan_windows
from .mode import PLAIN, TWIN, Capabilities, Mode, ModelFile, Request, parse_request, resolve
from .refiner import RefineOptions, Refiner, file_request
from .rule import (
    DEFAULT_COVERAGE,
    CellRule,
    FloatSide,
    StepInput,
    StepRecord,
    bound_from_gaps,
    cap_from_ranks,
    cells_rule,
    conformal_index,
    gap_and_rank,
    pixel_gap,
    refined_step,
    rotation_scores,
    select_rotations,
)
from .twin import CellsRecord, RefineRecord, refine_record

__all__ = [
    "DEFAULT_COVERAGE",
    "PLAIN",
    "TWIN",
    "Capabilities",
    "CellGeometry",
    "CellPlan",
    "CellRule",
    "CellsRecord",
    "FloatSide",
    "Mode",
    "ModelFile",
    "RefineOptions",
    "RefineRecord",
    "Refiner",
    "Request",
    "StepInput",
    "StepRecord",
    "bound_from_gaps",
    "cap_from_ranks",
    "cells_rule",
    "conformal_index",
    "file_request",
    "gap_and_rank",
    "parse_request",
    "pixel_gap",
    "plan_windows",
    "refine_record",
    "refined_step",
    "resolve",
    "rotation_scores",
    "select_rotations",
]
