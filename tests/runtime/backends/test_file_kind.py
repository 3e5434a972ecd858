"""One file-kind rule for the backend table: ``auto`` (``candidates`` and ``choose``) and the
named rows agree on what a ``.pt``, ``.pth``, ``.onnx`` or ``.engine`` file is."""

from __future__ import annotations

from pathlib import Path

import pytest

from edgeq.errors import EdgeqError
from edgeq.runtime import backends
from edgeq.runtime.spec import ModelSpec
from edgeq.runtime.trt.engine_info import EngineInfo, write_engine_info

SPEC = ModelSpec(arch="tiny", input_size=80, heightmap_size=(64, 64))
SUFFIX_OF_KIND = {
    ".pt": (".pt", ".pth"),
    backends.FP32: (".onnx",),
    backends.INT8: (".onnx",),
    "engine-fp16": (".engine",),
    "engine-int8": (".engine",),
    "engine-fp32": (".engine",),
}


def _engine(path: Path, precision: str) -> Path:
    path.write_bytes(b"not a real engine")
    write_engine_info(
        path,
        EngineInfo(
            trt_version="8.5.2.2",
            device_name="Xavier",
            compute_capability="7.2",
            precision=precision,
            int8_mode="explicit" if precision == "int8" else None,
            dla_core=None,
            spec=SPEC.to_dict(),
            source_onnx_sha256="ab" * 32,
            edgeq_version="0.1.0",
            input_shape=[16, 4, 80, 80],
            calibration={},
        ),
    )
    return path


def test_a_vpg_snapshot_pth_is_a_checkpoint_for_auto_and_for_named_rows(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pth, pt = tmp_path / "snapshot-000100.reinforcement.pth", tmp_path / "m.pt"
    assert backends.file_kind(pth) == backends.file_kind(pt) == ".pt"
    assert (
        [b.name for b in backends.candidates(pth)] == [b.name for b in backends.candidates(pt)] == ["torch"]
    )
    monkeypatch.setattr(backends.BackendInfo, "available", lambda self: self.library == "torch")
    assert backends.choose("auto", pth).info.name == backends.choose("torch", pth).info.name == "torch"


def test_every_row_auto_names_loads_files_of_that_kind() -> None:
    assert set(backends.AUTO_ORDER) == set(SUFFIX_OF_KIND)
    for kind, names in backends.AUTO_ORDER.items():
        for name in names:
            info = backends.backend_info(name)
            assert set(SUFFIX_OF_KIND[kind]) <= set(info.suffixes), (kind, name)
            assert kind.startswith((".pt", "engine")) or kind in info.precisions, (kind, name)
    assert {s for b in backends.BACKENDS for s in b.suffixes} == set(backends.MODEL_FILES)


def test_an_engine_runs_at_the_precision_its_sidecar_states(tmp_path: Path) -> None:
    fp16, int8 = _engine(tmp_path / "a.engine", "fp16"), _engine(tmp_path / "b.engine", "int8")
    assert [b.name for b in backends.candidates(fp16)] == ["trt-fp16"]
    assert [b.name for b in backends.candidates(int8)] == ["trt-int8"]
    with pytest.raises(EdgeqError, match="does not exist"):
        backends.candidates(tmp_path / "c.engine")  # no sidecar: said in one line, not guessed


def test_other_files_are_refused_naming_every_kind(tmp_path: Path) -> None:
    with pytest.raises(
        EdgeqError, match=r"cannot choose a backend for 'm.h5'; give a \.pt, \.pth, \.onnx, \.engine file"
    ):
        backends.candidates(tmp_path / "m.h5")
    with pytest.raises(EdgeqError, match="cannot choose a backend"):
        backends.choose("auto", tmp_path / "m.h5")
