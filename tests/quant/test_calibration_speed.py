"""The faster calibration pass gives ONNX Runtime's numbers: the |x| histogram without a sort
(bins and counts of ORT's HistogramCollector), rotations per heightmap packed into batches."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("onnxruntime")


def _chunks(seed: int):
    rng = np.random.default_rng(seed)
    out = []
    for c in range(5):  # growing maxima: the histogram widens by whole bins, as ORT's does
        scale = 1.0 + 0.7 * c
        a = [np.maximum(rng.normal(0, scale, (3, 4, 9, 9)), 0).astype(np.float32) for _ in range(2)]
        b = [rng.standard_t(3, (3, 2, 5)).astype(np.float32) * scale for _ in range(2)]
        a[0][0, 0, 0, 0] = 0.0  # values on the first edge
        out.append({"relu": a, "conv": b})
    return out


def test_abs_histogram_counts_equal_numpy_on_the_same_edges() -> None:
    from edgeq.quant.histogram import abs_histogram

    rng = np.random.default_rng(3)
    x = [rng.normal(0, 2, 5000).astype(np.float32), rng.normal(0, 5, 3000).astype(np.float32)]
    edges = np.linspace(0.1, 7.0, 2049).astype(np.float32)
    edges = np.hstack((edges, np.arange(edges[-1] + (edges[1] - edges[0]), 9.0, edges[1] - edges[0]))).astype(
        np.float32
    )
    x.append(edges[::7].copy())  # values exactly on edges
    want, _ = np.histogram(np.abs(np.concatenate(x)), bins=edges)
    assert np.array_equal(abs_histogram(x, edges), want)


def test_fast_collector_gives_orts_histograms_and_ranges() -> None:
    from onnxruntime.quantization.calibrate import HistogramCollector

    from edgeq.quant.histogram import FastAbsHistogramCollector

    args = dict(
        method="percentile",
        symmetric=True,
        num_bins=2048,
        num_quantized_bins=128,
        percentile=99.9,
        scenario="same",
    )
    ort, fast = HistogramCollector(**args), FastAbsHistogramCollector(**args)
    for chunk in _chunks(0):
        ort.collect({k: [a.copy() for a in v] for k, v in chunk.items()})
        fast.collect(chunk)
    for name in ("relu", "conv"):
        h0, e0, lo0, hi0 = ort.histogram_dict[name]
        h1, e1, lo1, hi1 = fast.histogram_dict[name]
        assert np.array_equal(e0, e1) and np.array_equal(h0, h1) and lo0 == lo1 and hi0 == hi1
    r0, r1 = ort.compute_collection_result(), fast.compute_collection_result()
    assert {k: [float(v) for v in r0[k][:2]] for k in r0} == {k: [float(v) for v in r1[k][:2]] for k in r1}


def test_rotations_per_heightmap_cover_every_rotation_and_pack_batches() -> None:
    from edgeq.data import SynthSource
    from edgeq.quant.ort_quant import HeightmapCalibrationReader, calibration_rotations, chunk_ranges
    from edgeq.runtime.preprocess import Preprocessor
    from edgeq.runtime.spec import ModelSpec

    assert calibration_rotations(0, 16, 16) == list(range(16))
    seen = set()
    for p in range(4):
        r = calibration_rotations(p, 4, 16)
        assert len(set(r)) == 4 and all((b - a) == 4 for a, b in zip(r, r[1:]))
        seen |= set(r)
    assert seen == set(range(16))
    assert chunk_ranges(21, 4) == [(0, 20), (20, 21)] and chunk_ranges(16, 1) == [(0, 8), (8, 16)]
    spec = ModelSpec(input_size=64, output_size=8)
    src = SynthSource(6, 1, spec.heightmap_size, spec.resolution, spec.workspace)
    reader = HeightmapCalibrationReader(src, list(range(6)), spec, rotations=4)
    full = Preprocessor(spec)
    batches = [b["input"] if "input" in b else next(iter(b.values())) for b in iter(reader.get_next, None)]
    assert [len(b) for b in batches] == [16, 8]  # 4 heightmaps x 4 rotations, then 2 x 4
    for p in range(6):  # each heightmap's chosen rotations, exactly as inference makes them
        want = full(*src[p])[calibration_rotations(p, 4, 16)]
        got = batches[p // 4][4 * (p % 4) : 4 * (p % 4) + 4]
        assert np.array_equal(got, want)
