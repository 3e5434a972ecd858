"""VPG log folders and .npz folders, read back; bad files named in one-line errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edgeq.data import NpzFolderSource, SynthSource, VPGLogSource, open_source, write_heightmaps
from edgeq.data.readers import write_npz_heightmap, write_vpg_heightmap
from edgeq.errors import EdgeqError


@pytest.fixture(scope="module")
def scenes():
    src = SynthSource(4, seed=1)
    return [src[i] for i in range(4)]


def test_vpg_log_round_trip_within_1e5_m(tmp_path: Path, scenes) -> None:
    log = tmp_path / "logs" / "2024-01-01"
    write_heightmaps(log, scenes, fmt="vpg")
    # VPG's own layout: BGR colour PNG, uint16 depth in 1e-5 m
    import cv2

    bgr = cv2.imread(str(log / "data" / "color-heightmaps" / "000002.0.color.png"))
    assert np.array_equal(bgr[:, :, ::-1], scenes[2][0])
    raw = cv2.imread(str(log / "data" / "depth-heightmaps" / "000002.0.depth.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and int(raw.max()) == int(round(float(scenes[2][1].max()) * 100000))
    for folder in (log, log / "data", tmp_path / "logs"):  # the log, its data/, a folder of logs
        src = open_source(folder)
        assert isinstance(src, VPGLogSource) and len(src) == 4
        for (color, depth), (c0, d0) in zip(src, scenes):
            assert np.array_equal(color, c0)
            assert np.abs(depth - d0).max() <= 1e-5


def test_vpg_log_written_by_hand_is_read(tmp_path: Path) -> None:
    import cv2

    data = tmp_path / "data"
    (data / "color-heightmaps").mkdir(parents=True)
    (data / "depth-heightmaps").mkdir(parents=True)
    bgr = np.zeros((224, 224, 3), np.uint8)
    bgr[10, 20] = (255, 0, 0)  # blue in BGR
    cv2.imwrite(str(data / "color-heightmaps" / "000007.0.color.png"), bgr)
    d = np.zeros((224, 224), np.uint16)
    d[10, 20] = 2345  # 0.02345 m
    cv2.imwrite(str(data / "depth-heightmaps" / "000007.0.depth.png"), d)
    color, depth = open_source(tmp_path)[0]
    assert tuple(color[10, 20]) == (0, 0, 255)  # RGB
    assert depth[10, 20] == pytest.approx(0.02345, abs=1e-7) and depth.sum() == pytest.approx(
        0.02345, abs=1e-6
    )


def test_npz_round_trip_is_exact(tmp_path: Path, scenes) -> None:
    write_heightmaps(tmp_path, scenes, fmt="npz")
    src = open_source(tmp_path)
    assert isinstance(src, NpzFolderSource) and len(src) == 4
    for (color, depth), (c0, d0) in zip(src, scenes):
        assert np.array_equal(color, c0) and np.array_equal(depth, d0)


def test_empty_and_unknown_folders(tmp_path: Path) -> None:
    with pytest.raises(EdgeqError, match="is empty"):
        open_source(tmp_path)
    (tmp_path / "notes.txt").write_text("hi")
    with pytest.raises(EdgeqError, match="holds no heightmaps"):
        open_source(tmp_path)
    with pytest.raises(EdgeqError, match="does not exist"):
        open_source(tmp_path / "nope")


def test_bad_vpg_files_are_named(tmp_path: Path, scenes) -> None:
    data = tmp_path / "data"
    for i, (c, d) in enumerate(scenes[:2]):
        write_vpg_heightmap(data, i, c, d)
    bad = data / "color-heightmaps" / "000001.0.color.png"
    bad.write_bytes(b"this is not a png")
    src = open_source(tmp_path)
    src[0]
    with pytest.raises(EdgeqError, match="000001.0.color.png"):
        src[1]
    (data / "depth-heightmaps" / "000009.0.depth.png").write_bytes(b"")
    with pytest.raises(EdgeqError, match=r"000009.0.depth.png' has no matching colour"):
        open_source(tmp_path)
    (data / "depth-heightmaps" / "000009.0.depth.png").unlink()
    (data / "color-heightmaps" / "readme.txt").write_text("x")
    with pytest.raises(EdgeqError, match="readme.txt' is not a VPG colour heightmap"):
        open_source(tmp_path)


def test_bad_npz_and_mixed_sizes_are_named(tmp_path: Path, scenes) -> None:
    write_npz_heightmap(tmp_path / "a.npz", *scenes[0])
    write_npz_heightmap(tmp_path / "b.npz", scenes[1][0][:200, :200].copy(), scenes[1][1][:200, :200].copy())
    np.savez(tmp_path / "c.npz", rgb=scenes[2][0])
    (tmp_path / "d.npz").write_bytes(b"junk")
    src = open_source(tmp_path)
    assert src.check(0, (224, 224))[0].shape == (224, 224, 3)
    with pytest.raises(EdgeqError, match=r"b\.npz': heightmap is 200x200"):
        src.check(1, (224, 224))
    with pytest.raises(EdgeqError, match=r"c\.npz' lacks array"):
        src[2]
    with pytest.raises(EdgeqError, match=r"cannot read '.*d\.npz'"):
        src[3]


def test_draw_and_split(scenes) -> None:
    src = SynthSource(50, seed=0)
    a = src.draw(10, seed=7)
    assert a == src.draw(10, seed=7) and len(set(a)) == 10 and a != src.draw(10, seed=8)
    calib, held = src.split(30, 40, seed=7)
    assert len(calib) == 30 and len(held) == 20 and not set(calib) & set(held)
    with pytest.raises(EdgeqError, match="asked for 51 heightmaps but .* has only 50"):
        src.draw(51, seed=0)
