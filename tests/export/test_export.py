"""`edgeq export`: every zoo model, BatchNorm folded, ORT fp32 == torch, metadata round-trips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from edgeq.export import export_onnx, parity_inputs
from edgeq.models import list_models
from edgeq.models.checkpoint import init_checkpoint, load
from edgeq.runtime.onnx_meta import INPUT_NAME, OUTPUT_NAME, read_spec

FCN_MODELS = [m for m in list_models() if m != "vpg"]


def _check_against_torch(ckpt_path: Path, onnx_path: Path, batch: int) -> None:
    """Independent parity: the unfolded torch model vs ORT on preprocessed synthetic heightmaps."""
    ckpt = load(ckpt_path)
    spec, info = read_spec(onnx_path)
    assert spec == ckpt.spec
    assert info["precision"] == "fp32" and info["arch"] == ckpt.arch
    assert info["input_name"] == INPUT_NAME and info["output_name"] == OUTPUT_NAME
    assert info["source_sha256"] == ckpt.sha256 and info["macs_per_image"] > 0
    proto = onnx.load(str(onnx_path), load_external_data=False)
    assert not [n for n in proto.graph.node if n.op_type == "BatchNormalization"]
    x = parity_inputs(spec, batch, seed=5)  # not the exporter's own parity scene
    with torch.no_grad():
        ref = ckpt.build_model()(torch.from_numpy(x)).numpy()
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = sess.run([OUTPUT_NAME], {INPUT_NAME: x})[0]
    assert got.shape == (batch, 2, 20, 20)
    assert np.abs(got - ref).max() <= 1e-4 * (ref.max() - ref.min())


@pytest.mark.parametrize("arch", FCN_MODELS)
def test_export_fcn_zoo(arch: str, tmp_path: Path) -> None:
    ckpt = init_checkpoint(tmp_path / f"{arch}.pt", arch, seed=1)
    result = export_onnx(ckpt, tmp_path / f"{arch}.onnx", parity_batch=1)
    layers = int(arch.split("-")[2][0])  # fcn-160-4l, fcn-160-4l-w4: 4 ConvBN layers of two BNs each
    assert result.parity.ok and result.affine == 0 and result.folded == 2 * layers
    assert set(result.ops) == {"Conv", "Relu"}
    _check_against_torch(ckpt, result.path, batch=2)  # a batch size the export never ran


@pytest.mark.slow
def test_export_vpg_batch1(tmp_path: Path) -> None:
    ckpt = init_checkpoint(tmp_path / "vpg.pt", "vpg", seed=0)
    # 92.6 GMAC per image: one parity pass (the exporter's, torch vs ORT at batch 1) is enough
    result = export_onnx(ckpt, tmp_path / "vpg.onnx", parity_batch=1)
    assert result.parity.ok and result.parity.batch_sizes == [1] and result.parity.max_rel <= 1e-4
    assert result.folded == 238 and result.affine == 250  # DenseNet's pre-activation BNs -> Mul+Add
    spec, info = read_spec(result.path)
    assert spec == load(ckpt).spec and info["arch"] == "vpg" and info["macs_per_image"] == 92_615_869_440
    proto = onnx.load(str(result.path), load_external_data=False)
    assert not [n for n in proto.graph.node if n.op_type == "BatchNormalization"]


@pytest.mark.slow
def test_dynamo_exporter_gives_the_same_contract(tmp_path: Path) -> None:
    ckpt = init_checkpoint(tmp_path / "m.pt", "fcn-80-3l", seed=2)
    result = export_onnx(ckpt, tmp_path / "m.onnx", exporter="dynamo", parity_batch=2)
    assert result.info["exporter"] == "dynamo" and result.parity.ok
    assert onnx.load(str(result.path)).opset_import[0].version == 17
    _check_against_torch(ckpt, result.path, batch=2)


def test_cli_default_output_and_summary(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, run_cli) -> None:
    monkeypatch.chdir(tmp_path)
    init_checkpoint(tmp_path / "policy.pt", "fcn-80-4l", seed=0)
    code, out, err = run_cli(["export", "policy.pt", "--opset", "17"])
    assert code == 0, err
    assert (tmp_path / "export" / "policy.onnx").is_file()
    assert "parity vs torch" in out and "ok" in out.splitlines()[-1] and "0 BatchNormalization nodes" in out


@pytest.mark.parametrize(
    "args, message",
    [
        (["export", "missing.pt"], "does not exist"),
        (["export", "notes.pt"], "not a readable checkpoint"),
        (["export", "policy.pt", "-o", "out.txt"], "must end in .onnx"),
        (["export", "policy.pt", "--exporter", "dynamoo"], "did you mean 'dynamo'"),
        (["export", "policy.pt", "--opset", "9"], "opset 9 is not supported"),
    ],
)
def test_cli_errors_exit_2_and_write_nothing(
    args, message, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, run_cli
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "notes.pt").write_text("not a checkpoint")
    init_checkpoint(tmp_path / "policy.pt", "fcn-80-3l", seed=0)
    code, out, err = run_cli(args)
    assert code == 2 and message in err and err.startswith("error: ") and len(err.strip().splitlines()) == 1
    assert (
        not (tmp_path / "export").exists()
        and not list(tmp_path.glob("*.onnx"))
        and not list(tmp_path.glob(".*tmp"))
    )
