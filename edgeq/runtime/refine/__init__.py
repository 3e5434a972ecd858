"""INT8 proposes, a float model decides: the re-scoring stage of a decision step.

An INT8 network's Q error is about as large as the margins between distinct graspable objects
(docs/design.md §6.3), so a refined step runs INT8 on all K rotations and lets the float twin
(the fp32 model the INT8 file was made from) re-score only what the INT8 error could confuse:

- ``cells`` (the default where the network's receptive field is local): the output cells under
  every heightmap pixel whose INT8 Q lies within the file's calibrated pixel bound of the INT8
  best, as stride-aligned crops of the rotated input through the twin's cells graph
  (:mod:`.cells`, :mod:`.rule`), all in one batched call;
- ``rotations``: whole rotations, the k best or those within a rotation bound (:mod:`.rule`);
- ``twin``: the fp32 twin alone, where INT8 does not pay on this machine.

Where to look: the mode is a value and is decided in one place (:mod:`.mode`: :func:`resolve`
returns the mode and its reason); the file's refine record and the identity of its file set are
:mod:`.twin`; which float values a step needs and the decision on them are :mod:`.rule`;
:class:`Refiner` (:mod:`.refiner`) owns the twin, the cells graph, the mode and the counters.
Torch-free, Python 3.8.
"""

from .cells import CellGeometry, CellPlan, ConvGeometry, cover, plan_windows
from .mode import (
    PLAIN,
    TWIN,
    WORDS,
    Capabilities,
    Mode,
    ModelFile,
    Request,
    Resolution,
    parse_request,
    resolve,
)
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
    pixel_q,
    refined_step,
    rotation_scores,
    select_rotations,
)
from .twin import CellsRecord, FileSet, RefineRecord, open_file_set, refine_record

__all__ = [
    "DEFAULT_COVERAGE",
    "PLAIN",
    "TWIN",
    "WORDS",
    "Capabilities",
    "CellGeometry",
    "CellPlan",
    "CellRule",
    "CellsRecord",
    "ConvGeometry",
    "FileSet",
    "FloatSide",
    "Mode",
    "ModelFile",
    "RefineOptions",
    "RefineRecord",
    "Refiner",
    "Request",
    "Resolution",
    "StepInput",
    "StepRecord",
    "bound_from_gaps",
    "cap_from_ranks",
    "cells_rule",
    "conformal_index",
    "cover",
    "file_request",
    "gap_and_rank",
    "open_file_set",
    "parse_request",
    "pixel_gap",
    "pixel_q",
    "plan_windows",
    "refine_record",
    "refined_step",
    "resolve",
    "rotation_scores",
    "select_rotations",
]
