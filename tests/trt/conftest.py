"""Fixtures of the TensorRT tests: the committed tiny ONNX files and strict TensorRT mocks per version."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path
from typing import Any, Callable, Iterator

import pytest

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
sys.path.insert(0, str(Path(__file__).resolve().parent))


@pytest.fixture
def tiny_onnx(tmp_path: Path) -> Path:
    """A copy of the committed fp32 FCN 160-4L-spec ONNX (no torch, no onnx needed)."""
    return Path(shutil.copy(FIXTURES / "tiny-160.onnx", tmp_path / "tiny-160.onnx"))


@pytest.fixture
def tiny_qdq(tmp_path: Path) -> Path:
    """A copy of the committed QDQ INT8 ONNX of the same model."""
    return Path(shutil.copy(FIXTURES / "tiny-160.int8.onnx", tmp_path / "tiny-160.int8.onnx"))


def _reset_polygraphy_trt() -> None:
    """Forget the TensorRT module Polygraphy's lazy imports cached (a new mock per test)."""
    for name, mod in list(sys.modules.items()):
        if not name.startswith("polygraphy") or mod is None:
            continue
        for value in list(vars(mod).values()):
            if type(value).__name__ == "LazyModule":
                object.__setattr__(value, "module", None)


class _FakePolygraphyCuda:
    """Polygraphy's CUDA wrapper over host memory (its calibrator copies batches with it)."""

    def __init__(self, cudart: Any) -> None:
        self.cudart = cudart
        self.copies: list = []

    def malloc(self, n: int) -> int:
        import ctypes

        ref = ctypes.c_void_p()
        self.cudart.cudaMalloc(ctypes.byref(ref), n)
        return int(ref.value)

    def free(self, ptr: int) -> None:
        self.cudart.cudaFree(ptr)

    def memcpy(self, dst: int, src: int, nbytes: Any, kind: int, stream_ptr: Any = None) -> None:
        import ctypes

        n = int(getattr(nbytes, "value", nbytes))
        ctypes.memmove(dst, src, n)
        self.copies.append((dst, n, kind))

    def create_stream(self) -> int:
        return 1

    def stream_synchronize(self, ptr: int) -> None:
        return None

    def destroy_stream(self, ptr: int) -> None:
        return None


@pytest.fixture
def trt_world(monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[..., Any]]:
    """``trt_world(version, **kw)``: install the strict mock of that TensorRT (and a fake CUDA)."""
    from surface_mock import FakeCudart, TrtWorld

    from edgeq.runtime.trt import compat

    def install(version: str, cudart: Any = None, **kw: Any) -> TrtWorld:
        world = TrtWorld(version, **kw)
        world.cudart = cudart if cudart is not None else FakeCudart()
        monkeypatch.setitem(sys.modules, "tensorrt", world.trt)
        monkeypatch.setattr(compat, "load_cudart", lambda purpose="": world.cudart)
        _reset_polygraphy_trt()
        try:
            import polygraphy.cuda.cuda as pg_cuda

            world.pg_cuda = _FakePolygraphyCuda(world.cudart)
            monkeypatch.setattr(pg_cuda, "G_CUDA", world.pg_cuda)
        except ImportError:
            pass
        return world

    yield install
    _reset_polygraphy_trt()
