"""INT8 proposes, the float twin decides (edgeq.runtime.refine), checked against brute force.

References: the full upsampled Q volume from ``Postprocessor.full_q`` and numpy's argmax over
it (not the candidate-row shortcut the runtime uses), maps built by hand, and torch/ONNX Runtime
runs of a tiny network exported twice (fp32 twin and INT8).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Tuple

import numpy as np
import pytest
from decisions import assert_same_decision, assert_same_or_tied

from edgeq.errors import EdgeqError
from edgeq.fileio import file_sha256
from edgeq.runtime import Runtime
from edgeq.runtime.action import Action
from edgeq.runtime.postprocess import Postprocessor
from edgeq.runtime.refine import (
    FloatSide,
    Mode,
    StepInput,
    gap_and_rank,
    parse_request,
    refined_step,
    rotation_scores,
    select_rotations,
)

Key = Tuple[int, int, int, int]


#: The twin on the reference's own backend: ``refine_backend="auto"`` picks the faster fp32 backend
#: by measuring, and OpenVINO's fp32 convolutions round differently from ONNX Runtime's, so which
#: one wins on a busy machine must not decide a test that compares Q values with ort-fp32's.
TWIN_ON = "ort-fp32"
EPS32 = float(np.finfo(np.float32).eps)


def rounding(q: np.ndarray) -> float:
    """What fp32 rounding can move a Q value between two evaluations of the same bilinear maps (the
    runtime's candidate rows against the full volume, or a batch of k against 16): a few products
    and sums, each within one ulp of the largest |Q|; 8 ulp, times 4 for the two paths' orders."""
    return 4 * 8 * EPS32 * max(1.0, float(np.abs(q).max()))


def only(q: np.ndarray, rotations) -> np.ndarray:  # type: ignore[no-untyped-def]
    """The (2, K, H, W) volume with every rotation but ``rotations`` out of the running."""
    out = np.full_like(q, -1e30)
    out[:, list(rotations)] = q[:, list(rotations)]
    return out


def random_case(spec, rng: np.random.Generator, noise: float):
    """A float net output with distinct objects and an INT8 one = float + noise."""
    K, o = spec.num_rotations, spec.output_size
    f = rng.normal(0.0, 0.05, (K, 2, o, o)).astype(np.float32)
    for _ in range(4):  # a few "objects": bumps at random rotations and cells
        k, p, r, c = rng.integers(K), rng.integers(2), rng.integers(3, o - 3), rng.integers(3, o - 3)
        f[k, p, r - 1 : r + 2, c - 1 : c + 2] += rng.uniform(0.5, 1.0)
    return f, (f + rng.normal(0.0, noise, f.shape)).astype(np.float32)


def rotations_side(f: np.ndarray, seen: list) -> FloatSide:  # type: ignore[type-arg]
    """The float twin as a stub returning ``f``'s rotations, recording which it was asked for."""

    def run(sel: np.ndarray) -> np.ndarray:
        seen.append([int(r) for r in sel])
        return f[sel]

    return FloatSide(run)


def test_refined_step_is_the_float_decision_when_its_rotation_is_rescored(spec) -> None:  # type: ignore[no-untyped-def]
    post = Postprocessor(spec)
    rng = np.random.default_rng(0)
    depth = np.zeros(spec.heightmap_size, np.float32)
    checked = 0
    for case in range(40):
        f, n8 = random_case(spec, rng, noise=0.15)
        qf = post.full_q(post.unrotate(f))
        want_rotation = int(np.unravel_index(int(np.argmax(qf)), qf.shape)[1])
        for mode in (Mode("rotations", k=1 + case % 5), Mode("rotations", k=16, bound=0.2)):
            seen: list = []  # type: ignore[type-arg]
            act, coarse, rec = refined_step(post, mode, StepInput(n8, depth), rotations_side(f, seen))
            assert seen == [list(rec.rotations)]  # the float stage ran once, on exactly those rotations
            np.testing.assert_array_equal(
                coarse[:, list(rec.rotations)], post.unrotate(f)[:, list(rec.rotations)]
            )
            if want_rotation in rec.rotations:
                assert_same_decision(act.key(), qf, rounding(qf))
                checked += 1
            else:  # the best float action among the re-scored rotations
                assert_same_decision(act.key(), only(qf, rec.rotations), rounding(qf))
    assert checked > 20


def test_second_best_rule_on_the_float_maps(spec) -> None:  # type: ignore[no-untyped-def]
    post = Postprocessor(spec)
    rng = np.random.default_rng(1)
    depth = np.zeros(spec.heightmap_size, np.float32)
    for _ in range(10):
        f, n8 = random_case(spec, rng, noise=0.05)
        qf = post.full_q(post.unrotate(f))
        mode = Mode("rotations", k=3)
        first, _, rec = refined_step(post, mode, StepInput(n8, depth), rotations_side(f, []))
        again, _, rec2 = refined_step(post, mode, StepInput(n8, depth, first), rotations_side(f, []))
        assert rec2.rotations == rec.rotations
        assert again.key() != first.key()
        masked = only(qf, rec.rotations)
        masked[first.key()] = -1e30  # the previous action does not compete
        assert_same_decision(again.key(), masked, rounding(qf))


def test_adaptive_bound_never_skips_a_rotation_within_it(spec) -> None:  # type: ignore[no-untyped-def]
    post = Postprocessor(spec)
    rng = np.random.default_rng(2)
    for _ in range(30):
        _, n8 = random_case(spec, rng, noise=0.2)
        q8 = post.full_q(post.unrotate(n8))
        per_rotation = q8.max(axis=(0, 2, 3))  # brute force over every heightmap pixel
        np.testing.assert_allclose(rotation_scores(post, post.unrotate(n8)), per_rotation, rtol=0, atol=1e-5)
        bound = float(rng.uniform(0.0, 0.6))
        sel = select_rotations(per_rotation, Mode("rotations", k=16, bound=bound))
        within = set(np.flatnonzero(per_rotation >= per_rotation.max() - bound).tolist())
        assert set(sel.tolist()) == within
        assert int(sel[0]) == int(np.argmax(per_rotation))
        assert list(per_rotation[sel]) == sorted(per_rotation[sel], reverse=True)
        # the gap of any rotation is what the bound must reach to re-score it
        r = int(rng.integers(spec.num_rotations))
        gap, _ = gap_and_rank(post, post.unrotate(n8), r)
        assert abs(gap - (per_rotation.max() - per_rotation[r])) < 1e-5
        assert r in select_rotations(per_rotation, Mode("rotations", k=16, bound=gap + 1e-6)).tolist()


def test_rank_and_the_cap_that_keeps_it(spec) -> None:  # type: ignore[no-untyped-def]
    from edgeq.runtime.refine import cap_from_ranks

    post = Postprocessor(spec)
    f, n8 = random_case(spec, np.random.default_rng(5), noise=0.2)
    per_rotation = post.full_q(post.unrotate(n8)).max(axis=(0, 2, 3))
    for r in range(spec.num_rotations):
        gap, rank = gap_and_rank(post, post.unrotate(n8), r)
        assert rank == int((per_rotation > per_rotation[r] + 1e-6).sum())
        # a cap of rank + 1 rotations, best first, is the least that still re-scores r
        assert r in select_rotations(per_rotation, Mode("rotations", k=rank + 1, bound=gap + 1e-6)).tolist()
    assert (
        cap_from_ranks([0, 0, 3, 1], 16) == 4 and cap_from_ranks([15], 16) == 16
    )  # n = 4 at 0.99: the largest, + 1
    with pytest.raises(EdgeqError):
        cap_from_ranks([], 16)


def test_conformal_bound_and_cap_by_hand() -> None:
    from edgeq.runtime.refine import bound_from_gaps, cap_from_ranks, conformal_index

    # n = 100: the ceil(101 * c)-th smallest; 0.99 -> the 100th (the largest), 0.9 -> the 91st
    assert (
        conformal_index(100, 0.99) == 99 and conformal_index(100, 0.9) == 90 and conformal_index(4, 0.99) == 3
    )
    gaps = np.random.default_rng(0).permutation(np.arange(100) / 100.0)
    assert bound_from_gaps(gaps, 0.99) == 0.99 and bound_from_gaps(gaps, 0.9) == 0.90
    assert (
        cap_from_ranks([0] * 95 + [1, 1, 2, 3, 9], 16, 0.9) == 1
        and cap_from_ranks([0] * 95 + [1, 1, 2, 3, 9], 16, 0.99) == 10
    )
    for bad in (0.0, 1.0, 1, float("nan"), "0.9"):
        with pytest.raises(EdgeqError, match="coverage"):
            bound_from_gaps(gaps, bad)  # type: ignore[arg-type]


def test_fixed_k_takes_the_k_best() -> None:
    s = np.array([0.1, 0.9, 0.5, 0.9, 0.2])
    assert select_rotations(s, Mode("rotations", k=3)).tolist() == [1, 3, 2]
    assert select_rotations(s, Mode("rotations", k=9)).tolist() == [1, 3, 2, 4, 0]
    assert select_rotations(s, Mode("rotations", k=2, bound=10.0)).tolist() == [1, 3]  # the cap


@pytest.mark.parametrize("value", [17, "17"])
def test_a_count_above_the_models_rotations_is_refused(value) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(EdgeqError, match="refine") as e:
        parse_request(value, 16)
    assert "\n" not in str(e.value) and "0 .. 16" in str(e.value)


# -- the Runtime on real files: an fp32 twin and its INT8 copy ---------------------------------
def export_dynamic(model, spec, path: Path) -> Path:  # type: ignore[no-untyped-def]
    """The tiny net with a dynamic batch axis, as edgeq export writes it."""
    import warnings

    import onnx
    import torch

    from edgeq.runtime.onnx_meta import INPUT_NAME, OUTPUT_NAME, metadata_props

    x = torch.zeros(spec.num_rotations, 4, spec.input_size, spec.input_size)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            model.eval(),
            (x,),
            str(path),
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            opset_version=17,
            dynamo=False,
            dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
        )
    proto = onnx.load(str(path))
    for k, v in metadata_props(
        spec, {"precision": "fp32", "input_name": INPUT_NAME, "output_name": OUTPUT_NAME}
    ).items():
        e = proto.metadata_props.add()
        e.key, e.value = k, v
    onnx.save(proto, str(path))
    return path


