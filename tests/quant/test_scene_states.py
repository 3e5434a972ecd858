"""Policy states from independent scenes (each from its own seed, at most M per scene), the same
whichever number of worker processes plays them; the fp32 reference computed once (kept by the
rollout, or cached by state set) and shared by calibrate and compare; compare's default states
disjoint from the ones an INT8 file's refine bound was fitted on, and saying so."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any, List

import numpy as np
import pytest

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


@pytest.fixture()
def tiny(tmp_path: Path) -> Path:
    model = tmp_path / "tiny.onnx"
    shutil.copy(FIXTURES / "tiny-160.onnx", model)
    return model


def _fp32_outputs(model: Path, states: Any) -> np.ndarray:
    from edgeq.quant.fidelity import Side
    from edgeq.runtime.preprocess import Preprocessor

    side = Side(model)
    try:
        pre = Preprocessor(side.spec)
        return np.stack([np.asarray(side(pre(*states[i])), np.float32) for i in range(len(states))])
    finally:
        side.close()


def test_scene_states_are_independent_scenes_and_the_same_in_two_processes(tiny: Path, monkeypatch) -> None:
    pytest.importorskip("pybullet")
    from edgeq.data import scene_rollouts
    from edgeq.data.policy_states import scene_states
    from edgeq.runtime.onnx_meta import read_spec
    from edgeq.sim import Grid, SimEnv

    one = scene_states(tiny, 5, 3, per_scene=2, cache_dir=tiny.parent / "c1", keep_outputs=True, workers=1)
    two = scene_states(tiny, 5, 3, per_scene=2, cache_dir=tiny.parent / "c2", keep_outputs=True, workers=2)
    assert (
        one.meta["scenes"] == 3
        and one.meta["scene_sizes"] == [2, 2, 1]
        and "3 independent random scenes" in one.description
    )
    for a, b in ((one.colors, two.colors), (one.depths, two.depths), (one.outputs, two.outputs)):
        assert np.array_equal(a, b)
    # the rollout's kept outputs are the fp32 model's own on each state (the reference)
    np.testing.assert_allclose(one.outputs, _fp32_outputs(tiny, one), rtol=0, atol=1e-5)
    # each scene starts from its own seed: its first state is that seed's scene, as the env renders it
    spec, _ = read_spec(tiny)
    with SimEnv(seed=0, grid=Grid.of(spec)) as env:
        for scene, first in ((0, 0), (1, 2), (2, 4)):
            env.reset(seed=scene_rollouts.scene_seed(3, scene))
            color, depth = env.heightmap()
            assert np.array_equal(one.colors[first], color) and np.array_equal(one.depths[first], depth)
    assert not np.array_equal(one.depths[0], one.depths[2])

    def no_rollout(*a: Any, **k: Any) -> Any:
        raise AssertionError("rolled out again")

    monkeypatch.setattr(scene_rollouts, "play_scenes", no_rollout)
    again = scene_states(
        tiny, 3, 3, per_scene=2, cache_dir=tiny.parent / "c1", keep_outputs=True
    )  # a prefix, cached
    assert len(again) == 3 and again.meta["scenes"] == 2 and again.meta["scene_sizes"] == [2, 1]
    assert np.array_equal(again.outputs, one.outputs[:3])


def test_scene_states_reject_bad_counts(tiny: Path) -> None:
    from edgeq.data.policy_states import scene_states
    from edgeq.errors import EdgeqError

    with pytest.raises(EdgeqError, match="states per scene"):
        scene_states(tiny, 4, 0, per_scene=0)
    with pytest.raises(EdgeqError, match="whole number"):
        scene_states(tiny, 0, 0)


class _Counting:
    """A Side that counts its network calls."""

    def __init__(self, side: Any) -> None:
        self.side, self.calls = side, 0
        self.path, self.spec, self.backend_name = side.path, side.spec, side.backend_name

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        self.calls += 1
        return self.side(batch)


def test_reference_is_computed_once_per_state_set_and_a_bad_cache_is_rebuilt(tiny: Path, caplog) -> None:
    from edgeq.data import SynthSource
    from edgeq.quant.fidelity import Reference, Side

    side = Side(tiny)
    try:
        src = SynthSource(3, 5, side.spec.heightmap_size, side.spec.resolution, side.spec.workspace)
        first = _Counting(side)
        r1 = Reference(first, src, [0, 2, 1])
        assert first.calls == 3 and r1.reused == ""
        files = list((tiny.parent / "policy-states").glob("*-reference-*.npz"))
        assert len(files) == 1
        again = _Counting(side)
        r2 = Reference(again, src, [0, 2, 1])
        assert again.calls == 0 and r2.reused == str(files[0])
        assert [k for _, k in r1.decisions] == [k for _, k in r2.decisions]
        for a, b in zip(r1.nets, r2.nets):
            assert np.array_equal(a, b)
        other = _Counting(side)
        Reference(other, src, [0, 1])  # another state set: another key
        assert other.calls == 2
        files[0].write_bytes(b"PK\x03\x04 garbage")
        bad = _Counting(side)
        with caplog.at_level("WARNING", logger="edgeq"):
            Reference(bad, src, [0, 2, 1])
        assert bad.calls == 3 and any(
            "computing the reference again" in r.getMessage() for r in caplog.records
        )
        off = _Counting(side)
        Reference(off, src, [0, 2, 1], cache_dir=False)
        assert off.calls == 3
    finally:
        side.close()


def test_reference_cache_refuses_another_key_or_shape(tmp_path: Path, caplog) -> None:
    from edgeq.quant import reference_cache as rc

    key = {
        "format": 1,
        "model_sha256": "ab" * 32,
        "backend": "ort-fp32",
        "states": "cd" * 32,
        "contract": {},
        "libraries": {},
    }
    path = tmp_path / "r.npz"
    rc.save(path, key, np.zeros((2, 16, 2, 4, 4), np.float32))
    assert rc.load(path, key, 2, (16, 2, 4, 4)) is not None
    with caplog.at_level("WARNING", logger="edgeq"):
        assert rc.load(path, dict(key, backend="openvino"), 2, (16, 2, 4, 4)) is None
        assert rc.load(path, key, 3, (16, 2, 4, 4)) is None
        rc.save(path, key, np.full((2, 16, 2, 4, 4), np.nan, np.float32))
        assert rc.load(path, key, 2, (16, 2, 4, 4)) is None
    assert len(caplog.records) == 3 and all("\n" not in r.getMessage() for r in caplog.records)


def test_compare_after_calibrate_uses_other_scenes_and_says_whether_the_bound_was_fitted_on_them(
    tiny: Path, run_cli, monkeypatch
) -> None:
    pytest.importorskip("pybullet")
    from edgeq.data.policy_states import HELDOUT_OFFSET, HELDOUT_PER_SCENE, scene_cache_file
    from edgeq.quant import fidelity
    from edgeq.quant.ptq import CalibrationOptions, calibrate

    r = calibrate(
        tiny, "sim", CalibrationOptions(images=2, heldout=4, method="minmax"), tiny.parent / "tiny.int8.onnx"
    )
    held = r.info["calibration"]["heldout_states"]
    assert held["count"] == 4 and held["scenes"] == 2 and held["per_scene"] == HELDOUT_PER_SCENE
    assert "the file's refine bound is fitted on these states" in r.info["calibration"]["heldout_data"]
    computed: List[int] = []
    orig = fidelity.Reference.__init__

    def init(self: Any, *a: Any, **k: Any) -> None:
        orig(self, *a, **k)
        computed.append(0 if self.reused else len(self.indices))

    monkeypatch.setattr(fidelity.Reference, "__init__", init)
    code, out, err = run_cli(["compare", tiny, r.path, "--data", "sim", "--images", "3"])
    assert code == 0, err
    assert (
        "the file's refine bound was not fitted on these states" in out and "scene seeds of set 200000" in out
    )
    code, out, err = run_cli(
        [
            "compare",
            tiny,
            r.path,
            "--images",
            "4",
            "--data",
            scene_cache_file(tiny, HELDOUT_OFFSET, "random", HELDOUT_PER_SCENE),
        ]
    )
    assert code == 0, err
    assert "the file's refine bound WAS fitted on these states" in out
    assert computed == [0, 0]  # both references came from the rollouts' kept outputs


def test_a_second_calibrate_on_the_same_policy_states_reuses_the_kept_ranges(
    tiny: Path, monkeypatch, caplog
) -> None:
    pytest.importorskip("pybullet")
    import json

    from edgeq.quant import ort_quant
    from edgeq.quant.ptq import CalibrationOptions, calibrate

    opts = CalibrationOptions(images=2, heldout=2, method="minmax", refine="0")
    first = calibrate(tiny, "sim", opts, tiny.parent / "a.int8.onnx")
    kept = list((tiny.parent / "policy-states").glob("ranges-*.json"))
    assert len(kept) == 1

    def no_pass(*a: Any, **k: Any) -> Any:
        raise AssertionError("calibrated again")

    monkeypatch.setattr(ort_quant, "compute_ranges", no_pass)
    second = calibrate(tiny, "sim", opts, tiny.parent / "a.int8.onnx")
    assert second.info["calibration"] == first.info["calibration"]
    for bad in (
        "{not json",
        json.dumps({"CLS": "TensorsData", "data": {}}),
    ):  # garbage: a note, calibrated again
        kept[0].write_text(bad)
        monkeypatch.undo()
        caplog.clear()
        with caplog.at_level("WARNING", logger="edgeq"):
            calibrate(tiny, "sim", opts, tiny.parent / "a.int8.onnx")
        assert any("computing the ranges again" in r.getMessage() for r in caplog.records)
