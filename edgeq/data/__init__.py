"""Heightmap data for calibration and evaluation: VPG logs, .npz folders, synthetic tabletops.

All three are :class:`HeightmapSource` objects (indexable, rewindable, random draws by seed).
Torch-free.
"""

from __future__ import annotations

from .calibration import calibration_set, calibration_source
from .readers import NpzFolderSource, VPGLogSource, open_source, write_heightmaps
from .source import Heightmap, HeightmapSource, Subset
from .synth import SynthSource, render_scene, synth_scenes

__all__ = [
    "Heightmap",
    "HeightmapSource",
    "NpzFolderSource",
    "Subset",
    "SynthSource",
    "VPGLogSource",
    "calibration_set",
    "calibration_source",
    "open_source",
    "render_scene",
    "synth_scenes",
    "write_heightmaps",
]
