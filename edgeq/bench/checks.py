"""Before a benchmark makes a model or times a step: which backends it will run, and whether each can.

``edgeq bench`` and the recipe's bench stage call :func:`check_bench` with the same
:class:`~edgeq.bench.options.BenchOptions` they then give :func:`edgeq.bench.run_bench`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

from .options import BenchOptions
from .prepare import auto_backend

Log = Callable[[str], None]


def check_bench(
    backend: str, options: BenchOptions, log: Log, can_start: Optional[Callable[[List[str]], None]] = None
) -> str:
    """``auto`` resolved, every backend able to start here (``can_start``, e.g.
    :func:`edgeq.cli.preflight.backends`, when given), every file conversion allowed (an INT8 copy
    only with ``quantize``; said in the log). Returns the backend list to run."""
    from ..runtime.backends import backend_info
    from .prepare import ModelFiles
    from .run import parse_entries_full

    model = Path(options.model) if options.model is not None else None
    source = options.source
    # an auto row stays auto: it times the default Runtime (its backend and its path choice,
    # refined INT8 or the fp32 twin); the files it needs are those of the backend auto picks here
    chosen: Dict[str, str] = {}
    for raw in backend.split(","):
        head, _, src = raw.strip().partition("@")
        src = src.strip()
        if head.partition(":")[0].strip().lower() == "auto" and (src or source) not in chosen:
            pick = auto_backend(Path(src) if src else model, None if src else options.arch, options.threads)
            chosen[src or source] = pick
            log(f"auto chose {pick} for {src or source}")
    entries = parse_entries_full(backend, source)
    if can_start is not None:
        can_start([chosen[s] if n == "auto" else n for n, s, _ in entries])
    files: Dict[str, Any] = {}
    for name, src, _ in entries:
        if name == "auto":
            name = chosen[src]
        if src not in files:
            files[src] = ModelFiles(
                src, seed=options.seed, cache_dir=options.cache, quantize=options.quantize
            )
        kind = files[src].kind_for(backend_info(name))
        files[src].check(kind, name)
        what = files[src].conversion(kind)
        if what is not None:
            log(f"note: {name} will time {what} (--quantize)")
    return backend
