"""The backend interface: one network call on the (K, 4, R, R) batch of a decision step.

A backend is a small class: ``__init__(model_path, spec, threads, *, name, file_info, loaded,
**options)`` loads the model, ``infer(batch)`` returns ``(n, 2, o, o)`` float32 Q maps for a batch
of ``n`` rotations (``n = K`` in a decision step; fewer for the float re-scoring stage, see
:mod:`edgeq.runtime.refine`), ``close()`` frees it. The base constructor takes what every backend
needs as explicit arguments (its table name, the file's ``edgeq.info``, a model object the caller
already read) so the user's ``**options`` hold only the options the class lists in ``OPTIONS``;
:meth:`Backend._require` imports the backend's library or raises the install hint. The base class
checks inputs and outputs and says exactly what it expected; subclasses implement
``_infer_impl`` (and ``_describe_impl``: ``describe()`` adds how ``auto`` chose the backend).
:meth:`Backend.verify` (called by ``Runtime`` right after loading) runs one probe batch through
the loaded model, so a graph that does not fit its spec, or that the library cannot run, is
refused at load with one line and never reaches ``step``. Heavy libraries are imported inside the
subclass module, which the table in ``edgeq.runtime.backends`` imports only when the backend is
used. Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np

from ...errors import EdgeqError, first_line
from ..spec import ModelSpec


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
        #: whether the loaded model runs any batch 1..K (known after :meth:`verify`, or set by a
        #: subclass from the graph); engines built for a fixed batch take K only, and a float
        #: re-scoring stage then pads its batch to K.
        self.any_batch = False
        #: how ``auto`` chose this backend and what it skipped (set by the table when auto built it;
        #: :meth:`describe` appends it); "" for a backend named by the caller
        self.auto_note = ""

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
    def input_shape(self) -> Tuple[int, int, int, int]:
        s = self.spec
        return (s.num_rotations, 4, s.input_size, s.input_size)

    @property
    def output_shape(self) -> Tuple[int, int, int, int]:
        s = self.spec
        return (s.num_rotations, 2, s.output_size, s.output_size)

    def infer(self, batch: np.ndarray) -> np.ndarray:
        """Run the network on ``n`` stacked rotations ``(n, 4, R, R)``, 1 <= n <= K (K only when
        ``any_batch`` is false); returns ``(n, 2, o, o)``. Checks shapes and dtypes."""
        if not isinstance(batch, np.ndarray) or batch.dtype != np.float32:
            got = batch.dtype if isinstance(batch, np.ndarray) else type(batch).__name__
            raise EdgeqError(f"{self.name}: received input dtype {got}; expected float32")
        full = self.input_shape
        n = batch.shape[0] if batch.ndim == 4 else 0
        if batch.shape[1:] != full[1:] or not 1 <= n <= full[0] or (n != full[0] and not self.any_batch):
            accepted = f"(1..{full[0]}, {full[1]}, {full[2]}, {full[3]})" if self.any_batch else str(full)
            raise EdgeqError(f"{self.name}: received input shape {batch.shape}; expected {accepted}")
        try:
            out = self._infer_impl(batch)
        except EdgeqError:
            raise
        except Exception as e:  # the library's own exception types: one line, not a C++ trace
            raise EdgeqError(
                f"{self.name}: inference on '{self.model_path.name}' failed: {first_line(e)}"
            ) from None
        want = (n,) + self.output_shape[1:]
        if out.shape != want:
            raise EdgeqError(f"{self.name}: model returned shape {out.shape}; expected {want}")
        return out.astype(np.float32, copy=False)

    def _infer_impl(self, batch: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def verify(self) -> None:
        """Probe the loaded model at load: a batch of 1 (cheap), else the full K batch (engines
        built for a fixed batch); the output must be ``(n, 2, o, o)``. One-line error otherwise.

        ONNX files were already checked statically by ``read_spec`` (one input, rank 4, static
        dims); this catches what only running shows (an op the library cannot run, a spec that
        the graph's dynamic dims do not fit)."""
        s = self.spec
        first_error = ""
        for n in dict.fromkeys((1, s.num_rotations)):
            self.any_batch = n == 1
            x = np.zeros((n, 4, s.input_size, s.input_size), dtype=np.float32)
            try:
                out = np.asarray(self._infer_impl(x))
            except MemoryError:
                raise EdgeqError(
                    f"{self.name}: not enough memory to run '{self.model_path.name}' on a {x.shape} batch"
                ) from None
            except Exception as e:  # the library's own exception types
                first_error = first_error or first_line(e)
                continue
            want = (n, 2, s.output_size, s.output_size)
            if tuple(out.shape) != want:
                raise EdgeqError(
                    f"{self.name}: '{self.model_path.name}' returns {tuple(out.shape)} on a {x.shape} batch; "
                    f"its spec needs {want} (input_size {s.input_size}, output_size {s.output_size})"
                )
            return
        raise EdgeqError(f"{self.name}: '{self.model_path.name}' fails a probe run at load: {first_error}")

    def close(self) -> None:
        """Release the model; the backend is unusable afterwards."""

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