def with_twin(int8: Path, twin: Path, dest: Path, **entry) -> Path:  # type: ignore[no-untyped-def]
    """A copy of ``int8`` in ``dest`` naming ``twin`` (copied beside it) in its edgeq.info."""
    import onnx

    dest.mkdir(parents=True, exist_ok=True)
    shutil.copy(twin, dest / twin.name)
    proto = onnx.load(str(int8))
    for e in proto.metadata_props:
        if e.key == "edgeq.info":
            info = json.loads(e.value)
            info["refine"] = {
                "float_model": twin.name,
                "float_sha256": file_sha256(twin),
                "bound": 1e6,
                "default": "adaptive",
                **entry,
            }
            e.value = json.dumps(info)
    out = dest / int8.name
    onnx.save(proto, str(out))
    return out


@pytest.fixture(scope="module")
def pair(tmp_path_factory, tiny, spec, scenes):  # type: ignore[no-untyped-def]
    from conftest_runtime import quantize_qdq

    folder = tmp_path_factory.mktemp("refine")
    fp32 = export_dynamic(tiny, spec, folder / "tiny.onnx")
    int8 = quantize_qdq(fp32, folder / "tiny.int8.onnx", spec, scenes[:8])
    return fp32, int8


def test_runtime_refined_with_a_wide_bound_decides_like_fp32(pair, scenes, tmp_path) -> None:  # type: ignore[no-untyped-def]
    fp32, int8 = pair
    refined = with_twin(int8, fp32, tmp_path / "deploy")
    with Runtime(fp32, backend="ort-fp32") as ref, Runtime(
        refined, backend="ort-int8", refine_backend=TWIN_ON
    ) as rt:
        assert rt.refine_mode.adaptive and rt.refiner.twin.any_batch
        assert "float twin re-scores" in rt.describe()
        decided = 0
        for color, depth in scenes[:6]:
            want = ref.step(color, depth, previous=None)
            got = rt.step(color, depth, previous=None)
            assert len(got.rescored) == 16  # a bound of 1e6 Q re-scores every rotation
            decided += assert_same_or_tied(got.key(), ref.last_q, rounding(ref.last_q))
            assert abs(got.q - want.q) <= rounding(ref.last_q)  # float rounding of one 16 batch and another
        assert decided >= 3  # most scenes are decided by their margin, not by a tie
        stats = rt.stats
        assert {"inference", "refine", "postprocess", "total"} <= set(stats)
        assert rt.refine_stats()["rotations_mean"] == 16.0
        assert "refine" in rt.stats_text()
        samples = [rt.timings(s) for s in ("preprocess", "inference", "refine", "postprocess", "total")]
        for parts in zip(*samples):
            assert abs(sum(parts[:4]) - parts[4]) < 1e-6


