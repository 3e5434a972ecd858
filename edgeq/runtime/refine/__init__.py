"""INT8 proposes, a float model decides: the re-scoring stage of a decision step.

An INT8 network's Q error is about as large as the margins between distinct graspable objects
(docs/design.md §6.3), so a refined step runs INT8 on all K rotations and lets the float twin
(the fp32 model the INT8 file was made from) re-score only what the INT8 error could confuse:

- ``cells`` (the default where the network's receptive field is local): the output cells under
  every heightmap pixel whose INT8 Q lies within the file's calibrated pixel bound of the INT8
  best, as stride-aligned crops of the rotated input through the twin's cells graph
  (:mod:`.cells`, :mod:`.rule`), all in one batched call;
- ``rotations``: whole rotations, the k best or those within a rotation bound (:mod:`.rotations`);
- ``twin``: the fp32 twin alone, where INT8 does not pay on this machine.

:class:`Refiner` (:mod:`.refiner`) owns the twin, the cells graph, the mode and the counters;
modes are values (:mod:`.mode`); the file's entry is read and checked once (:mod:`.twin`).
Torch-free, Python 3.8.
"""

from .cells import CellGeometry, CellPlan, ConvGeometry, cover, plan_windows
from .mode import PLAIN, TWIN, WORDS, Mode, Request, parse_request
from .refiner import Refiner, file_request
from .rotations import (
    DEFAULT_COVERAGE,
    MODES,
    Refined,
    RefinePolicy,
    bound_from_gaps,
    cap_from_ranks,
    conformal_index,
    gap_and_rank,
    parse_refine,
    refined_decision,
    rotation_gap,
    rotation_scores,
    select_rotations,
)
from .rule import CellRule, StepRecord, pixel_gap, pixel_q, refined_step, rotation_rank
from .twin import RefineEntry, refine_entry

__all__ = [
    "MODES",
    "PLAIN",
    "TWIN",
    "WORDS",
    "CellGeometry",
    "CellPlan",
    "CellRule",
    "ConvGeometry",
    "Mode",
    "RefineEntry",
    "DEFAULT_COVERAGE",
    "RefinePolicy",
    "Refined",
    "Refiner",
    "Request",
    "StepRecord",
    "bound_from_gaps",
    "cap_from_ranks",
    "conformal_index",
    "cover",
    "file_request",
    "gap_and_rank",
    "parse_refine",
    "parse_request",
    "pixel_gap",
    "pixel_q",
    "plan_windows",
    "refine_entry",
    "refined_decision",
    "refined_step",
    "rotation_gap",
    "rotation_rank",
    "rotation_scores",
    "select_rotations",
]
