"""Heightmaps users already have: VPG log folders and folders of ``.npz`` files (calib_data/README.md).

- VPG log (docs/design.md §8): ``data/color-heightmaps/%06d.<mode>.color.png`` (BGR uint8) and
  ``data/depth-heightmaps/%06d.<mode>.depth.png`` (uint16, metres = value / 100000). The folder
  given may be the log folder (holding ``data/``), its ``data/`` folder itself, or a folder whose
  sub-folders are logs (e.g. a training run's output); all logs found are read, in name order.
- ``.npz`` folder: one heightmap per file, arrays ``color`` (uint8 H x W x 3, RGB) and ``depth``
  (float32 H x W, metres above the table).

Files are listed when the source opens and read when an item is asked for; any unreadable,
mismatched or unpaired file is refused with its name. Torch-free (numpy, OpenCV).
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Iterable, List, Tuple

import numpy as np

from ..errors import EdgeqError, choice_error, first_line
from ..fileio import PathLike, atomic_path
from .source import Heightmap, HeightmapSource
from .vpg_format import COLOR_DIR, COLOR_NAME, DEPTH_DIR, DEPTH_NAME, read_pair, write_state

#: The folder layouts :func:`write_heightmaps` writes (and :func:`open_source` reads).
FORMATS = ("npz", "vpg")


class _FileSource(HeightmapSource):
    """A source with one file (or file pair) per item, listed when it opens; ``files`` name them."""

    files: List[Path]

    def __len__(self) -> int:
        return len(self.files)

    def name_of(self, index: int) -> str:
        return str(self.files[index])


class VPGLogSource(_FileSource):
    """Heightmap pairs of one or more VPG log folders (``data/{color,depth}-heightmaps``)."""

    def __init__(self, folder: PathLike) -> None:
        self.folder = Path(folder)
        self.pairs: List[Tuple[Path, Path]] = []
        for data_dir in _vpg_data_dirs(self.folder):
            self.pairs.extend(_pair_files(data_dir))
        if not self.pairs:
            raise EdgeqError(f"VPG log '{self.folder}' has no heightmaps in data/color-heightmaps")
        self.files = [color for color, _ in self.pairs]
        self.description = f"VPG log '{self.folder}'"

    def _load(self, index: int) -> Heightmap:
        return read_pair(*self.pairs[index])


class NpzFolderSource(_FileSource):
    """One heightmap per ``.npz`` file (arrays ``color`` uint8 RGB, ``depth`` float32 metres)."""

    def __init__(self, folder: PathLike) -> None:
        self.folder = Path(folder)
        self.files = sorted(p for p in self.folder.glob("*.npz") if p.is_file())
        if not self.files:
            raise EdgeqError(f"'{self.folder}' has no .npz heightmaps")
        self.description = f"npz folder '{self.folder}'"

    def _load(self, index: int) -> Heightmap:
        path = self.files[index]
        try:
            with np.load(str(path), allow_pickle=False) as z:
                missing = [k for k in ("color", "depth") if k not in z.files]
                if missing:
                    raise EdgeqError(
                        f"'{path}' lacks array(s) {missing}; expected 'color' (uint8 HxWx3 RGB) and 'depth' "
                        "(float32 HxW m)"
                    )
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
        raise EdgeqError(
            f"data path '{folder}' is not a folder; expected a VPG log folder or a folder of .npz heightmaps"
        )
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
    if (folder / COLOR_DIR).is_dir():
        return [folder]
    if (folder / "data" / COLOR_DIR).is_dir():
        return [folder / "data"]
    if not folder.is_dir():
        return []
    return sorted(p / "data" for p in folder.iterdir() if (p / "data" / COLOR_DIR).is_dir())


def _pair_files(data_dir: Path) -> List[Tuple[Path, Path]]:
    cdir, ddir = data_dir / COLOR_DIR, data_dir / DEPTH_DIR
    if not ddir.is_dir():
        raise EdgeqError(f"'{cdir}' has no sibling '{ddir.name}' folder (VPG logs keep both)")
    colors = {}
    for p in sorted(cdir.iterdir()):
        if p.name.startswith("."):  # hidden files, e.g. another writer's temporary files
            continue
        m = COLOR_NAME.match(p.name)
        if not m:
            raise EdgeqError(f"'{p}' is not a VPG colour heightmap; expected names like 000012.0.color.png")
        colors[(int(m.group(1)), m.group(2))] = p
    depths = {}
    for p in sorted(ddir.iterdir()):
        if p.name.startswith("."):
            continue
        m = DEPTH_NAME.match(p.name)
        if not m:
            raise EdgeqError(f"'{p}' is not a VPG depth heightmap; expected names like 000012.0.depth.png")
        depths[(int(m.group(1)), m.group(2))] = p
    for key in sorted(set(colors) ^ set(depths)):
        lone = colors.get(key) or depths.get(key)
        raise EdgeqError(f"'{lone}' has no matching {'depth' if key in colors else 'colour'} heightmap")
    return [(colors[k], depths[k]) for k in sorted(colors)]


# -- writers (synthetic sets, tests, exporting a selection) -------------------------------------
def write_vpg_heightmap(
    data_dir: PathLike, index: int, color: np.ndarray, depth: np.ndarray, mode: str = "0"
) -> None:
    """Write one heightmap pair as VPG's logger does (``data_dir`` is the log's ``data/``)."""
    write_state(data_dir, index, color, depth, mode)


def write_npz_heightmap(path: PathLike, color: np.ndarray, depth: np.ndarray) -> None:
    """Write one heightmap pair as an ``.npz`` (compressed)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, color=color.astype(np.uint8), depth=depth.astype(np.float32))


def check_format(fmt: str) -> str:
    """``fmt`` if it is a heightmap folder format edgeq writes, else a one-line error."""
    if fmt not in FORMATS:
        raise choice_error("heightmap format", fmt, FORMATS)
    return fmt


def write_heightmaps(folder: PathLike, pairs: Iterable[Heightmap], fmt: str = "npz") -> Path:
    """Write heightmaps into ``folder`` as ``npz`` files or a ``vpg`` log layout (item i -> index i)."""
    folder = Path(folder)
    check_format(fmt)
    for i, (color, depth) in enumerate(pairs):
        if fmt == "npz":
            write_npz_heightmap(folder / f"{i:06d}.npz", color, depth)
        else:
            write_vpg_heightmap(folder / "data", i, color, depth)
    return folder
