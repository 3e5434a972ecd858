"""Time full decision steps (heightmap in, action out) per backend, on realistic heightmaps.

Each entry is a backend, optionally with its own zoo model (``vpg-loop@vpg``: VPG's network in
VPG's loop, beside FCN backends of the main model). For each: build an ``edgeq.Runtime`` on the
file that backend runs (see :mod:`edgeq.bench.prepare`), warm up, then step through synthetic
tabletops (``edgeq.data.synth``) with the repeat rule off so every backend sees the same
decisions to make. A backend whose first step takes longer than ``slow_s`` gets no warm-up
and ``steps_slow`` timed steps in all, the first included (VPG's loop at 640 is ~1.5 TMAC a step).

Reported per backend: median / p90 / p99 step ms, Hz, inference share of the step, the step
time outside the network, MACs per step and achieved GMAC/s, model file size, and decision
agreement with the first entry running the same model (same action on the same heightmaps).
"""

from __future__ import annotations

import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple, Union

import numpy as np

from .. import __version__
from ..errors import EdgeqError
from ..runtime.backends import backend_info
from .prepare import DEFAULT_CACHE, ModelFiles, needed_kind

Progress = Callable[[str, int, int], None]  # (what, done, total)


@dataclass
class BenchRow:
    """The figures of one backend."""

    entry: str
    backend: str
    describe: str
    model: str
    arch: str
    file: str
    file_mb: float
    precision: str
    steps: int
    median_ms: float
    p90_ms: float
    p99_ms: float
    hz: float
    inference_ms: float
    outside_ms: float  # step time minus network time (preprocess + postprocess + checks)
    inference_share: float
    macs_per_step: Optional[int]
    gmacs_per_s: Optional[float]
    agreement: Optional[float]
    agreement_with: Optional[str]
    actions: List[List[int]] = field(default_factory=list, repr=False)


@dataclass
class BenchReport:
    rows: List[BenchRow]
    settings: Dict[str, Any]
    machine: Dict[str, Any]

    def to_dict(self) -> Dict[str, Any]:
        return {"settings": self.settings, "machine": self.machine, "rows": [asdict(r) for r in self.rows]}


def parse_entries(backends: Union[str, List[str]], default_source: str) -> List[Tuple[str, str]]:
    """``"vpg-loop@vpg,torch,ort-int8"`` -> [(backend, model source)], names checked."""
    items = backends.split(",") if isinstance(backends, str) else list(backends)
    out: List[Tuple[str, str]] = []
    for raw in (x.strip() for x in items):
        if not raw:
            continue
        name, _, source = raw.partition("@")
        info = backend_info(name)  # unknown -> did-you-mean
        out.append((info.name, source.strip() or default_source))
    if not out:
        raise EdgeqError("give at least one backend, e.g. --backend ort-fp32,ort-int8")
    return out


def machine_info() -> Dict[str, Any]:
    import os

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "edgeq": __version__}


def _macs_per_step(spec: Any, info: Dict[str, Any]) -> Optional[int]:
    per_image = info.get("macs_per_image")
    if per_image is None:
        try:
            from ..models import model_info

            per_image = model_info(spec.arch).exact_macs
        except (EdgeqError, ImportError):
            return None
    return int(per_image) * spec.num_rotations


def bench_one(
    backend: str,
    path: Path,
    scenes: List[Tuple[np.ndarray, np.ndarray]],
    steps: int,
    warmup: int,
    steps_slow: int,
    slow_s: float,
    threads: Optional[int],
    progress: Optional[Progress] = None,
    log: Optional[Callable[[str], None]] = None,
) -> Tuple[Any, List[float], List[float], List[Tuple[int, int, int, int]]]:
    """(runtime, total ms per step, inference ms per step, action key per scene index)."""
    from ..runtime.runtime import Runtime

    rt = Runtime(path, backend=backend, threads=threads)
    if log:
        log(f"{backend}: first step ({rt.describe()})")
    t0 = time.perf_counter()
    actions = [rt.step(*scenes[0], previous=None).key()]
    slow = time.perf_counter() - t0 > slow_s
    if slow:  # no warm-up to spare: the first step is a timed one
        first_total, first_inf = rt.timings("total"), rt.timings("inference")
        n_warm, n_steps = 0, min(steps, steps_slow) - 1
    else:
        first_total, first_inf = [], []
        n_warm, n_steps = max(0, warmup - 1), steps
        rt.reset_stats()
    total = n_warm + n_steps
    for i in range(n_warm):
        rt.step(*scenes[(i + 1) % len(scenes)], previous=None)
        if progress:
            progress(backend, i + 1, total)
    if not slow:
        rt.reset_stats()
    start = 1 if slow else 0  # scene index of the first timed step after the first one
    for i in range(n_steps):
        j = (start + i) % len(scenes)
        a = rt.step(*scenes[j], previous=None)
        if start + i < len(scenes) and start + i >= len(actions):
            actions.append(a.key())
        if progress:
            progress(backend, n_warm + i + 1, total)
    totals = rt.timings("total") if slow else first_total + rt.timings("total")
    infs = rt.timings("inference") if slow else first_inf + rt.timings("inference")
    return rt, totals, infs, actions


