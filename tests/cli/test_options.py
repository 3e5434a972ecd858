"""One option set: each shared option declared alike on every command, and a command's options
reaching the library's options dataclass field by field (each given a value other than its
default, compared with the dataclass written out by hand)."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Tuple

import pytest

from edgeq.cli.common import REFINE_RUN_HELP, library_options

from .test_contract import FIX, _leaves

#: flag -> (every spelling of the option, its default on every command that takes it)
SHARED = {
    "--json": (["--json"], [None]),
    "--output": (["-o", "--output"], None),  # the default is the command's own output
    "--backend": (["--backend", "-b"], ["auto"]),
    "--threads": (["--threads"], [None]),
    "--seed": (["--seed"], [0, None]),  # None: the command says its default (0) in its help
    "--plot": (["--plot"], [None]),
    "--progress": (["--progress", "--no-progress"], [True]),
}
#: The commands that run a model and take its refinement mode.
RUNS_A_MODEL = (["compare"], ["evaluate"], ["loop"], ["ros1"], ["sim", "show"])


class Captured(Exception):
    """Raised by a stand-in for the library call, carrying what the command handed it."""

    def __init__(self, value: Any) -> None:
        super().__init__("captured")
        self.value = value


def _capture(index: int = 0, key: str = "") -> Any:
    def stand_in(*args: Any, **kwargs: Any) -> None:
        raise Captured(kwargs[key] if key else args[index])

    return stand_in


def test_every_shared_option_is_declared_alike() -> None:
    seen: Dict[str, int] = {}
    for path, cmd in _leaves():
        for p in cmd.params:
            spellings = list(getattr(p, "opts", [])) + list(getattr(p, "secondary_opts", []))
            flag = next((f for f in SHARED if f in spellings), None)
            if flag is None:
                continue
            want, defaults = SHARED[flag]
            assert sorted(spellings) == sorted(want), (path, spellings)
            if defaults is not None:
                assert any(p.default == d and type(p.default) is type(d) for d in defaults), (path, flag)
            seen[flag] = seen.get(flag, 0) + 1
    assert all(seen.get(f, 0) >= 2 for f in SHARED), seen  # each is shared by two commands or more


def test_every_command_that_runs_a_model_takes_the_same_refine() -> None:
    by_path = {tuple(path): cmd for path, cmd in _leaves()}
    for path in RUNS_A_MODEL:
        (refine,) = [p for p in by_path[tuple(path)].params if "--refine" in getattr(p, "opts", [])]
        assert (refine.default, refine.help) == ("auto", REFINE_RUN_HELP), path


def test_library_options_takes_the_fields_by_name_then_the_changed_values() -> None:
    @dataclass(frozen=True)
    class Options:
        images: int = 1
        seed: int = 0
        nodes: Tuple[str, ...] = ()

    given = {"images": 5, "seed": 3, "output": Path("x.onnx"), "nodes": "a,b"}
    assert library_options(Options, given, nodes=("a", "b")) == Options(images=5, seed=3, nodes=("a", "b"))
    assert library_options(Options, {"output": Path("x.onnx"), "json_path": None}) == Options()


def test_calibrate_hands_every_option_to_calibration_options(run_cli, monkeypatch, tmp_path: Path) -> None:
    import edgeq.quant.run
    from edgeq.quant.ptq import CalibrationOptions

    monkeypatch.setattr(edgeq.quant.run, "run_calibrate", _capture(2))
    model = Path(shutil.copy(FIX / "tiny-160.onnx", tmp_path / "m.onnx"))
    args = ["calibrate", model, "--data", "synth", "--images", 7, "--method", "entropy", "--no-per-channel"]
    args += ["--quantize-head", "--target", "cpu", "--activations", "int8-sym", "--seed", 3, "--heldout", 9]
    args += ["--min-top1", 0.5, "--max-regret-p99", 0.1, "--float-nodes", "a,b", "--refine", 0]
    args += ["--weights-8bit", "--refine-coverage", 0.9, "-o", tmp_path / "m.int8.onnx"]
    with pytest.raises(Captured) as got:
        run_cli(args)
    assert got.value.value == CalibrationOptions(
        images=7,
        method="entropy",
        per_channel=False,
        quantize_head=True,
        activations="int8-sym",
        seed=3,
        heldout=9,
        target="cpu",
        min_top1=0.5,
        max_regret_p99=0.1,
        float_nodes=("a", "b"),
        refine="0",
        refine_coverage=0.9,
        reduce_range=False,
    )


def test_compare_hands_every_option_to_compare_options(run_cli, monkeypatch, tmp_path: Path) -> None:
    import edgeq.quant.fidelity
    from edgeq.quant.fidelity import CompareOptions

    monkeypatch.setattr(edgeq.quant.fidelity, "compare", _capture(2))
    a = Path(shutil.copy(FIX / "tiny-160.onnx", tmp_path / "a.onnx"))
    b = Path(shutil.copy(FIX / "tiny-160.int8.onnx", tmp_path / "b.onnx"))
    args = ["compare", a, b, "--images", 5, "--data", "synth", "--seed", 2, "--backend-a", "ort-fp32"]
    with pytest.raises(Captured) as got:
        run_cli(args + ["--backend-b", "ort-int8", "--refine", "twin"])
    assert got.value.value == CompareOptions(
        images=5, data="synth", seed=2, backend_a="ort-fp32", backend_b="ort-int8", refine="twin"
    )
