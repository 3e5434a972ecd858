"""Checkpoint file: round trip, VPG snapshots, and refusal of untrusted content."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from edgeq.errors import EdgeqError
from edgeq.models import checkpoint, create_model, default_spec, list_models, model_info
from edgeq.runtime.spec import ModelSpec

FCNS = [n for n in list_models() if n.startswith("fcn")]


@pytest.mark.parametrize("name", FCNS)
def test_save_load_identical_outputs(name: str, tmp_path: Path) -> None:
    torch.manual_seed(1)
    model = create_model(name)
    model.train()
    with torch.no_grad():  # non-trivial BN statistics so eval() differs from init
        model(torch.randn(4, 4, model_info(name).input_size, model_info(name).input_size))
    model.eval()
    spec = default_spec(name)
    path = checkpoint.save(tmp_path / "m.pt", model, name, spec, meta={"iteration": 7, "note": "x"})
    ckpt = checkpoint.load(path)
    assert ckpt.arch == name and ckpt.spec == spec and ckpt.meta == {"iteration": 7, "note": "x"}
    assert len(ckpt.sha256) == 64
    x = torch.randn(2, 4, spec.input_size, spec.input_size)
    with torch.no_grad():
        assert torch.equal(model(x), ckpt.build_model()(x))


def test_vpg_save_load(tmp_path: Path) -> None:
    torch.manual_seed(2)
    model = create_model("vpg").eval()
    # Weights are what a round trip must keep; DenseNet runs at any size, so a 128 x 128 input
    # checks them at 1/25 of the cost of VPG's 640 x 640.
    x = torch.randn(1, 4, 128, 128)
    with torch.no_grad():
        ref = model(x)
    # edgeq checkpoint
    ckpt = checkpoint.load(checkpoint.save(tmp_path / "vpg.pt", model, "vpg"))
    with torch.no_grad():
        assert torch.equal(ckpt.build_model()(x), ref)
    # a bare VPG-era snapshot: tests/models/test_vpg_snapshot.py (built without edgeq's model)


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # would create the marker file if unpickled
        return (os.system, (f"touch {self.marker}",))


def test_pickle_payload_is_refused_and_never_runs(tmp_path: Path, run_cli) -> None:
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save(
        {"format": "edgeq-checkpoint", "version": 1, "arch": "fcn-160-4l", "x": _Payload(marker)}, evil
    )
    assert not marker.exists()
    with pytest.raises(EdgeqError, match="refusing"):
        checkpoint.load(evil)
    code, out, err = run_cli(["info", evil])
    assert code == 2 and err.startswith("error: refusing") and len(err.strip().splitlines()) == 1
    assert not marker.exists()


def test_truncated_and_foreign_files_are_refused(tmp_path: Path, run_cli) -> None:
    good = checkpoint.save(tmp_path / "good.pt", create_model("fcn-80-3l"), "fcn-80-3l")
    data = good.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    (tmp_path / "text.pt").write_text("not a checkpoint\n")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    for name, pattern in (
        ("trunc.pt", "not a readable checkpoint"),
        ("text.pt", "not a readable checkpoint"),
        ("other.pt", "not an edgeq checkpoint"),
    ):
        with pytest.raises(EdgeqError, match=pattern):
            checkpoint.load(tmp_path / name)
        code, _, err = run_cli(["info", tmp_path / name])
        assert code == 2 and len(err.strip().splitlines()) == 1, err
    with pytest.raises(EdgeqError, match="does not exist"):
        checkpoint.load(tmp_path / "missing.pt")


def test_wrong_weights_for_arch_is_one_line_error(tmp_path: Path) -> None:
    model = create_model("fcn-160-4l")
    path = checkpoint.save(tmp_path / "m.pt", model, "fcn-160-4l")
    obj = torch.load(path, weights_only=True)
    obj["arch"] = "fcn-160-5l"
    obj["spec"]["arch"] = "fcn-160-5l"
    torch.save(obj, tmp_path / "tampered.pt")
    with pytest.raises(EdgeqError, match="is corrupted"):  # the digest covers arch and spec
        checkpoint.load(tmp_path / "tampered.pt")
    del obj["weights_sha256"]  # a checkpoint without a digest: accepted, then the weights do not fit
    torch.save(obj, tmp_path / "bad.pt")
    with pytest.raises(EdgeqError, match="do not fit 'fcn-160-5l'"):
        checkpoint.load(tmp_path / "bad.pt").build_model()


def test_spec_mismatch_on_save(tmp_path: Path) -> None:
    with pytest.raises(EdgeqError, match="does not match"):
        checkpoint.save(
            tmp_path / "m.pt",
            create_model("fcn-160-4l"),
            "fcn-160-4l",
            ModelSpec(arch="fcn-160-4l", input_size=80),
        )
    assert not (tmp_path / "m.pt").exists()


def test_init_is_reproducible(tmp_path: Path, run_cli) -> None:
    for name in ("a.pt", "b.pt"):
        code, out, err = run_cli(["init", "--arch", "fcn-160-4l", "-o", tmp_path / name, "--seed", "3"])
        assert code == 0, err
    a, b = checkpoint.load(tmp_path / "a.pt"), checkpoint.load(tmp_path / "b.pt")
    assert all(torch.equal(a.state_dict[k], b.state_dict[k]) for k in a.state_dict)
    assert a.meta["init_seed"] == 3 and a.spec.input_size == 160 and a.spec.num_rotations == 16
    code, _, err = run_cli(["init", "--arch", "fcn-999", "-o", tmp_path / "c.pt"])
    assert code == 2 and "valid:" in err and not (tmp_path / "c.pt").exists()
