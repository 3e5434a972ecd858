"""Several models on the same scenarios and seeds, with paired differences (the paper's Table 2).

Every model meets exactly the same runs: the run seeds depend only on (seed, scenario, run),
so run r of scenario s starts from the same jittered poses for each model. Each model's
metrics are :func:`edgeq.sim.evaluate.evaluate`'s (mean and std over scenarios). The difference
of a model to the first (the baseline, e.g. fp32) is paired per run: completion (0 or 100 per
run), grasp success (runs where both grasped), action efficiency (runs both completed); its mean
and standard error ``std(d, ddof=1) / sqrt(n)`` over the n pairs.
"""

from __future__ import annotations

import json
import math
import os
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from ..errors import EdgeqError
from ..fileio import PathLike, atomic_write_text, save_figure
from .eval_options import eval_options
from .evaluate import EvalReport, RunResult, evaluate

METRICS = ("completion", "grasp_success", "efficiency")
LABELS = {
    "completion": "completion %",
    "grasp_success": "grasp success %",
    "efficiency": "action efficiency %",
}


@dataclass(frozen=True)
class PairedDiff:
    """Mean paired difference (model - baseline) in points, its standard error and n pairs."""

    mean: Optional[float]
    se: Optional[float]
    n: int

    @classmethod
    def of(cls, diffs: Sequence[float]) -> PairedDiff:
        d = [float(x) for x in diffs]
        if not d:
            return cls(None, None, 0)
        se = statistics.stdev(d) / math.sqrt(len(d)) if len(d) > 1 else None
        return cls(statistics.fmean(d), se, len(d))

    def text(self) -> str:
        if self.mean is None:
            return "-"
        return (
            f"{self.mean:+.1f} ± {self.se:.1f} (n={self.n})"
            if self.se is not None
            else f"{self.mean:+.1f} (n=1)"
        )


def _run_value(r: RunResult, metric: str) -> Optional[float]:
    if metric == "completion":
        return 100.0 * r.completed
    return r.grasp_success if metric == "grasp_success" else r.efficiency


def paired(base: EvalReport, other: EvalReport) -> Dict[str, PairedDiff]:
    """Per-run paired differences ``other - base`` of the three metrics."""
    runs = {(r.scenario, r.run): r for s in base.scenarios for r in s.runs}
    out = {}
    for metric in METRICS:
        diffs = []
        for s in other.scenarios:
            for r in s.runs:
                b = runs.get((r.scenario, r.run))
                if b is None or b.seed != r.seed:
                    raise EdgeqError(f"run {r.scenario}/{r.run} is not paired (different seeds or scenarios)")
                vb, vo = _run_value(b, metric), _run_value(r, metric)
                if vb is not None and vo is not None:
                    diffs.append(vo - vb)
        out[metric] = PairedDiff.of(diffs)
    return out


