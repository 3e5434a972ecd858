"""The one calibration-set rule (edgeq.data.calibration) and the adapters over the one feeder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edgeq.data import NpzFolderSource, SynthSource, calibration_set, calibration_source, write_heightmaps
from edgeq.errors import EdgeqError
from edgeq.runtime.calib_batches import CalibrationBatches
from edgeq.runtime.preprocess import Preprocessor
from edgeq.runtime.spec import ModelSpec

SPEC = ModelSpec(arch="tiny", input_size=80, heightmap_size=(64, 64))


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("calib") / "npz"
    src = SynthSource(6, seed=3, size=SPEC.heightmap_size)
    write_heightmaps(d, [src[i] for i in range(6)], "npz")
    return d


def test_synthetic_tabletops_are_exactly_n_on_the_models_grid() -> None:
    got = calibration_set(None, SPEC, 4, seed=7)
    assert len(got) == 4 and got[0][0].shape == (64, 64, 3)
    ref = SynthSource(4, 7, SPEC.heightmap_size, SPEC.resolution, SPEC.workspace)
    assert all(np.array_equal(got[i][1], ref[i][1]) for i in range(4))
    assert isinstance(calibration_source("synth", SPEC, 4, 7), SynthSource)


def test_a_folder_gives_n_drawn_by_seed_or_all_when_fewer(folder: Path) -> None:
    whole = NpzFolderSource(folder)
    a, b = calibration_set(folder, SPEC, 3, seed=1), calibration_set(folder, SPEC, 3, seed=1)
    assert len(a) == 3 and [a.name_of(i) for i in range(3)] == [b.name_of(i) for i in range(3)]
    want = [whole.name_of(i) for i in whole.draw(3, 1)]  # the source's own seeded draw
    assert [a.name_of(i) for i in range(3)] == want
    assert len(calibration_set(folder, SPEC, 50, seed=0)) == 6


def test_bad_counts_are_refused() -> None:
    for n in (0, -1, True, 2.5):
        with pytest.raises(EdgeqError, match="calibration image count"):
            calibration_set(None, SPEC, n)  # type: ignore[arg-type]


def test_the_feeder_reads_a_source_through_its_size_check(folder: Path) -> None:
    wrong = ModelSpec(arch="tiny", input_size=80, heightmap_size=(32, 32))
    batches = CalibrationBatches(NpzFolderSource(folder), Preprocessor(wrong))
    with pytest.raises(EdgeqError, match=r"\.npz': heightmap is 64x64, but the model expects 32x32"):
        batches.next_batch()


def test_torch2trt_dataset_items_are_the_feeders_batches(folder: Path) -> None:
    torch = pytest.importorskip("torch")
    from edgeq.export.torch2trt import TorchCalibrationDataset

    heightmaps = calibration_set(folder, SPEC, 2, seed=4)
    data = TorchCalibrationDataset(CalibrationBatches(heightmaps, Preprocessor(SPEC)), device="cpu")
    assert len(data) == 2
    item = data[1]
    assert isinstance(item, list) and len(item) == 1 and isinstance(item[0], torch.Tensor)
    assert np.array_equal(item[0].numpy(), Preprocessor(SPEC)(*heightmaps[1]))
    with pytest.raises(IndexError):
        data[2]