def run_bench(
    backends: Union[str, List[str]],
    model: Optional[Union[str, Path]] = None,
    arch: Optional[str] = None,
    steps: int = 100,
    warmup: int = 10,
    steps_slow: int = 3,
    slow_s: float = 2.0,
    threads: Optional[int] = None,
    seed: int = 0,
    scenes: int = 32,
    cache_dir: Path = DEFAULT_CACHE,
    progress: Optional[Progress] = None,
    log: Optional[Callable[[str], None]] = None,
) -> BenchReport:
    """Benchmark full steps of each backend; see the module docstring."""
    if (model is None) == (arch is None):
        raise EdgeqError("give exactly one of --model PATH or --arch NAME")
    for name, v, low in (("steps", steps, 1), ("warmup", warmup, 0), ("steps-slow", steps_slow, 1), ("scenes", scenes, 1)):
        if not isinstance(v, int) or v < low:
            raise EdgeqError(f"{name} {v!r} is not accepted; expected an int >= {low}")
    source = str(model if model is not None else arch)
    entries = parse_entries(backends, source)
    from ..data.synth import synth_scenes

    heightmaps = synth_scenes(scenes, seed=seed)
    files: Dict[str, ModelFiles] = {}
    rows: List[BenchRow] = []
    first_of: Dict[str, BenchRow] = {}
    for name, src in entries:
        info = backend_info(name)
        if src not in files:
            files[src] = ModelFiles(src, seed=seed, cache_dir=cache_dir, progress=progress is not None)
        if log:
            log(f"{name}: preparing {needed_kind(info)} model of {files[src].label}")
        path = files[src].get(needed_kind(info))
        rt, total, inference, actions = bench_one(name, path, heightmaps, steps, warmup, steps_slow, slow_s, threads,
                                                 progress, log)
        tot, inf = np.asarray(total), np.asarray(inference)
        med = float(np.median(tot))
        macs = _macs_per_step(rt.spec, rt.file_info)
        ref = first_of.get(src)
        agreement = None
        if ref is not None:
            n = min(len(ref.actions), len(actions))
            agreement = float(np.mean([tuple(ref.actions[i]) == actions[i] for i in range(n)])) if n else None
        row = BenchRow(
            entry=f"{name}@{src}" if src != source else name,
            backend=name,
            describe=rt.backend.describe(),
            model=files[src].label,
            arch=rt.spec.arch,
            file=str(path),
            file_mb=Path(path).stat().st_size / 1e6,
            precision=str(rt.file_info.get("precision", "fp32")),
            steps=len(tot),
            median_ms=med,
            p90_ms=float(np.percentile(tot, 90)),
            p99_ms=float(np.percentile(tot, 99)),
            hz=1000.0 / med,
            inference_ms=float(np.median(inf)),
            outside_ms=float(np.median(tot - inf)),
            inference_share=float(np.median(inf / tot)),
            macs_per_step=macs,
            gmacs_per_s=(macs / (float(np.median(inf)) / 1000.0) / 1e9) if macs else None,
            agreement=agreement,
            agreement_with=ref.entry if ref is not None else None,
            actions=[list(a) for a in actions],
        )
        rt.close()
        rows.append(row)
        first_of.setdefault(src, row)
    settings = {"model": str(model) if model is not None else None, "arch": arch, "backends": [f"{b}@{s}" for b, s in entries],
                "steps": steps, "warmup": warmup, "steps_slow": steps_slow, "slow_s": slow_s, "threads": threads,
                "seed": seed, "scenes": scenes, "heightmaps": f"edgeq.data.synth seed {seed}, {scenes} scenes"}
    return BenchReport(rows, settings, machine_info())
