"""Heightmaps users already have: VPG log folders and folders of ``.npz`` files (calib_data/README.md).

- VPG log (DESIGN.md section 8): ``data/color-heightmaps/%06d.<mode>.color.png`` (BGR uint8) and
  ``data/depth-heightmaps/%06d.<mode>.depth.png`` (uint16, metres = value / 100000). The folder
  given may be the log folder (holding ``data/``), its ``data/`` folder itself, or a folder whose
  sub-folders are logs (e.g. a training run's output); all logs found are read, in name order.
- ``.npz`` folder: one heightmap per file, arrays ``color`` (uint8 H x W x 3, RGB) and ``depth``
  (float32 H x W, metres above the table).

Files are listed when the source opens and read when an item is asked for; any unreadable,
mismatched or unpaired file is refused with its name. Torch-free (numpy, OpenCV).
"""

from __future__ import annotations

import re
import zipfile
from pathlib import Path
from typing import Iterable, List, Tuple, Union

import cv2
import numpy as np

from ..errors import EdgeqError, first_line
from ..fileio import atomic_path
from .source import Heightmap, HeightmapSource

DEPTH_SCALE = 100000.0  # VPG: depth PNG value = round(metres * 100000)
_COLOR_RE = re.compile(r"^(\d+)\.(\w+)\.color\.png$")
_DEPTH_RE = re.compile(r"^(\d+)\.(\w+)\.depth\.png$")

PathLike = Union[str, Path]


