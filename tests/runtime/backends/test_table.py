"""The backend table: names, lazy imports, auto choice, precision checks, missing libraries."""

from __future__ import annotations

import builtins
import importlib

import pytest

from edgeq.errors import EdgeqError, MissingDependency
from edgeq.runtime import backends
from edgeq.runtime.backends.base import Backend


def test_table_rows() -> None:
    names = [b.name for b in backends.list_backends()]
    for want in ("torch", "vpg-loop", "ort-fp32", "ort-int8", "openvino", "trt-fp16", "trt-int8", "torch2trt"):
        assert want in names
    assert len(set(names)) == len(names)
    rows = {b.name: b for b in backends.list_backends()}
    assert (rows["trt-int8"].module, rows["trt-int8"].cls, rows["trt-int8"].extra) == ("tensorrt_backend", "TensorRTBackend", "tensorrt")
    assert (rows["torch2trt"].module, rows["torch2trt"].cls) == ("torch2trt_backend", "Torch2TRTBackend")
    assert rows["openvino"].extra == "openvino"


@pytest.mark.parametrize("name", ["torch", "vpg-loop", "ort-fp32", "ort-int8", "openvino"])
def test_backend_modules_import_without_their_library(name: str) -> None:
    cls = backends.get_backend(name)
    assert issubclass(cls, Backend)
    mod = importlib.import_module(cls.__module__)
    source = open(mod.__file__).read()
    # the heavy library is imported inside the class, never at module level
    lib = backends.backend_info(name).library
    assert f"\nimport {lib}" not in source and f"\nfrom {lib}" not in source


def test_unknown_name() -> None:
    with pytest.raises(EdgeqError, match="unknown backend 'openvin'; did you mean 'openvino'"):
        backends.get_backend("openvin")


def test_auto_choice(onnx_path, int8_path, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    assert backends.resolve("auto", onnx_path).name == "openvino"
    assert backends.resolve("auto", int8_path).name == "openvino"
    monkeypatch.setattr(backends.BackendInfo, "available", lambda self: self.library in ("onnxruntime", "torch"))
    assert backends.resolve("auto", onnx_path).name == "ort-fp32"
    assert backends.resolve("auto", int8_path).name == "ort-int8"
    assert backends.resolve("auto", tmp_path / "x.pt").name == "torch"
    with pytest.raises(EdgeqError, match="cannot choose a backend"):
        backends.resolve("auto", tmp_path / "x.h5")


def test_precision_mismatch_is_explained(onnx_path, int8_path) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(EdgeqError, match=r"ort-int8 runs int8-qdq models but 'tiny.onnx' is fp32.*--backend ort-fp32"):
        backends.create("ort-int8", onnx_path)
    with pytest.raises(EdgeqError, match=r"ort-fp32 runs fp32 models but 'tiny.int8.onnx' is int8-qdq.*--backend ort-int8"):
        backends.create("ort-fp32", int8_path)


@pytest.mark.parametrize("name, lib, extra", [("openvino", "openvino", "openvino"), ("ort-fp32", "onnxruntime", None)])
def test_missing_library(name, lib, extra, onnx_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from edgeq.runtime.onnx_meta import read_spec

    spec, info = read_spec(onnx_path)
    real_import = builtins.__import__

    def fake(mod, *args, **kwargs):  # type: ignore[no-untyped-def]
        if mod == lib or mod.startswith(lib + "."):
            raise ImportError(f"No module named '{mod}'")
        return real_import(mod, *args, **kwargs)

    cls = backends.get_backend(name)  # importing the module is fine without the library
    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(MissingDependency) as e:
        cls(onnx_path, spec, None, name=name, file_info=info)
    msg = str(e.value)
    assert lib in msg and "\n" not in msg
    assert (f"pip install 'edgeq[{extra}]'" in msg) if extra else ("pip install onnxruntime" in msg)


def test_missing_torch_for_checkpoint(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import sys

    path = tmp_path / "m.pt"
    path.write_bytes(b"x")
    monkeypatch.delitem(sys.modules, "edgeq.models.checkpoint", raising=False)
    real_import = builtins.__import__

    def fake(mod, *args, **kwargs):  # type: ignore[no-untyped-def]
        if mod == "torch" or mod.startswith("torch."):
            raise ImportError("No module named 'torch'")
        return real_import(mod, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(MissingDependency, match=r"torch is not installed .*edgeq\[tools\]"):
        backends.create("torch", path)
