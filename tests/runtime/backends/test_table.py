"""The backend table: names, lazy imports, auto choice, precision checks, missing libraries."""

from __future__ import annotations

import builtins
import importlib

import pytest

from edgeq.errors import EdgeqError, MissingDependency
from edgeq.runtime import backends
from edgeq.runtime.backends.base import Backend


def test_table_rows() -> None:
    names = [b.name for b in backends.BACKENDS]
    for want in (
        "torch",
        "vpg-loop",
        "ort-fp32",
        "ort-int8",
        "openvino",
        "trt-fp16",
        "trt-int8",
        "torch2trt",
    ):
        assert want in names
    assert len(set(names)) == len(names)
    rows = {b.name: b for b in backends.BACKENDS}
    assert (rows["trt-int8"].module, rows["trt-int8"].cls, rows["trt-int8"].extra) == (
        "tensorrt_backend",
        "TensorRTBackend",
        "tensorrt",
    )
    assert (rows["torch2trt"].module, rows["torch2trt"].cls) == ("torch2trt_backend", "Torch2TRTBackend")
    assert rows["openvino"].extra == "openvino"


@pytest.mark.parametrize("name", ["torch", "vpg-loop", "ort-fp32", "ort-int8", "openvino"])
def test_backend_modules_import_without_their_library(name: str) -> None:
    cls = backends.backend_info(name).load_class()
    assert issubclass(cls, Backend)
    mod = importlib.import_module(cls.__module__)
    source = open(mod.__file__).read()
    # the heavy library is imported inside the class, never at module level
    lib = backends.backend_info(name).library
    assert f"\nimport {lib}" not in source and f"\nfrom {lib}" not in source


def test_unknown_name() -> None:
    with pytest.raises(EdgeqError, match="unknown backend 'openvin'; did you mean 'openvino'"):
        backends.backend_info("openvin").load_class()