def test_runtime_fixed_k_and_plain(pair, scenes, tmp_path) -> None:  # type: ignore[no-untyped-def]
    fp32, int8 = pair
    refined = with_twin(int8, fp32, tmp_path / "deploy")
    color, depth = scenes[0]
    with Runtime(refined, backend="ort-int8", refine=2, refine_backend=TWIN_ON) as rt, Runtime(
        int8, backend="ort-int8"
    ) as plain, Runtime(refined, backend="ort-int8", refine=0) as off:
        a = rt.step(color, depth, previous=None)
        assert len(a.rescored) == 2 and rt.refine_mode == Mode("rotations", k=2)
        p = plain.step(color, depth, previous=None)
        o = off.step(color, depth, previous=None)
        assert o.key() == p.key() and o.rescored == () and "refine" not in off.stats
        assert "names no float twin" in plain.describe()
        # the refined action is the best float action among the two re-scored rotations; the twin
        # ran a batch of 2 and the reference one of 16, so their fp32 sums may round differently:
        # the chosen action's reference Q is the best one up to float32 rounding of the range
        with Runtime(fp32, backend="ort-fp32") as ref:
            ref.step(color, depth, previous=None)
            q = ref.last_q
        assert a.key()[1] in a.rescored
        assert_same_or_tied(a.key(), only(q, a.rescored), rounding(q))