class VPGLogSource(HeightmapSource):
    """Heightmap pairs of one or more VPG log folders (``data/{color,depth}-heightmaps``)."""

    def __init__(self, folder: PathLike) -> None:
        self.folder = Path(folder)
        self.pairs: List[Tuple[Path, Path]] = []
        for data_dir in _vpg_data_dirs(self.folder):
            self.pairs.extend(_pair_files(data_dir))
        if not self.pairs:
            raise EdgeqError(f"VPG log '{self.folder}' has no heightmaps in data/color-heightmaps")
        self.description = f"VPG log '{self.folder}'"

    def __len__(self) -> int:
        return len(self.pairs)

    def name_of(self, index: int) -> str:
        return str(self.pairs[index][0])

    def _load(self, index: int) -> Heightmap:
        cpath, dpath = self.pairs[index]
        bgr = cv2.imread(str(cpath), cv2.IMREAD_UNCHANGED)
        if bgr is None:
            raise EdgeqError(f"cannot read '{cpath}' as an image (expected a BGR uint8 PNG)")
        if bgr.dtype != np.uint8 or bgr.ndim != 3 or bgr.shape[2] != 3:
            raise EdgeqError(f"'{cpath}' is {bgr.dtype} with shape {bgr.shape}; expected a 3-channel uint8 PNG")
        raw = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise EdgeqError(f"cannot read '{dpath}' as an image (expected a uint16 PNG, metres * {DEPTH_SCALE:g})")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise EdgeqError(f"'{dpath}' is {raw.dtype} with shape {raw.shape}; expected a 1-channel uint16 PNG")
        if raw.shape != bgr.shape[:2]:
            raise EdgeqError(f"'{dpath}' is {raw.shape[0]}x{raw.shape[1]} but its colour image is {bgr.shape[0]}x{bgr.shape[1]}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), raw.astype(np.float32) / np.float32(DEPTH_SCALE)


class NpzFolderSource(HeightmapSource):
    """One heightmap per ``.npz`` file (arrays ``color`` uint8 RGB, ``depth`` float32 metres)."""

    def __init__(self, folder: PathLike) -> None:
        self.folder = Path(folder)
        self.files = sorted(p for p in self.folder.glob("*.npz") if p.is_file())
        if not self.files:
            raise EdgeqError(f"'{self.folder}' has no .npz heightmaps")
        self.description = f"npz folder '{self.folder}'"

    def __len__(self) -> int:
        return len(self.files)

    def name_of(self, index: int) -> str:
        return str(self.files[index])

    def _load(self, index: int) -> Heightmap:
        path = self.files[index]
        try:
            with np.load(str(path), allow_pickle=False) as z:
                missing = [k for k in ("color", "depth") if k not in z.files]
                if missing:
                    raise EdgeqError(f"'{path}' lacks array(s) {missing}; expected 'color' (uint8 HxWx3 RGB) and 'depth' (float32 HxW m)")
                return z["color"], z["depth"]
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
            if isinstance(e, EdgeqError):
                raise
            raise EdgeqError(f"cannot read '{path}' as .npz: {first_line(e, limit=120)}") from None


def open_source(folder: PathLike) -> HeightmapSource:
    """The heightmap source in ``folder``: a VPG log (or logs), else a folder of ``.npz`` files."""
    folder = Path(folder)
    if not folder.exists():
        raise EdgeqError(f"data folder '{folder}' does not exist")
    if not folder.is_dir():
        raise EdgeqError(f"data path '{folder}' is not a folder; expected a VPG log folder or a folder of .npz heightmaps")
    if _vpg_data_dirs(folder):
        return VPGLogSource(folder)
    if any(folder.glob("*.npz")):
        return NpzFolderSource(folder)
    what = "is empty" if not any(folder.iterdir()) else "holds no heightmaps"
    raise EdgeqError(
        f"data folder '{folder}' {what}; expected a VPG log (data/color-heightmaps/*.color.png with "
        "data/depth-heightmaps/*.depth.png) or .npz files with 'color' and 'depth'"
    )


def _vpg_data_dirs(folder: Path) -> List[Path]:
    """The VPG ``data/`` folders at or just below ``folder``."""
    if (folder / "color-heightmaps").is_dir():
        return [folder]
    if (folder / "data" / "color-heightmaps").is_dir():
        return [folder / "data"]
    if not folder.is_dir():
        return []
    return sorted(p / "data" for p in folder.iterdir() if (p / "data" / "color-heightmaps").is_dir())


def _pair_files(data_dir: Path) -> List[Tuple[Path, Path]]:
    cdir, ddir = data_dir / "color-heightmaps", data_dir / "depth-heightmaps"
    if not ddir.is_dir():
        raise EdgeqError(f"'{cdir}' has no sibling '{ddir.name}' folder (VPG logs keep both)")
    colors = {}
    for p in sorted(cdir.iterdir()):
        if p.name.startswith("."):  # hidden files, e.g. another writer's temporary files
            continue
        m = _COLOR_RE.match(p.name)
        if not m:
            raise EdgeqError(f"'{p}' is not a VPG colour heightmap; expected names like 000012.0.color.png")
        colors[(int(m.group(1)), m.group(2))] = p
    depths = {}
    for p in sorted(ddir.iterdir()):
        if p.name.startswith("."):
            continue
        m = _DEPTH_RE.match(p.name)
        if not m:
            raise EdgeqError(f"'{p}' is not a VPG depth heightmap; expected names like 000012.0.depth.png")
        depths[(int(m.group(1)), m.group(2))] = p
    for key in sorted(set(colors) ^ set(depths)):
        lone = colors.get(key) or depths.get(key)
        raise EdgeqError(f"'{lone}' has no matching {'depth' if key in colors else 'colour'} heightmap")
    return [(colors[k], depths[k]) for k in sorted(colors)]


# -- writers (synthetic sets, tests, exporting a selection) -------------------------------------
def write_vpg_heightmap(data_dir: PathLike, index: int, color: np.ndarray, depth: np.ndarray, mode: str = "0") -> None:
    """Write one heightmap pair as VPG's logger does (``data_dir`` is the log's ``data/``)."""
    data_dir = Path(data_dir)
    d = np.rint(np.clip(depth, 0.0, 65535 / DEPTH_SCALE) * DEPTH_SCALE).astype(np.uint16)
    for sub, name, img in (
        ("color-heightmaps", f"{index:06d}.{mode}.color.png", cv2.cvtColor(color, cv2.COLOR_RGB2BGR)),
        ("depth-heightmaps", f"{index:06d}.{mode}.depth.png", d),
    ):
        dest = data_dir / sub / name
        ok, buf = cv2.imencode(".png", img)
        if not ok:
            raise EdgeqError(f"could not encode '{dest}' as PNG")
        with atomic_path(dest) as tmp:
            tmp.write_bytes(buf.tobytes())


def write_npz_heightmap(path: PathLike, color: np.ndarray, depth: np.ndarray) -> None:
    """Write one heightmap pair as an ``.npz`` (compressed)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, color=color.astype(np.uint8), depth=depth.astype(np.float32))


def write_heightmaps(folder: PathLike, pairs: Iterable[Heightmap], fmt: str = "npz") -> Path:
    """Write heightmaps into ``folder`` as ``npz`` files or a ``vpg`` log layout."""
    folder = Path(folder)
    if fmt not in ("npz", "vpg"):
        raise EdgeqError(f"unknown heightmap format '{fmt}'; valid: npz, vpg")
    for i, (color, depth) in enumerate(pairs):
        if fmt == "npz":
            write_npz_heightmap(folder / f"{i:06d}.npz", color, depth)
        else:
            write_vpg_heightmap(folder / "data", i, color, depth)
    return folder