def test_auto_choice(onnx_path, int8_path, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("EDGEQ_AUTOTUNE", "off")  # the rule order (the measured order: test_autotune.py)
    assert backends.choose("auto", onnx_path).info.name == "openvino"
    assert backends.choose("auto", int8_path).info.name == "openvino"
    monkeypatch.setattr(
        backends.BackendInfo, "available", lambda self: self.library in ("onnxruntime", "torch")
    )
    assert backends.choose("auto", onnx_path).info.name == "ort-fp32"
    assert backends.choose("auto", int8_path).info.name == "ort-int8"
    assert backends.choose("auto", tmp_path / "x.pt").info.name == "torch"
    with pytest.raises(EdgeqError, match="cannot choose a backend"):
        backends.choose("auto", tmp_path / "x.h5")


def test_precision_mismatch_is_explained(onnx_path, int8_path) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(
        EdgeqError, match=r"ort-int8 runs int8-qdq models but 'tiny.onnx' is fp32.*backend=ort-fp32"
    ):
        backends.open_backend("ort-int8", onnx_path)
    with pytest.raises(
        EdgeqError, match=r"ort-fp32 runs fp32 models but 'tiny.int8.onnx' is int8-qdq.*backend=ort-int8"
    ):
        backends.open_backend("ort-fp32", int8_path)


@pytest.mark.parametrize(
    "name, lib, extra", [("openvino", "openvino", "openvino"), ("ort-fp32", "onnxruntime", None)]
)
def test_missing_library(name, lib, extra, onnx_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from edgeq.runtime.onnx_meta import read_spec

    spec, info = read_spec(onnx_path)
    real_import = builtins.__import__

    def fake(mod, *args, **kwargs):  # type: ignore[no-untyped-def]
        if mod == lib or mod.startswith(lib + "."):
            raise ImportError(f"No module named '{mod}'")
        return real_import(mod, *args, **kwargs)

    cls = backends.backend_info(name).load_class()  # importing the module is fine without the library
    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(MissingDependency) as e:
        cls(onnx_path, spec, None, name=name, file_info=info)
    msg = str(e.value)
    assert lib in msg and "\n" not in msg
    assert (f"pip install 'edgeq[{extra}]'" in msg) if extra else ("pip install onnxruntime" in msg)


def _without_torch(monkeypatch: pytest.MonkeyPatch) -> None:
    """No checkpoint reader registered yet, and ``import torch`` failing (a runtime-only install)."""
    import sys

    from edgeq import providers

    monkeypatch.setattr(providers, "_REGISTERED", {})
    monkeypatch.delitem(sys.modules, "edgeq.models.checkpoint", raising=False)
    real_import = builtins.__import__

    def fake(mod, *args, **kwargs):  # type: ignore[no-untyped-def]
        if mod == "torch" or mod.startswith("torch."):
            raise ImportError("No module named 'torch'", name="torch")
        return real_import(mod, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake)


def test_missing_torch_for_checkpoint(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "m.pt"
    path.write_bytes(b"x")
    _without_torch(monkeypatch)
    with pytest.raises(MissingDependency, match=r"torch is not installed .*edgeq\[tools\]"):
        backends.open_backend("torch", path)


# -- the toolchain registers what the runtime calls (edgeq.providers) ---------------------------
def test_a_checkpoint_opens_through_the_reader_the_toolchain_registered(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """The runtime never imports edgeq.models: the package top's finder does, on the first .pt."""
    pytest.importorskip("torch")
    import sys

    import edgeq.models
    from edgeq import providers
    from edgeq.models.checkpoint import init_checkpoint

    path = init_checkpoint(tmp_path / "m.pt", "fcn-160-4l")
    monkeypatch.setattr(providers, "_REGISTERED", {})
    monkeypatch.delitem(sys.modules, "edgeq.models.checkpoint")  # as in a process that never imported it
    monkeypatch.delattr(edgeq.models, "checkpoint")  # both put back after the test
    backend, spec, info = backends.open_backend("torch", path)
    try:
        assert spec.arch == "fcn-160-4l" and info == {"precision": "fp32"}
        assert providers.get("checkpoint") is sys.modules["edgeq.models.checkpoint"].load
    finally:
        backend.close()


def test_no_registered_reader_is_one_line_naming_what_to_import(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from edgeq import providers

    path = tmp_path / "m.pt"
    path.write_bytes(b"x")
    monkeypatch.setattr(providers, "_REGISTERED", {})
    monkeypatch.setattr(providers, "_FINDERS", [])  # the package top's finder gone: nothing registers it
    with pytest.raises(EdgeqError) as e:
        backends.open_backend("torch", path)
    msg = str(e.value)
    assert "\n" not in msg and "needs a reader of edgeq checkpoints" in msg
    assert "edgeq.models.checkpoint" in msg
    assert "pip install 'edgeq[tools]'" in msg


def test_providers_refuse_unknown_roles_and_ask_each_finder_once_per_miss(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from edgeq import providers

    asked: list = []
    monkeypatch.setattr(providers, "_REGISTERED", {})
    monkeypatch.setattr(providers, "_FINDERS", [])
    providers.add_finder(lambda role: asked.append(role))
    providers.add_finder(lambda role: providers.register(role, len))
    assert providers.get("torch2trt") is len and asked == ["torch2trt"]
    assert providers.get("torch2trt") is len and asked == ["torch2trt"]  # registered: no finder asked again
    with pytest.raises(ValueError, match="unknown provider role 'onnx'"):
        providers.get("onnx")
    with pytest.raises(TypeError):
        providers.register("checkpoint", "edgeq.models.checkpoint:load")


# -- one auto rule: the row chosen is the row checked and built ---------------------------------
def _measured_first(monkeypatch: pytest.MonkeyPatch, first: str) -> None:
    """autotune's order with ``first`` ahead of the other CPU rows (as a measurement could give)."""
    from edgeq.runtime.backends import autotune

    def tuned(model_path, infos, threads, options, create):  # type: ignore[no-untyped-def]
        infos = list(infos)
        return sorted(infos, key=lambda i: i.name != first), f"measured: {first} fastest"

    monkeypatch.setattr(autotune, "tuned_order", tuned)


def test_choose_and_create_agree_and_the_options_are_checked_on_the_row_built(  # type: ignore[no-untyped-def]
    int8_path, monkeypatch
) -> None:
    pytest.importorskip("openvino")
    _measured_first(monkeypatch, "ort-int8")  # the rule order says openvino; the measurement ort-int8
    choice = backends.choose("auto", int8_path)
    assert choice.info.name == "ort-int8"
    assert choice.note.startswith("auto chose ort-int8 (measured: ort-int8 fastest)")
    backend, _, _ = backends.open_backend("auto", int8_path, spin=True)  # an ORT option: the row built
    try:
        assert backend.name == "ort-int8" and backend.spin
        assert backend.describe().endswith(f"[{choice.note}]") and backend.auto_note == choice.note
    finally:
        backend.close()
    with pytest.raises(EdgeqError) as e:
        backends.open_backend("auto", int8_path, pin=True)  # OpenVINO's option; auto builds ort-int8
    assert str(e.value) == "unknown option(s) pin for backend 'ort-int8'; it accepts: cpu_only, spin"
    with pytest.raises(EdgeqError, match=r"^unknown option\(s\) pin for backend 'ort-int8'"):
        backends.choose("auto", int8_path, options={"pin": True})
    accepts = r"it accepts: device, pin, streams$"
    with pytest.raises(EdgeqError, match=r"^unknown option\(s\) devcie for backend 'openvino'; " + accepts):
        backends.open_backend("openvino", int8_path, devcie="CPU")
    assert not any(hasattr(backends, n) for n in ("create", "resolve", "get_backend", "list_backends"))


def test_a_row_that_fails_to_start_is_skipped_and_said(int8_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    _measured_first(monkeypatch, "openvino")
    monkeypatch.setattr(
        backends.BackendInfo,
        "why_not",
        lambda self: "no CUDA device found" if self.name == "trt-int8" else None,
    )
    monkeypatch.setattr(backends.BackendInfo, "available", lambda self: self.name != "openvino")
    choice = backends.choose("auto", int8_path)
    assert choice.info.name == "ort-int8"
    assert choice.note.endswith(
        "; skipped openvino (openvino not installed); trt-int8 (no CUDA device found)"
    )
    backend, _, _ = backends.open_backend("auto", int8_path)
    try:
        assert backend.name == "ort-int8" and backend.auto_note == choice.note
    finally:
        backend.close()
    monkeypatch.setattr(backends.BackendInfo, "available", lambda self: False)
    none = r"^no backend can run 'tiny.int8.onnx' here: openvino \(openvino not installed\); trt-int8"
    with pytest.raises(EdgeqError, match=none):
        backends.choose("auto", int8_path)


def test_with_no_file_yet_auto_follows_the_rule_of_the_kind(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setattr(backends.BackendInfo, "available", lambda self: self.library == "onnxruntime")
    choice = backends.choose("auto", None, kind=backends.FP32)
    assert choice.info.name == "ort-fp32"
    assert choice.note == "auto chose ort-fp32; skipped openvino (openvino not installed)"
    with pytest.raises(EdgeqError, match="unknown file kind"):
        backends.choose("auto", None, kind="h5")


def test_threads_are_checked_once_before_any_work(int8_path) -> None:  # type: ignore[no-untyped-def]
    for bad in (0, 10**9, True, 2.5):
        with pytest.raises(EdgeqError, match="threads"):
            backends.check_threads(bad)
        with pytest.raises(EdgeqError, match="threads"):
            backends.open_backend("ort-int8", int8_path, threads=bad)
    backends.check_threads(None)
    backends.check_threads(2)
