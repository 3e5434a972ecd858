"""Policy states: seeded rollouts of the reference policy in the simulator, cached, disjoint streams;
``--data sim`` in calibrate and compare; the mixed-precision search on a tiny model."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest

from edgeq.runtime.onnx_meta import read_spec

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
pytest.importorskip("pybullet")


@pytest.fixture(scope="module")
def sim_calibrated(tmp_path_factory: pytest.TempPathFactory):
    """One small rollout per stream (2 calibration + 2 held-out states) through
    `edgeq calibrate --data sim`."""
    from edgeq.quant.ptq import CalibrationOptions, calibrate

    d = tmp_path_factory.mktemp("sim")
    model = d / "tiny.onnx"
    shutil.copy(FIXTURES / "tiny-160.onnx", model)
    r = calibrate(
        model, "sim", CalibrationOptions(images=2, heldout=2, method="minmax"), d / "tiny.int8.onnx"
    )
    return model, r


def test_sim_states_are_the_policys_own_and_cached(sim_calibrated) -> None:
    from edgeq.data.policy_states import HELDOUT_OFFSET, HELDOUT_PER_SCENE, load_cache, scene_cache_file
    from edgeq.data.scene_rollouts import scene_seed
    from edgeq.sim import Grid, SimEnv

    model, r = sim_calibrated
    spec, _ = read_spec(model)
    calib = load_cache(scene_cache_file(model, 0, "random", None))
    held = load_cache(scene_cache_file(model, HELDOUT_OFFSET, "random", HELDOUT_PER_SCENE))
    assert len(calib) == 2 and len(held) == 2 and calib.meta["backend"] == "ort-fp32"
    assert held.outputs is not None and calib.outputs is None  # the held-out set keeps the fp32 reference
    # the first state of a set is its first scene's seeded simulator scene, as the env renders it
    with SimEnv(seed=0, grid=Grid.of(spec)) as env:
        env.reset(seed=scene_seed(0, 0))
        color, depth = env.heightmap()
    assert np.array_equal(calib[0][0], color) and np.array_equal(calib[0][1], depth)
    assert not np.array_equal(held[0][1], calib[0][1])  # the held-out set is other scenes
    c = r.info["calibration"]
    assert "set 0)" in c["data"] and f"set {HELDOUT_OFFSET})" in c["heldout_data"] and r.fidelity.images == 2


def test_compare_data_sim_rolls_out_its_own_scenes_once(
    sim_calibrated, run_cli, monkeypatch: pytest.MonkeyPatch
) -> None:
    from edgeq.data import scene_rollouts
    from edgeq.data.policy_states import COMPARE_OFFSET

    model, r = sim_calibrated
    code, out, err = run_cli(["compare", model, r.path, "--data", "sim", "--images", "2"])
    assert code == 0, err

    def no_rollout(*a, **k):
        raise AssertionError("rolled out again")

    monkeypatch.setattr(scene_rollouts, "play_scenes", no_rollout)
    code, again, err = run_cli(["compare", model, r.path, "--data", "sim", "--images", "2"])
    assert code == 0, err
    assert "policy states: 2 heightmaps" in again and f"set {COMPARE_OFFSET})" in again


def test_mixed_precision_search_keeps_layers_float(tmp_path: Path) -> None:
    from edgeq.quant.mixed import search
    from edgeq.quant.ptq import CalibrationOptions

    model = tmp_path / "tiny.onnx"
    shutil.copy(FIXTURES / "tiny-160.onnx", model)
    opts = CalibrationOptions(images=3, heldout=3, method="minmax", min_top1=1.0, max_regret_p99=0.0)
    r = search(model, "synth", opts, tmp_path / "mixed.onnx")
    mp = r.info["mixed_precision"]
    proto = onnx.load(str(r.path))
    inits = {t.name for t in proto.graph.initializer}
    for (
        node
    ) in proto.graph.node:  # every float layer reads a plain float weight, the others a DequantizeLinear
        if node.op_type == "Conv":
            assert (node.input[1] in inits) == (node.name in r.info["calibration"]["excluded_nodes"])
    if not mp["all_int8"]["top1"] == 1.0 or mp["all_int8"]["regret_p99"] > 0:
        from edgeq.quant import head_nodes

        convs = [n.name for n in proto.graph.node if n.op_type == "Conv"]
        trunk = [c for c in convs if c not in head_nodes(proto)]
        assert [row["float_nodes"] for row in mp["sensitivity"]] == [[c] for c in trunk]  # one at a time
        assert set(mp["float_nodes"]) <= set(convs)
    assert r.info["fidelity_gate"]["passed"] == (r.fidelity.top1 >= 1.0 and r.fidelity.regret_p99 <= 0.0)
    assert any(k.endswith("[ort-int8]") for k in mp["speed"]["ms"]) and "load_1min" in mp["speed"]


def test_vpg_log_gives_its_executed_states(tmp_path: Path) -> None:
    from edgeq.data import SynthSource, open_source, write_heightmaps
    from edgeq.data.policy_states import executed_states

    src = SynthSource(4, seed=2)
    write_heightmaps(tmp_path / "log", [src[i] for i in range(4)], fmt="vpg")
    log = open_source(tmp_path / "log")
    assert executed_states(log) is log  # no transitions log: every heightmap
    (tmp_path / "log" / "transitions").mkdir()
    # VPG writes one row per executed action; the 4th heightmap was never acted on
    np.savetxt(
        tmp_path / "log" / "transitions" / "executed-action.log.txt",
        np.array([[1, 3, 20, 30], [0, 0, 5, 5], [1, 8, 9, 9]]),
    )
    ex = executed_states(open_source(tmp_path / "log"))
    assert len(ex) == 3 and "3 executed states" in ex.description
    assert np.array_equal(ex[2][0], log[2][0])


def test_kept_outputs_are_trusted_only_where_their_digests_match(tmp_path: Path) -> None:
    """The fp32 outputs a rollout keeps are a report's reference only while each state's digest of
    (model, backend, state, output) matches: negated outputs or an edited depth are not used."""
    from edgeq.data.policy_states import PolicyStates, output_digests
    from edgeq.fileio import file_sha256
    from edgeq.quant.reference_cache import outputs_of

    model = tmp_path / "a.onnx"
    shutil.copy(FIXTURES / "tiny-160.onnx", model)
    sha, rng = file_sha256(model), np.random.default_rng(0)
    colors = rng.integers(0, 256, (3, 8, 8, 3), dtype=np.uint8)
    depths = (rng.random((3, 8, 8)) * 0.05).astype(np.float32)
    outputs = rng.standard_normal((3, 4, 2, 5, 5)).astype(np.float32)
    meta = {
        "model_sha256": sha,
        "outputs_backend": "ort-fp32",
        "outputs_digests": output_digests(sha, "ort-fp32", colors, depths, outputs),
    }
    kept = outputs_of(PolicyStates(colors, depths, "s", meta, outputs), [2, 0], model, "ort-fp32")
    assert kept is not None and np.array_equal(kept, outputs[[2, 0]])
    assert outputs_of(PolicyStates(colors, depths, "s", meta, -outputs), [2, 0], model, "ort-fp32") is None
    edited = depths.copy()
    edited[0, 4, 4] += 0.01
    assert outputs_of(PolicyStates(colors, edited, "s", meta, outputs), [0], model, "ort-fp32") is None
    assert outputs_of(PolicyStates(colors, edited, "s", meta, outputs), [1, 2], model, "ort-fp32") is not None
    bare = {k: v for k, v in meta.items() if k != "outputs_digests"}  # kept by an older edgeq: no digests
    assert outputs_of(PolicyStates(colors, depths, "s", bare, outputs), [0], model, "ort-fp32") is None
    assert outputs_of(PolicyStates(colors, depths, "s", meta, outputs), [0], model, "openvino") is None
