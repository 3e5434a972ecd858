"""Benchmark output: a terminal table, a JSON file and a bar chart like the paper's Figure 9."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

from ..fileio import atomic_path, atomic_write_text
from .run import BenchReport, BenchRow

COLUMNS = ("backend", "model", "steps", "median ms", "p90 ms", "p99 ms", "Hz", "net %", "outside ms",
           "GMAC/step", "GMAC/s", "MB", "agree")


def _cells(r: BenchRow) -> List[str]:
    agree = "ref" if r.agreement_with is None else f"{100 * r.agreement:.0f}%" if r.agreement is not None else "-"
    return [
        r.entry, f"{r.arch} {r.precision}", str(r.steps), f"{r.median_ms:.1f}", f"{r.p90_ms:.1f}", f"{r.p99_ms:.1f}",
        f"{r.hz:.2f}" if r.hz < 10 else f"{r.hz:.1f}", f"{100 * r.inference_share:.0f}", f"{r.outside_ms:.2f}",
        f"{r.macs_per_step / 1e9:.1f}" if r.macs_per_step else "-", f"{r.gmacs_per_s:.0f}" if r.gmacs_per_s else "-",
        f"{r.file_mb:.1f}", agree,
    ]


def format_table(report: BenchReport) -> str:
    """Fixed-width table: one row per backend, then the fastest-vs-slowest ratio."""
    rows = [list(COLUMNS)] + [_cells(r) for r in report.rows]
    widths = [max(len(row[i]) for row in rows) for i in range(len(COLUMNS))]
    lines = ["  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths))) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    if len(report.rows) > 1:
        fast = min(report.rows, key=lambda r: r.median_ms)
        slow = max(report.rows, key=lambda r: r.median_ms)
        lines.append(f"fastest: {fast.entry} {fast.median_ms:.1f} ms ({fast.hz:.1f} Hz), "
                     f"{slow.median_ms / fast.median_ms:.0f}x faster than {slow.entry}")
    m = report.machine
    lines.append(f"machine: {m.get('cpu')}, {m.get('cores')} cores; full steps on {report.settings['heightmaps']}")
    return "\n".join(lines)


def write_json(report: BenchReport, path: Path) -> Path:
    atomic_write_text(path, json.dumps(report.to_dict(), indent=2) + "\n")
    return Path(path)


def write_plot(report: BenchReport, path: Path, title: Optional[str] = None) -> Path:
    """Horizontal bars of median step ms per backend (log scale), Hz annotated."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report.rows
    fig, ax = plt.subplots(figsize=(8, 0.6 * len(rows) + 1.6))
    labels = [f"{r.entry}\n{r.arch} {r.precision}" for r in rows]
    values = [r.median_ms for r in rows]
    colors = ["#b07aa1" if r.backend == "vpg-loop" else "#59a14f" if "int8" in r.precision else "#4e79a7" for r in rows]
    y = list(range(len(rows)))[::-1]
    ax.barh(y, values, color=colors)
    ax.set_xscale("log")
    ax.set_yticks(y)
    ax.set_yticklabels(labels, fontsize=8)
    ax.set_xlabel("full decision step, median ms (log scale)")
    for yi, r in zip(y, rows):
        ax.text(r.median_ms * 1.08, yi, f"{r.median_ms:.1f} ms  {r.hz:.3g} Hz", va="center", fontsize=8)
    ax.set_xlim(min(values) / 2, max(values) * 8)
    m = report.machine
    ax.set_title(title or f"edgeq bench: 16-rotation step, {m.get('cpu')} ({m.get('cores')} cores)", fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    return Path(path)
