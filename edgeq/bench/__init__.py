"""``edgeq bench``: full decision steps (heightmap in, action out) timed per backend.

Library use::

    from edgeq.bench import format_table, run_bench
    from edgeq.bench.options import BenchOptions
    report = run_bench("torch,ort-fp32,ort-int8", BenchOptions(arch="fcn-160-4l"))
    print(format_table(report))

Backends may carry options and their own model: ``openvino:pin=1``, ``vpg-loop@vpg`` (VPG's
network in VPG's per-rotation loop beside the FCN backends of ``arch``). Backends are measured in
interleaved rounds; ``load=N`` adds N CPU-bound competitors; :mod:`edgeq.bench.peers`,
:mod:`edgeq.bench.soak` and :func:`format_compare` are the other modes (docs/benchmarking.md).
"""

from __future__ import annotations

from .prepare import ModelFiles, needed_kind
from .render import format_compare, format_table, write_json, write_plot
from .run import BenchReport, BenchRow, parse_entries, parse_entries_full, run_bench

__all__ = [
    "BenchReport",
    "BenchRow",
    "ModelFiles",
    "format_compare",
    "format_table",
    "needed_kind",
    "parse_entries",
    "parse_entries_full",
    "run_bench",
    "write_json",
    "write_plot",
]
