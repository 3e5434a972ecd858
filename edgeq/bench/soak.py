"""A soak you can rerun: N decision steps on varied heightmaps, memory and latency over time.

``edgeq bench --soak N`` or ``python -m edgeq.bench.soak MODEL N``. The heightmaps cycle
through synthetic tabletops, each step with fresh sensor noise and a random shift, so no two
steps see the same input. Reported: RSS at the end of warm-up and at the end, its growth (a
leak shows as growth after warm-up), p50 / p99 per window of steps and their drift from the
first window to the last, p99/p50 overall, CPU time per step, and the load at start and end.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import numpy as np

from ..errors import EdgeqError
from .stats import Summary, load_now, load_verdict, machine_info, rss_mb


def _varied(scenes: List[Any], i: int, rng: np.random.Generator) -> Any:
    color, depth = scenes[i % len(scenes)]
    shift = tuple(int(v) for v in rng.integers(-8, 9, size=2))
    c = np.roll(color, shift, axis=(0, 1))
    d = np.roll(depth, shift, axis=(0, 1)) + rng.normal(0, 0.0005, size=depth.shape).astype(np.float32) * (
        depth > 0
    )
    return c, np.maximum(d, 0.0).astype(np.float32)


@dataclass(frozen=True)
class SoakOptions:
    """What a soak runs: ``steps`` steps on one ``backend`` with ``threads``, figures per ``window``
    steps after ``warmup`` steps, heightmaps and their noise drawn with ``seed``."""

    steps: int
    backend: str = "auto"
    threads: Optional[int] = None
    window: int = 1000
    warmup: int = 500
    seed: int = 0


@dataclass(frozen=True)
class SoakSamples:
    """What a soak measured: ms per step, ``[step, RSS MB]`` marks, the runtime's description, and
    the CPU and wall seconds of the steps."""

    ms: List[float]
    rss: List[List[float]]
    describe: str
    cpu_s: float
    wall_s: float


def soak(
    model: Path, options: SoakOptions, progress: Optional[Callable[[str, int, int], None]] = None
) -> Dict[str, Any]:
    """Run ``options.steps`` steps; the report dict described in the module docstring."""
    from ..data.synth import synth_scenes
    from ..runtime.runtime import Runtime

    steps, window, warmup = options.steps, options.window, options.warmup
    if not isinstance(steps, int) or steps < 2 * window or warmup >= steps:
        raise EdgeqError(
            f"soak steps {steps!r} is not accepted; expected an int >= 2 x window ({2 * window}) and > warmup"
        )
    machine = machine_info(options.threads)
    rng = np.random.default_rng(options.seed)
    scenes = synth_scenes(64, seed=options.seed)
    rt = Runtime(model, backend=options.backend, threads=options.threads, stats_window=window)
    ms: List[float] = []
    rss: List[List[float]] = []
    c0, w0 = time.process_time(), time.perf_counter()
    try:
        for i in range(steps):
            color, depth = _varied(scenes, i, rng)
            rt.step(color, depth)  # the repeat rule on, as on a robot
            ms.append(rt.timings("total")[-1])
            if i == warmup - 1 or (i + 1) % window == 0 or i == steps - 1:
                rss.append([i + 1, rss_mb()])
            if progress and (i + 1) % 100 == 0:
                progress("soak", i + 1, steps)
        describe = rt.describe()
    finally:
        rt.close()
    samples = SoakSamples(ms, rss, describe, time.process_time() - c0, time.perf_counter() - w0)
    machine["load_end"] = load_now()
    return _soak_report(samples, options, machine)


def _soak_report(samples: SoakSamples, options: SoakOptions, machine: Dict[str, Any]) -> Dict[str, Any]:
    ms, rss, warmup, window = samples.ms, samples.rss, options.warmup, options.window
    after = ms[warmup:]
    windows = [Summary.of(after[i : i + window]) for i in range(0, len(after) - window + 1, window)]
    rss_warm = next(v for n, v in rss if n >= warmup)
    overall = Summary.of(after)
    first, last = windows[0], windows[-1]
    report = {
        "runtime": samples.describe,
        "steps": len(ms),
        "warmup": warmup,
        "window": window,
        "machine": machine,
        "rss_mb_after_warmup": rss_warm,
        "rss_mb_end": rss[-1][1],
        "rss_growth_mb": rss[-1][1] - rss_warm,
        "rss_mb": rss,
        "p50_ms": overall.median,
        "p99_ms": overall.p99,
        "tail": overall.tail,
        "p50_drift": last.median / first.median,
        "p99_drift": last.p99 / first.p99,
        "windows": [{"p50_ms": w.median, "p99_ms": w.p99} for w in windows],
        "cpu_ms_per_step": samples.cpu_s / len(ms) * 1000.0,
        "wall_s": samples.wall_s,
    }
    report["warning"] = load_verdict(machine)
    return report


def format_soak(r: Dict[str, Any]) -> str:
    m = r["machine"]
    lines = [
        f"soak: {r['steps']} steps of {r['runtime']} (warm-up {r['warmup']}, windows of {r['window']})",
        f"RSS after warm-up {r['rss_mb_after_warmup']:.1f} MB, at the end {r['rss_mb_end']:.1f} MB: growth "
        f"{r['rss_growth_mb']:+.2f} MB",
        f"step p50 {r['p50_ms']:.2f} ms, p99 {r['p99_ms']:.2f} ms, p99/p50 {r['tail']:.2f}; "
        f"drift first->last window: p50 x{r['p50_drift']:.2f}, p99 x{r['p99_drift']:.2f}",
        f"CPU {r['cpu_ms_per_step']:.2f} ms per step, wall {r['wall_s']:.0f} s; load {m.get('load_start')} "
        f"-> {m.get('load_end')} on {m.get('usable_cores')} cores ({m.get('cpu')})",
    ]
    if r.get("warning"):
        lines.append(r["warning"])
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m edgeq.bench.soak", description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("steps", type=int)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--window", type=int, default=1000)
    ap.add_argument("--warmup", type=int, default=500)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    try:
        r = soak(a.model, SoakOptions(a.steps, a.backend, a.threads, a.window, a.warmup))
    except EdgeqError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_soak(r))
    if a.json is not None:
        from ..fileio import atomic_write_text

        atomic_write_text(a.json, json.dumps(r, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
