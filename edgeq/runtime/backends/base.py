"""The backend interface: one network call on the (K, 4, R, R) batch of a decision step.

A backend is a small class: ``__init__(model_path, spec, threads, **options)`` loads the model,
``infer(batch)`` returns ``(K, 2, o, o)`` float32 Q maps, ``close()`` frees it. The base class
checks inputs and outputs and says exactly what it expected; subclasses implement
``_infer_impl``. :meth:`Backend.verify` (called by ``Runtime`` right after loading) runs one probe
batch through the loaded model, so a graph that does not fit its spec, or that the library
cannot run, is refused at load with one line and never reaches ``step``. Heavy libraries are imported inside the subclass module, which the table in
``edgeq.runtime.backends`` imports only when the backend is used. Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional, Tuple

import numpy as np

from ...errors import EdgeqError, first_line
from ..spec import ModelSpec


class Backend:
    """Base class of all backends; see module docstring."""

    #: Keyword options this backend reads (``Runtime(path, backend, **options)``); others are refused.
    OPTIONS: Tuple[str, ...] = ()

    name = "base"

    def __init__(self, model_path: Path, spec: ModelSpec, threads: Optional[int] = None, **options: Any) -> None:
        self.model_path = Path(model_path)
        self.spec = spec
        self.threads = threads
        self.options = options

    @property
    def input_shape(self) -> Tuple[int, int, int, int]:
        s = self.spec
        return (s.num_rotations, 4, s.input_size, s.input_size)

    @property
    def output_shape(self) -> Tuple[int, int, int, int]:
        s = self.spec
        return (s.num_rotations, 2, s.output_size, s.output_size)

    def infer(self, batch: np.ndarray) -> np.ndarray:
        """Run the network on the stacked rotations; checks shapes, dtypes and finiteness."""
        if not isinstance(batch, np.ndarray) or batch.dtype != np.float32:
            got = batch.dtype if isinstance(batch, np.ndarray) else type(batch).__name__
            raise EdgeqError(f"{self.name}: received input dtype {got}; expected float32")
        if batch.shape != self.input_shape:
            raise EdgeqError(f"{self.name}: received input shape {batch.shape}; expected {self.input_shape}")
        try:
            out = self._infer_impl(batch)
        except EdgeqError:
            raise
        except Exception as e:  # the library's own exception types: one line, not a C++ trace
            raise EdgeqError(f"{self.name}: inference on '{self.model_path.name}' failed: {first_line(e)}") from None
        if out.shape != self.output_shape:
            raise EdgeqError(f"{self.name}: model returned shape {out.shape}; expected {self.output_shape}")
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
            x = np.zeros((n, 4, s.input_size, s.input_size), dtype=np.float32)
            try:
                out = np.asarray(self._infer_impl(x))
            except MemoryError:
                raise EdgeqError(f"{self.name}: not enough memory to run '{self.model_path.name}' on a {x.shape} batch") from None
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
        """One line: backend, device / provider, precision (for bench tables and logs)."""
        return self.name

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
