"""The backend interface: a loaded graph that maps named input arrays to named output arrays.

As Polygraphy's runners do, :meth:`Backend.infer` takes a mapping of input name to array and
returns a dict of output name to array; every input shares one leading batch axis. A decision
model has one input ``(n, 4, R, R)`` and one output ``(n, 2, o, o)`` (``n = K`` in a decision
step; fewer for the float re-scoring stage, see :mod:`edgeq.runtime.refine`), both fixed by its
spec; :func:`q_maps` runs it on one batch. A graph of several named inputs (the cells graph: crops
and masks, ``edgeq.info`` kind ``cells``) is opened the same way on any backend, its inputs and
outputs read from the library (:meth:`Backend._graph_io`).

A backend is a small class: ``__init__(model_path, spec, threads, *, name, file_info, loaded,
**options)`` loads the model, ``_infer_impl(feeds) -> {name: array}`` runs it, ``close()`` frees
it. The base constructor takes what every backend needs as explicit arguments (its table name,
the file's ``edgeq.info``, a model object the caller already read) so the user's ``**options``
hold only the options the class lists in ``OPTIONS``; :meth:`Backend._require` imports the
backend's library or raises the install hint. The base class checks feeds and outputs and says
exactly what it expected. :meth:`Backend.verify` (called right after loading) runs one probe
through the loaded model, so a graph that does not fit its spec, or that the library cannot
run, is refused at load with one line. :meth:`Backend.facts` says what runs: the file's
precision and the precision the library computes float layers at, read back from the library
(``compute``: OpenVINO's compiled ``INFERENCE_PRECISION_HINT``, ONNX Runtime's session options);
``describe()`` prints it. Heavy libraries are imported inside the subclass module, which the
table in ``edgeq.runtime.backends`` imports only when the backend is used. Torch-free, Python 3.8.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

import numpy as np

from ...errors import EdgeqError, first_line
from ..onnx_meta import INPUT_NAME, OUTPUT_NAME
from ..spec import ModelSpec

#: An input's or output's shape after the batch axis; None for a dimension the graph leaves open.
Tail = Tuple[Optional[int], ...]
Feeds = Mapping[str, np.ndarray]


class Backend:
    """Base class of all backends; see module docstring."""

    #: Keyword options this backend reads (``Runtime(path, backend, **options)``); others are refused.
    OPTIONS: Tuple[str, ...] = ()

    name = "base"

    def __init__(
        self,
        model_path: Path,
        spec: ModelSpec,
        threads: Optional[int] = None,
        *,
        name: Optional[str] = None,
        file_info: Optional[Dict[str, Any]] = None,
        loaded: Any = None,
        **options: Any,
    ) -> None:
        """``name``: the backend table's row (``ort-int8``, ``trt-fp16`` ...; default the class's);
        ``file_info``: the model file's ``edgeq.info``; ``loaded``: the model object the caller
        already read from the file (a checkpoint for the torch rows), so it is not read twice;
        ``options``: the user's options (names in ``OPTIONS``)."""
        self.model_path = Path(model_path)
        self.spec = spec
        self.threads = threads
        self.name = str(name or type(self).name)
        self.file_info: Dict[str, Any] = dict(file_info or {})
        self.loaded = loaded
        self.options = options
        #: the file's precision (``edgeq.info``) and the one the library computes float layers at
        self.precision = str(self.file_info.get("precision", "fp32"))
        self.compute = "f32"
        #: a graph of named inputs read from the library (the cells graph), not a decision model
        from . import GRAPH_KIND

        self.graph = str(self.file_info.get("kind", "")) == GRAPH_KIND
        s = spec
        #: input / output name -> shape after the batch axis (a decision model: from its spec)
        self.inputs: Dict[str, Tail] = {
            str(self.file_info.get("input_name", INPUT_NAME)): (4, s.input_size, s.input_size)
        }
        self.outputs: Dict[str, Tail] = {
            str(self.file_info.get("output_name", OUTPUT_NAME)): (2, s.output_size, s.output_size)
        }
        #: the batch range the loaded model takes: min_batch .. max_batch (None: no upper bound);
        #: ``any_batch`` false: max_batch only (an engine built for the fixed decision batch K)
        self.min_batch = 1
        self.max_batch: Optional[int] = s.num_rotations
        self.any_batch = False
        #: how ``auto`` chose this backend and what it skipped (set by the table when auto built it;
        #: :meth:`describe` appends it); "" for a backend named by the caller
        self.auto_note = ""

    def _graph_io(
        self, inputs: Sequence[Tuple[str, Sequence[Any]]], outputs: Sequence[Tuple[str, Sequence[Any]]]
    ) -> None:
        """Take the loaded graph's inputs and outputs, ``(name, dims)`` as the library reports them
        (dims: an int, or a name / None / -1 for an open axis). A decision model has one of each,
        under the graph's names with its spec's shapes; a graph (the cells graph) keeps the
        graph's own dims after the batch axis, and any batch from 1 up."""
        if not self.graph:
            if len(inputs) != 1 or len(outputs) != 1:
                raise EdgeqError(
                    f"{self.name}: '{self.model_path.name}' has {len(inputs)} inputs and {len(outputs)} "
                    "outputs; expected 1 and 1"
                )
            self.inputs = {str(inputs[0][0]): next(iter(self.inputs.values()))}
            self.outputs = {str(outputs[0][0]): next(iter(self.outputs.values()))}
            first = list(inputs[0][1])[:1]
            self.any_batch = not (first and _dim(first[0]) is not None)  # a symbolic (dynamic) batch axis
            return

        def tails(io: Sequence[Tuple[str, Sequence[Any]]]) -> Dict[str, Tail]:
            return {str(n): tuple(_dim(d) for d in list(dims)[1:]) for n, dims in io}

        self.inputs, self.outputs = tails(inputs), tails(outputs)
        self.max_batch, self.any_batch = None, True

    def expect_inputs(self, names: Sequence[str]) -> None:
        """Refuse a loaded graph whose inputs are not ``names`` (a cells graph against its geometry)."""
        if sorted(self.inputs) != sorted(names):
            raise EdgeqError(
                f"'{self.model_path.name}' takes inputs {sorted(self.inputs)}; "
                f"its geometry needs {sorted(names)}"
            )

    def _require(self, library: str) -> Any:
        """Import ``library`` for this backend, or raise MissingDependency with its install hint."""
        try:
            mod = __import__(
                library
            )  # the import statement's path (tests stand in for a missing library there)
            for part in library.split(".")[1:]:
                mod = getattr(mod, part)
            return mod
        except ImportError as e:
            from . import backend_info, missing

            top = (getattr(e, "name", None) or library).split(".")[0]
            raise missing(
                backend_info(self.name), library=top if top != library.split(".")[0] else None
            ) from None
        except Exception as e:  # noqa: BLE001 - installed but broken (OpenVINO raising RuntimeError on import)
            raise EdgeqError(
                f"{self.name}: {library} is installed but fails to import: "
                f"{type(e).__name__}: {first_line(e, limit=160)}"
            ) from None

    @property
    def input_name(self) -> str:
        """The first input (a decision model's only one)."""
        return next(iter(self.inputs))

    @property
    def output_name(self) -> str:
        """The first output (a decision model's only one)."""
        return next(iter(self.outputs))

    @property
    def input_shape(self) -> Tuple[int, int, int, int]:
        s = self.spec
        return (s.num_rotations, 4, s.input_size, s.input_size)

    @property
    def output_shape(self) -> Tuple[int, int, int, int]:
        s = self.spec
        return (s.num_rotations, 2, s.output_size, s.output_size)

    def _accepted(self, name: str) -> str:
        hi = "" if self.max_batch is None else str(self.max_batch)
        lead = f"{self.min_batch}..{hi}" if self.any_batch else str(self.max_batch)
        return f"({', '.join([lead] + ['?' if d is None else str(d) for d in self.inputs[name]])})"

    def _check_feeds(self, feeds: Feeds) -> int:
        """The shared batch of ``feeds``, each checked: the graph's input names, float32 arrays,
        the input's dims after a batch the loaded model takes."""
        if not isinstance(feeds, Mapping) or sorted(feeds) != sorted(self.inputs):
            got = sorted(feeds) if isinstance(feeds, Mapping) else type(feeds).__name__
            raise EdgeqError(f"{self.name}: received inputs {got}; expected {sorted(self.inputs)}")
        n: Optional[int] = None
        for name, tail in self.inputs.items():
            a = feeds[name]
            if not isinstance(a, np.ndarray) or a.dtype != np.float32:
                got = a.dtype if isinstance(a, np.ndarray) else type(a).__name__
                raise EdgeqError(f"{self.name}: received input '{name}' of dtype {got}; expected float32")
            batch = int(a.shape[0]) if a.ndim == len(tail) + 1 else 0
            ok = a.ndim == len(tail) + 1 and all(d is None or d == g for d, g in zip(tail, a.shape[1:]))
            ok = ok and (n is None or batch == n) and batch >= self.min_batch
            if self.max_batch is not None:
                ok = ok and batch <= self.max_batch and (self.any_batch or batch == self.max_batch)
            if not ok:
                raise EdgeqError(
                    f"{self.name}: received input '{name}' of shape {a.shape}; "
                    f"expected {self._accepted(name)}"
                    + (f" (batch {n}, as the other inputs)" if n is not None and batch != n else "")
                )
            n = batch
        assert n is not None
        return n

    def infer(self, feeds: Feeds) -> Dict[str, np.ndarray]:
        """Run the model on ``feeds`` (input name -> array, one shared batch ``n`` within the range
        the loaded model takes); returns output name -> ``(n, ...)`` float32. Checks names, shapes
        and dtypes both ways."""
        n = self._check_feeds(feeds)
        try:
            out = self._infer_impl(feeds)
        except EdgeqError:
            raise
        except Exception as e:  # the library's own exception types: one line, not a C++ trace
            raise EdgeqError(
                f"{self.name}: inference on '{self.model_path.name}' failed: {first_line(e)}"
            ) from None
        return self._check_outputs(out, n)

    def _check_outputs(self, out: Mapping[str, Any], n: int) -> Dict[str, np.ndarray]:
        got: Dict[str, np.ndarray] = {}
        for name, tail in self.outputs.items():
            a = np.asarray(out[name]) if name in out else None
            if (
                a is None
                or a.ndim != len(tail) + 1
                or a.shape[0] != n
                or any(d is not None and d != g for d, g in zip(tail, a.shape[1:]))
            ):
                shape = "nothing" if a is None else f"shape {a.shape}"
                want = (n,) + tuple("?" if d is None else d for d in tail)
                raise EdgeqError(f"{self.name}: model returned {shape} for '{name}'; expected {want}")
            got[name] = a.astype(np.float32, copy=False)
        return got

    def _infer_impl(self, feeds: Feeds) -> Mapping[str, np.ndarray]:
        raise NotImplementedError

    def _probe_feeds(self, n: int) -> Dict[str, np.ndarray]:
        return {
            k: np.zeros((n,) + tuple(d or 1 for d in t), dtype=np.float32) for k, t in self.inputs.items()
        }

    def verify(self) -> None:
        """Probe the loaded model at load: a batch of ``min_batch`` (cheap), else ``max_batch``
        (engines built for a fixed batch); every output must have the shape its spec (or graph)
        says. One-line error otherwise.

        ONNX files were already checked statically by ``read_spec`` (one input, rank 4, static
        dims); this catches what only running shows (an op the library cannot run, a spec that
        the graph's dynamic dims do not fit)."""
        first_error = ""
        any_batch = self.any_batch
        sizes = [self.min_batch] + ([self.max_batch] if self.max_batch is not None else [])
        for n in dict.fromkeys(sizes):
            self.any_batch = any_batch or n == self.min_batch
            feeds = self._probe_feeds(n)
            shapes = ", ".join(str(a.shape) for a in feeds.values())
            try:
                out = self._infer_impl(feeds)
            except MemoryError:
                raise EdgeqError(
                    f"{self.name}: not enough memory to run '{self.model_path.name}' on a {shapes} batch"
                ) from None
            except Exception as e:  # the library's own exception types
                first_error = first_error or first_line(e)
                continue
            for name, tail in self.outputs.items():
                a = np.asarray(out.get(name)) if name in out else None
                want = (n,) + tail
                if (
                    a is None
                    or len(a.shape) != len(want)
                    or any(w is not None and w != g for w, g in zip(want, a.shape))
                ):
                    have = "nothing" if a is None else str(tuple(a.shape))
                    s = self.spec
                    raise EdgeqError(
                        f"{self.name}: '{self.model_path.name}' returns {have} on a {shapes} batch; "
                        f"its spec needs {tuple('?' if w is None else w for w in want)} "
                        f"(input_size {s.input_size}, output_size {s.output_size})"
                    )
            return
        self.any_batch = any_batch
        raise EdgeqError(f"{self.name}: '{self.model_path.name}' fails a probe run at load: {first_error}")

    def close(self) -> None:
        """Release the model; the backend is unusable afterwards."""

    def facts(self) -> Dict[str, Any]:
        """What runs: the row, the file and its precision, the precision float layers compute at
        (read back from the library), threads; subclasses add their device."""
        return {
            "backend": self.name,
            "model": self.model_path.name,
            "precision": self.precision,
            "compute": self.compute,
            "threads": self.threads,
        }

    @classmethod
    def float_precision(cls) -> Optional[str]:
        """The precision this row computes float layers at on this machine, read back from its
        library without a model file (``edgeq backends --json``); None where it is not known."""
        return None

    def describe(self) -> str:
        """One line: backend, device / provider, precision, and how ``auto`` chose it (for bench
        tables and logs). Subclasses implement ``_describe_impl``."""
        text = self._describe_impl()
        return f"{text} [{self.auto_note}]" if self.auto_note else text

    def _describe_impl(self) -> str:
        return self.name

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _dim(d: Any) -> Optional[int]:
    """A fixed dimension as the library reports it, or None for an open one (a name, None, -1)."""
    return int(d) if isinstance(d, (int, np.integer)) and not isinstance(d, bool) and int(d) > 0 else None


def q_maps(backend: Backend, batch: np.ndarray) -> np.ndarray:
    """A decision model's Q maps ``(n, 2, o, o)`` on one batch ``(n, 4, R, R)``: its one input in,
    its one output out."""
    return backend.infer({backend.input_name: batch})[backend.output_name]


def flag_option(value: Any, name: str) -> bool:
    """A boolean backend option given as bool, 0/1 or a word (bench entries pass strings)."""
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("1", "true", "yes", "on"):
        return True
    if text in ("0", "false", "no", "off"):
        return False
    raise EdgeqError(f"option {name}={value!r} is not accepted; expected on/off (1/0, true/false)")
