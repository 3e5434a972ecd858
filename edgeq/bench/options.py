"""What a benchmark does (:class:`BenchOptions`): ``edgeq bench`` builds it, :func:`edgeq.bench.run_bench`
takes it whole, the recipe's and the study's ``bench`` keys are its fields, and the report's
``settings`` are its values (``dataclasses.asdict``).

The backends to time are not an option: they are ``run_bench``'s first argument; the
``KEY=VALUE`` items of each of its entries (``openvino:pin=1:threads=2``) are read and checked
here too (:func:`entry_options`), before any work.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

from ..errors import EdgeqError
from .prepare import DEFAULT_CACHE

#: the extra rows of a refined INT8 entry when none are asked for: plain INT8 and the fp32 twin alone
DEFAULT_REFINE_ROWS = ("0", "twin")
#: Runtime arguments a bench entry may set beside its backend's own options (``ort-int8:threads=2``)
ENTRY_RUNTIME_KEYS = ("threads", "refine", "refine_backend", "position")
#: the lowest accepted value of each count
LOWS = {"steps": 1, "warmup": 0, "steps_slow": 1, "scenes": 1, "per_round": 1, "seed": 0}


@dataclass(frozen=True)
class BenchOptions:
    """The options of one benchmark run; :meth:`check` says which value is wrong, in one line."""

    #: the model file to time (a checkpoint, an ONNX file, an engine); give it or ``arch``
    model: Optional[Union[str, Path]] = None
    #: a zoo architecture with initial weights, exported (and with ``quantize`` quantized) on the fly
    arch: Optional[str] = None
    #: allow an INT8 copy of an fp32 model for INT8-only backends (64 synthetic tabletops)
    quantize: bool = False
    #: timed steps per backend, in interleaved rounds
    steps: int = 100
    #: steps per backend per round (rounds = steps / per_round)
    per_round: int = 5
    #: untimed steps first
    warmup: int = 10
    #: timed steps of a backend whose first step takes more than ``slow_s``
    steps_slow: int = 3
    #: seconds of a first step beyond which a backend counts as slow
    slow_s: float = 2.0
    #: threads per backend; None: the cores this process may use
    threads: Optional[int] = None
    #: CPU-bound competitor processes run in every other phase of each round (0 or None: none)
    load: Optional[int] = None
    #: seed of the heightmaps and of ``arch``'s initial weights
    seed: int = 0
    #: synthetic heightmaps the steps cycle through
    scenes: int = 32
    #: folder for the models made on the fly
    cache: Path = DEFAULT_CACHE
    #: extra rows of each refined INT8 entry (``0``, ``twin``, ``cells``, ``K`` ...; items may hold
    #: comma-separated lists; ``none``: no extra rows); None: :data:`DEFAULT_REFINE_ROWS`
    refine_rows: Optional[Tuple[str, ...]] = None

    def check(self) -> BenchOptions:
        """The options with their values checked and normalised (``load`` a count, ``refine_rows``
        a flat tuple of checked modes); one EdgeqError naming the first bad field otherwise."""
        from ..runtime.backends import check_threads
        from ..runtime.refine import parse_request
        from .load import competitor_count

        if (self.model is None) == (self.arch is None):
            raise EdgeqError("give exactly one of model=PATH or arch=NAME", params=("model", "arch"))
        for name, low in LOWS.items():
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < low:
                raise EdgeqError(f"{name}={v!r} is not accepted; expected an int >= {low}", params=(name,))
        if isinstance(self.slow_s, bool) or not isinstance(self.slow_s, (int, float)) or not self.slow_s >= 0:
            raise EdgeqError(
                f"slow_s={self.slow_s!r} is not accepted; expected a number of seconds >= 0",
                params=("slow_s",),
            )
        if not isinstance(self.quantize, bool):
            raise EdgeqError(
                f"quantize={self.quantize!r} is not accepted; expected true or false", params=("quantize",)
            )
        check_threads(self.threads)  # the backends' one bound, before any work
        rows = DEFAULT_REFINE_ROWS if self.refine_rows is None else self.refine_rows
        if isinstance(rows, str):
            rows = (rows,)
        flat = tuple(
            v.strip()
            for item in rows
            for v in str(item).split(",")
            if v.strip() and v.strip().lower() != "none"
        )
        for v in flat:
            parse_request(v)  # the word or a count; each model's K bounds the count when resolved
        return dataclasses.replace(
            self,
            load=competitor_count(self.load),
            refine_rows=flat,
            slow_s=float(self.slow_s),
            cache=Path(self.cache),
        )

    @property
    def source(self) -> str:
        """The default model source of the entries: the model file, else the architecture."""
        return str(self.model if self.model is not None else self.arch)

    def settings(self) -> Dict[str, Any]:
        """The options as the report's ``settings`` (JSON values: paths as text, tuples as lists)."""

        def plain(v: Any) -> Any:
            return str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v

        return {k: plain(v) for k, v in dataclasses.asdict(self).items()}


def entry_options(name: str, text: str) -> Dict[str, Any]:
    """The ``KEY=VALUE`` items after a bench entry's backend ``name`` (``openvino:pin=1:threads=2``),
    checked before any work, each problem in one line: the form, the key (a Runtime argument of
    :data:`ENTRY_RUNTIME_KEYS` or an option of that backend; ``auto``'s row checks its own), and
    the values of ``threads`` (the backends' one bound, as ``--threads``) and ``refine``. Other
    values stay text, read by their backend."""
    from ..runtime.backends import backend_info
    from ..runtime.bounds import MAX_THREADS, parse_count
    from ..runtime.refine import parse_request

    out: Dict[str, Any] = {}
    for item in filter(None, text.split(":")):
        key, eq, value = (x.strip() for x in item.partition("="))
        if not eq or not key:
            raise EdgeqError(
                f"backend option '{item}' is not accepted; expected KEY=VALUE (e.g. openvino:pin=1)"
            )
        allowed = ENTRY_RUNTIME_KEYS + (
            () if name == "auto" else tuple(backend_info(name).load_class().OPTIONS)
        )
        if key not in allowed:
            raise EdgeqError(
                f"backend option '{key}' of entry '{name}' is not accepted; it accepts: {', '.join(allowed)}"
            )
        if key in out:
            raise EdgeqError(f"backend option '{key}' is given twice in entry '{name}'")
        if key == "threads":
            out[key] = parse_count(value, f"{name}:threads", 1, MAX_THREADS)
        else:
            if key == "refine":
                parse_request(value)  # the word or a count; the model's K bounds the count when resolved
            out[key] = value
    return out
