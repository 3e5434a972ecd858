"""VPG's own snapshot files (``snapshot-*.reinforcement.pth``) wherever a checkpoint goes.

VPG saved ``torch.save(model.state_dict(), 'snapshot-%06d.reinforcement.pth')`` with the
torchvision of its day (dense-layer keys ``norm.1``, no ``num_batches_tracked``, legacy
non-zip serialisation); newer forks save the current key style. Both must load, under the
``.pth`` name, in the Runtime's torch backends, ``edgeq info`` and the benchmark's file
preparation, and a state dict of another network must fail in one line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict

import pytest

torch = pytest.importorskip("torch")

from edgeq.errors import EdgeqError  # noqa: E402
from edgeq.models import create_model  # noqa: E402
from edgeq.runtime import Runtime  # noqa: E402
from edgeq.runtime.backends import choose  # noqa: E402


def _old_style(state: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """VPG-era torchvision names: ``denselayer1.norm1.weight`` -> ``denselayer1.norm.1.weight``."""
    out = {}
    for k, v in state.items():
        if k.endswith("num_batches_tracked"):
            continue
        if "denselayer" in k:
            for a in ("norm1", "norm2", "relu1", "relu2", "conv1", "conv2"):
                k = k.replace(f".{a}.", f".{a[:-1]}.{a[-1]}.")
        out[k] = v
    return out


@pytest.fixture(scope="module")
def vpg(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    torch.manual_seed(3)
    model = create_model("vpg").eval()
    d = tmp_path_factory.mktemp("vpg")
    old = d / "snapshot-000400.reinforcement.pth"
    torch.save(_old_style(model.state_dict()), old, _use_new_zipfile_serialization=False)
    new = d / "snapshot-backup.reinforcement.pth"
    torch.save(model.state_dict(), new)
    return model, [old, new]


@pytest.mark.slow
def test_runtime_loads_vpg_snapshots(vpg) -> None:  # type: ignore[no-untyped-def]
    model, (old, new) = vpg
    x = torch.randn(1, 4, 64, 64)  # DenseNet runs at any size: weights checked at a fraction of 640's cost
    with torch.no_grad():
        ref = model(x)
    assert choose("auto", old).info.name == "torch"
    assert choose("auto", old.with_suffix(".pt")).info.name == "torch"
    for path, backend in ((old, "torch"), (new, "torch"), (old, "vpg-loop")):
        rt = Runtime(path, backend=backend)
        assert rt.spec.arch == "vpg" and rt.spec.input_size == 640
        with torch.no_grad():
            assert torch.equal(rt.backend.model(x), ref), path.name
        rt.close()


@pytest.mark.slow
def test_info_and_bench_take_pth(vpg, run_cli) -> None:  # type: ignore[no-untyped-def]
    from edgeq.bench.prepare import PT, ModelFiles

    _, files = vpg
    code, out, err = run_cli(["info", files[0]])
    assert code == 0, err
    assert "vpg" in out.lower()
    assert ModelFiles(files[0]).get(PT) == files[0]


def test_state_dict_of_another_model_is_one_line(tmp_path: Path, run_cli) -> None:  # type: ignore[no-untyped-def]
    other = tmp_path / "resnet.pth"
    torch.save({"conv1.weight": torch.zeros(8, 3, 3, 3), "fc.bias": torch.zeros(10)}, other)
    with pytest.raises(
        EdgeqError,
        match=r"not an edgeq checkpoint.*state dict of another model \(keys "
        r"'conv1.weight'.*reinforcement_net",
    ):
        Runtime(other, backend="torch")
    code, out, err = run_cli(["info", other])
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_incomplete_vpg_snapshot_is_one_line(vpg, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    model, _ = vpg
    state = dict(model.state_dict())
    state.pop("graspnet.grasp-conv1.weight")
    bad = tmp_path / "cut.reinforcement.pth"
    torch.save(state, bad)
    with pytest.raises(EdgeqError, match=r"weights do not fit 'vpg'.*grasp-conv1") as e:
        Runtime(bad, backend="torch")
    assert "\n" not in str(e.value)