def test_static_batch_twin_is_padded(int8_path, onnx_path, scenes, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A twin that takes the whole K batch only (a fixed-batch engine) runs padded, same decision."""
    refined = with_twin(int8_path, onnx_path, tmp_path / "deploy")
    color, depth = scenes[1]
    with Runtime(refined, backend="ort-int8", refine=3, refine_backend=TWIN_ON) as rt, Runtime(
        onnx_path, backend="ort-fp32"
    ) as ref:
        assert not rt.refiner.twin.any_batch
        a = rt.step(color, depth, previous=None)
        ref.step(color, depth, previous=None)
        assert_same_or_tied(a.key(), only(ref.last_q, a.rescored), rounding(ref.last_q))


def test_missing_or_mismatched_twin_is_one_line(pair, tmp_path) -> None:  # type: ignore[no-untyped-def]
    fp32, int8 = pair
    refined = with_twin(int8, fp32, tmp_path / "deploy")
    (tmp_path / "deploy" / fp32.name).unlink()
    with pytest.raises(EdgeqError, match="float twin 'tiny.onnx', which is missing beside it") as e:
        Runtime(refined, backend="ort-int8")
    assert "\n" not in str(e.value) and "refine=0" in str(e.value)
    # the twin present but another file (another model's weights) under that name
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(int8, other / fp32.name)
    shutil.copy(other / fp32.name, tmp_path / "deploy" / fp32.name)
    with pytest.raises(EdgeqError, match="sha256 differs"):
        Runtime(refined, backend="ort-int8")
    # plain INT8 still runs when asked
    with Runtime(refined, backend="ort-int8", refine=0) as rt:
        assert rt.refine_mode.kind == "plain"


def test_refine_on_a_file_without_a_twin_is_refused(pair) -> None:  # type: ignore[no-untyped-def]
    fp32, int8 = pair
    with pytest.raises(EdgeqError, match="names no float twin"):
        Runtime(int8, backend="ort-int8", refine=4)
    with pytest.raises(EdgeqError, match="is fp32"):
        Runtime(fp32, backend="ort-fp32", refine="adaptive")


def test_action_dict_names_rescored() -> None:
    a = Action("grasp", 3, 67.5, (10, 20), 0.5, (0.0, 0.0, 0.0), rescored=(3, 5))
    assert a.to_dict()["rescored"] == [3, 5]
    assert "rescored" not in Action("grasp", 3, 67.5, (10, 20), 0.5, (0.0, 0.0, 0.0)).to_dict()


def test_a_closed_refined_runtime_still_describes_what_it_ran(pair, tmp_path) -> None:  # type: ignore[no-untyped-def]
    fp32, int8 = pair
    refined = with_twin(int8, fp32, tmp_path / "deploy")
    rt = Runtime(refined, backend="ort-int8", refine=2, refine_backend=TWIN_ON)
    open_text = rt.describe()
    rt.close()
    assert rt.describe() == open_text + "\n(closed)" and "(closed)" in repr(rt)