@dataclass
class CompareReport:
    models: List[str]
    reports: List[EvalReport]

    def differences(self) -> List[Dict[str, PairedDiff]]:
        """Paired differences of models 2.. to model 1."""
        return [paired(self.reports[0], r) for r in self.reports[1:]]

    def labels(self) -> List[str]:
        """Short model names for tables: the fewest trailing path parts that tell them apart
        (``a/m.onnx``, ``b/m.onnx`` -> ``a/m.onnx``, ``b/m.onnx``; ``x/a.onnx`` -> ``a.onnx``)."""
        parts = [Path(m).parts for m in self.models]
        for k in range(1, max(len(p) for p in parts) + 1):
            short = ["/".join(p[-k:]) for p in parts]
            if len(set(short)) == len(short):
                return short
        return list(self.models)

    def rows(self) -> List[Tuple[str, str, str, str]]:
        out = []
        names = self.labels()
        for name, rep in zip(names, self.reports):
            o = rep.overall()
            out.append((name, *(o[m].text() for m in METRICS)))
        for name, diff in zip(names[1:], self.differences()):
            out.append((f"{name} - {names[0]} (paired)", *(diff[m].text() for m in METRICS)))
        return out

    def to_dict(self) -> Dict[str, Any]:
        from dataclasses import asdict

        return {
            "models": self.models,
            "baseline": self.models[0],
            "config": self.reports[0].config,
            "metrics_unit": "percent",
            "overall": {
                n: {k: asdict(v) for k, v in r.overall().items()} for n, r in zip(self.models, self.reports)
            },
            "paired_difference_to_baseline": {
                n: {k: asdict(v) for k, v in d.items()} for n, d in zip(self.models[1:], self.differences())
            },
            "pushes": {n: rep.pushes()["pushes"] for n, rep in zip(self.models, self.reports)},
            "actions": {n: rep.pushes()["actions"] for n, rep in zip(self.models, self.reports)},
            "reports": [r.to_dict() for r in self.reports],
        }

    def save_json(self, path: PathLike) -> Path:
        atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")
        return Path(path)

    def save_png(self, path: PathLike, backend: Optional[str] = None) -> Path:
        """Bars: each metric per model (mean ± std over scenarios, n above each bar); the paired
        differences (± SE, n pairs). A metric with no value (no grasp, no completed run) gets no bar,
        only "n/a" at its place. The title states the scenarios, runs, backend, seed and machine."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (ax, dx) = plt.subplots(1, 2, figsize=(11, 4.6), dpi=110, gridspec_kw={"width_ratios": [3, 2]})
        width = 0.8 / len(self.models)
        names = self.labels()
        for i, (name, rep) in enumerate(zip(names, self.reports)):
            o = rep.overall()
            xs = [j + i * width for j in range(len(METRICS))]
            have = [(x, o[m]) for x, m in zip(xs, METRICS) if o[m].mean is not None]
            bars = ax.bar(
                [x for x, _ in have],
                [v.mean for _, v in have],
                width,
                yerr=[v.std or 0.0 for _, v in have],
                capsize=3,
                label=name,
                color=f"C{i}",
            )
            for b, (_, v) in zip(bars, have):
                ax.text(
                    b.get_x() + b.get_width() / 2,
                    v.mean + (v.std or 0.0) + 1,
                    f"{v.mean:.1f}\nn={v.n}",
                    ha="center",
                    va="bottom",
                    fontsize=6.5,
                )
            for x, m in zip(xs, METRICS):
                if o[m].mean is None:
                    ax.text(x, 2, "n/a", ha="center", va="bottom", fontsize=7, color=f"C{i}")
        ax.set_xticks(
            [j + 0.4 - width / 2 for j in range(len(METRICS))], [LABELS[m] for m in METRICS], fontsize=8
        )
        ax.set_ylim(0, 125)
        ax.set_xlim(-0.5, len(METRICS) - 0.5 + 0.8 - width)
        ax.legend(
            fontsize=7, loc="upper center", ncol=len(self.models), bbox_to_anchor=(0.5, 1.0), frameon=False
        )
        over = "runs" if self.reports[0].config.get("random") else "scenarios"
        ax.set_title(f"mean ± std over {over}; n: {over} with a value", fontsize=9)
        for i, (name, d) in enumerate(zip(names[1:], self.differences())):
            xs = [j + i * width for j in range(len(METRICS))]
            have = [(x, d[m]) for x, m in zip(xs, METRICS) if d[m].mean is not None]
            dx.bar(
                [x for x, _ in have],
                [v.mean for _, v in have],
                width,
                yerr=[v.se or 0.0 for _, v in have],
                capsize=3,
                label=f"{name} - {names[0]}",
                color=f"C{i + 1}",
            )
            for x, v in have:
                dx.annotate(
                    f"n={v.n}",
                    (x, 0),
                    xytext=(0, -10 if v.mean >= 0 else 4),
                    textcoords="offset points",
                    ha="center",
                    fontsize=6.5,
                )
            for x, m in zip(xs, METRICS):
                if d[m].mean is None:
                    dx.text(x, 0, "n/a", ha="center", va="bottom", fontsize=7, color=f"C{i + 1}")
        dx.axhline(0.0, color="black", linewidth=0.8)
        dx.set_xlim(-0.6, len(METRICS) - 0.4 + max(0, len(self.models) - 2) * width)
        dx.set_xticks(list(range(len(METRICS))), [LABELS[m].split(" %")[0] for m in METRICS], fontsize=8)
        dx.set_title("paired difference to the baseline (points, ± SE; n: paired runs)", fontsize=9)
        dx.legend(fontsize=7)
        cfg = self.reports[0].config
        n_sc = len(self.reports[0].scenarios)
        what = (
            f"{cfg.get('random')} random scenes"
            if cfg.get("random")
            else f"{n_sc} scenario{'s' if n_sc != 1 else ''} x "
            f"{cfg.get('runs')} run{'s' if cfg.get('runs') != 1 else ''}"
        )
        fig.suptitle(
            f"edgeq evaluate --compare: {what}, same seeds (seed {cfg.get('seed')}), backend "
            f"{backend or self.reports[0].backend}; runs end at {cfg.get('max_actions')} actions or "
            f"{cfg.get('max_failures')} failures\n{_machine()}",
            fontsize=9,
        )
        return save_figure(fig, path)


def _machine() -> str:
    import platform

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{cpu}, {os.cpu_count()} cores; load average {load:.2f} when drawn (timings are not shown)"


def compare(models: Sequence[Any], backend: str = "auto", **options: Any) -> CompareReport:
    """Evaluate each model (a file, or a policy object as ``evaluate`` takes) on the same
    scenarios and seeds (``options`` as for ``evaluate``)."""
    models = list(models)
    if len(models) < 2:
        raise EdgeqError(f"compare needs at least two models (baseline first), got {len(models)}")
    for m in models:
        if isinstance(m, (str, os.PathLike)) and not Path(m).is_file():
            raise EdgeqError(f"model file '{os.fspath(m)}' does not exist")
    progress = options.pop("progress", True)
    opts = eval_options({**options, "backend": backend})  # one EdgeqError for an unknown option
    reports = [evaluate(m, opts, progress=progress) for m in models]
    return CompareReport([r.model for r in reports], reports)
