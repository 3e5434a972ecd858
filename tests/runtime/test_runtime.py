"""edgeq.Runtime: previous-action memory, Q maps, stats, bad input, threads, no torch import."""

from __future__ import annotations

import builtins
import subprocess
import sys
import textwrap
import threading

import numpy as np
import pytest
from conftest_runtime import export_onnx
from decisions import assert_same_or_tied

from edgeq import Action, Runtime
from edgeq.errors import EdgeqError, MissingDependency


def test_action_is_action_class() -> None:
    from edgeq.runtime.action import Action as A

    assert Action is A


def test_previous_action_memory_and_reset(onnx_path, scenes) -> None:  # type: ignore[no-untyped-def]
    rt = Runtime(onnx_path, backend="ort-fp32")
    color, depth = scenes[0]
    first = rt.step(color, depth)
    assert rt.previous_action == first
    second = rt.step(color, depth)  # same scene: the best repeats, so the second best
    assert second.key() != first.key() and second.q <= first.q
    third = rt.step(color, depth, previous=None)  # override: no repeat rule
    assert third.key() == first.key()
    rt.reset()
    assert rt.previous_action is None and rt.last_q is None
    assert rt.step(color, depth).key() == first.key()


def test_last_q_and_stats(onnx_path, scenes) -> None:  # type: ignore[no-untyped-def]
    rt = Runtime(onnx_path, backend="ort-fp32", stats_window=3)
    for color, depth in scenes[:5]:
        action = rt.step(color, depth, previous=None)
    q = rt.last_q
    assert q.shape == (2, 16, 224, 224) and q.dtype == np.float32
    assert_same_or_tied(action.key(), q, 0.0)  # the decision is the argmax of the maps it reports
    assert float(q.max()) == pytest.approx(action.q, abs=1e-6)
    st = rt.stats
    assert set(st) == {"preprocess", "inference", "postprocess", "total"}
    assert st["total"].count == 3  # rolling window
    assert st["total"].p50 > 0 and st["total"].hz == pytest.approx(1000.0 / st["total"].mean)
    assert st["total"].mean == pytest.approx(
        st["preprocess"].mean + st["inference"].mean + st["postprocess"].mean
    )
    assert st["preprocess"].p50 <= st["preprocess"].p99


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda c, d: (c[:100], d), r"color shape \(100, 224, 3\)"),
        (lambda c, d: (c.astype(np.float32), d), "color dtype float32"),
        (lambda c, d: (c[:, :, :1], d), r"color shape \(224, 224, 1\)"),
        (lambda c, d: (c, d[:, :100]), r"depth shape \(224, 100\)"),
        (lambda c, d: (c, (d * 1000).astype(np.uint16)), "depth dtype uint16"),
        (lambda c, d: (c, np.where(d > 0, np.inf, d)), "infinite"),
        (lambda c, d: (c, d.tolist()), "depth must be a numpy array"),
    ],
)
def test_bad_heightmaps_are_one_line_errors(onnx_path, scenes, make, match) -> None:  # type: ignore[no-untyped-def]
    rt = Runtime(onnx_path, backend="ort-fp32")
    color, depth = make(*scenes[0])
    with pytest.raises(EdgeqError, match=match) as e:
        rt.step(color, depth)
    assert "\n" not in str(e.value)


def test_nan_depth_reads_as_zero(onnx_path, scenes) -> None:  # type: ignore[no-untyped-def]
    rt = Runtime(onnx_path, backend="ort-fp32")
    color, depth = scenes[1]
    holes = depth.copy()
    holes[::7, ::5] = np.nan
    zeroed = np.nan_to_num(holes, nan=0.0)
    a = rt.step(color, holes, previous=None)
    b = rt.step(color, zeroed, previous=None)
    assert a == b and np.isfinite(a.position).all()


def test_model_without_spec(tmp_path, tiny, spec) -> None:  # type: ignore[no-untyped-def]
    import onnx

    path = export_onnx(tiny, spec, tmp_path / "plain.onnx")
    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    onnx.save(proto, str(path))
    with pytest.raises(EdgeqError, match="carries no edgeq spec"):
        Runtime(path, backend="ort-fp32")
    with pytest.raises(EdgeqError, match="does not exist"):
        Runtime(tmp_path / "nope.onnx", backend="ort-fp32")


def test_unknown_backend_did_you_mean(onnx_path) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(EdgeqError, match="unknown backend 'ort-fp23'; did you mean 'ort-fp32'"):
        Runtime(onnx_path, backend="ort-fp23")
    with pytest.raises(EdgeqError, match=r"loads \.pt/\.pth files"):
        Runtime(onnx_path, backend="torch")


def test_missing_library_fails_at_use(onnx_path, int8_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    real_import = builtins.__import__

    def no_openvino(name, *args, **kwargs):  # type: ignore[no-untyped-def]
        if name == "openvino" or name.startswith("openvino."):
            raise ImportError(f"No module named '{name}'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_openvino)
    with pytest.raises(MissingDependency, match=r"pip install 'edgeq\[openvino\]'") as e:
        Runtime(int8_path, backend="openvino")
    assert e.value.extra == "openvino" and "\n" not in str(e.value)


def test_non_finite_network_output_is_refused(onnx_path, scenes) -> None:  # type: ignore[no-untyped-def]
    rt = Runtime(onnx_path, backend="ort-fp32")
    real, name = rt.backend._infer_impl, rt.backend.output_name

    def one_nan(feeds):  # type: ignore[no-untyped-def]
        q = real(feeds)[name]
        return {name: np.where(np.arange(q.size).reshape(q.shape) == 5, np.nan, q)}

    rt.backend._infer_impl = one_nan  # type: ignore[method-assign]
    with pytest.raises(EdgeqError, match="returned 1 non-finite Q value"):
        rt.step(*scenes[0])


def test_shared_runtime_threads_match_serial(onnx_path, scenes) -> None:  # type: ignore[no-untyped-def]
    rt = Runtime(onnx_path, backend="ort-fp32")
    work = scenes[:12]
    serial = [rt.step(c, d, previous=None) for c, d in work]
    results = [None] * len(work)

    def worker(offset: int) -> None:
        for i in range(offset, len(work), 4):
            results[i] = rt.step(work[i][0], work[i][1], previous=None)

    threads = [threading.Thread(target=worker, args=(o,)) for o in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == serial


def test_runtime_does_not_import_torch(onnx_path) -> None:  # type: ignore[no-untyped-def]
    code = textwrap.dedent(
        f"""
        import sys
        import numpy as np
        import edgeq
        from edgeq.data.synth import synth_scenes
        rt = edgeq.Runtime({str(onnx_path)!r})
        color, depth = synth_scenes(1)[0]
        a = rt.step(color, depth)
        assert isinstance(a, edgeq.Action), a
        rt.last_q
        print(rt.backend.name, "torch" in sys.modules)
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    name, torch_loaded = out.stdout.split()
    assert name in ("openvino", "ort-fp32") and torch_loaded == "False"
