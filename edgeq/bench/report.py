"""Benchmark output: a terminal table, a JSON file, a PNG chart, and the ratio table of two runs.

Every table and chart carries the machine's load (``os.getloadavg`` at start and end), CPU model,
cores and threads, and the warning of :func:`edgeq.bench.stats.load_verdict` when the load says
the figures are a busy machine's.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Dict, List, Optional

from ..errors import EdgeqError
from ..fileio import atomic_write_text, save_figure
from .run import BenchReport, BenchRow

COLUMNS = ("backend", "model", "steps", "median ms", "p90", "p99", "min", "IQR", "p99/p50", "Hz", "cpu ms",
           "step/net", "outside ms", "GMAC/s", "x ref", "ratio IQR", "agree")
LOAD_COLUMNS = ("loaded ms", "loaded p99", "slowdown", "loaded p99/p50")


def _f(v: Optional[float], fmt: str = ".1f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def _cells(r: BenchRow, with_load: bool) -> List[str]:
    agree = "ref" if r.agreement_with is None else f"{100 * r.agreement:.0f}%" if r.agreement is not None else "-"
    ratio = r.ratio or {}
    spread = f"{ratio['p25']:.2f}-{ratio['p75']:.2f}" if "p25" in ratio and ratio.get("n", 0) > 1 else "-"
    cells = [
        r.entry, f"{r.arch} {r.precision}", str(r.steps), _f(r.median_ms, ".2f"), _f(r.p90_ms), _f(r.p99_ms),
        _f(r.min_ms), _f(r.iqr_ms, ".2f"), _f(r.tail, ".2f"), f"{r.hz:.2f}" if r.hz < 10 else f"{r.hz:.1f}",
        _f(r.cpu_ms), _f(r.step_per_network, ".2f"), _f(r.outside_ms, ".2f"),
        _f(r.step_gmacs_per_s, ".0f"), _f(ratio.get("median"), ".2f"), spread, agree,
    ]
    if with_load:
        ld = r.loaded or {}
        slow = ld.get("slowdown") or {}
        cells += [_f(ld.get("median_ms"), ".2f"), _f(ld.get("p99_ms")), _f(slow.get("median"), ".2f"), _f(ld.get("tail"), ".2f")]
    return cells


def _grid(rows: List[List[str]], left: int = 2) -> List[str]:
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) if i < left else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths))) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return lines


def load_line(machine: Dict[str, Any], settings: Dict[str, Any]) -> str:
    m = machine
    return (f"machine: {m.get('cpu')}, {m.get('cores')} cores ({m.get('usable_cores')} usable), "
            f"{m.get('threads')} threads per backend; load average (1/5/15 min) {m.get('load_start')} at start, "
            f"{m.get('load_end')} at end; competitors: {settings.get('load') or 0}")


def format_table(report: BenchReport) -> str:
    """Fixed-width table: one row per backend, ratios to the reference, load and headline lines."""
    with_load = any(r.loaded for r in report.rows)
    header = list(COLUMNS) + (list(LOAD_COLUMNS) if with_load else [])
    lines = _grid([header] + [_cells(r, with_load) for r in report.rows])
    ref = next((r.ratio_to for r in report.rows if r.ratio_to), None)
    s = report.settings
    lines.append(f"x ref: median step / {ref}'s, per round ({s.get('rounds')} interleaved rounds of "
                 f"{s.get('per_round')} steps), IQR of those ratios; cpu ms: process CPU per step")
    h = report.extra.get("headline")
    if h and h.get("best"):
        parts = [f"best edgeq step {h['best']} {h['best_median_ms']:.2f} ms, step/network {h['best_step_per_network']:.2f}"]
        if "vs_torch_fp32" in h:
            parts.append(f"{h['vs_torch_fp32']:.1f}x torch fp32")
        if "vs_vpg_loop" in h:
            parts.append(f"{h['vs_vpg_loop']:.0f}x the VPG loop")
        if "share_of_int8_peak_step" in h:
            parts.append(f"{100 * h['share_of_int8_peak_step']:.0f}% of the int8 peak "
                         f"({h['int8_peak_gmacs_per_s']:.0f} GMAC/s; network alone "
                         f"{100 * h['share_of_int8_peak_network']:.0f}%)")
        lines.append("; ".join(parts))
    lines.append(load_line(report.machine, s) + f"; full steps on {s['heightmaps']}")
    if report.warning:
        lines.append(report.warning)
    return "\n".join(lines)


def write_json(report: BenchReport, path: Path) -> Path:
    atomic_write_text(path, json.dumps(report.to_dict(), indent=2) + "\n")
    return Path(path)


def write_plot(report: BenchReport, path: Path, title: Optional[str] = None) -> Path:
    """Horizontal bars of median step ms per backend (log scale), p99 whiskers, loaded medians, load."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report.rows
    fig, ax = plt.subplots(figsize=(9, 0.6 * len(rows) + 2.0))
    labels = [f"{r.entry}\n{r.arch} {r.precision}" for r in rows]
    values = [r.median_ms for r in rows]
    colors = ["#b07aa1" if r.backend == "vpg-loop" else "#59a14f" if "int8" in r.precision else "#4e79a7" for r in rows]
    y = list(range(len(rows)))[::-1]
    err = [[0.0] * len(rows), [max(0.0, r.p99_ms - r.median_ms) for r in rows]]
    ax.barh(y, values, color=colors, xerr=err, error_kw={"elinewidth": 0.8, "capsize": 2})
    for yi, r in zip(y, rows):
        if r.loaded:
            ax.plot([r.loaded["median_ms"]], [yi], marker="v", color="#e15759")
    ax.set_xscale("log")
    ax.set_yticks(y)
    ax.set_yticklabels(labels, fontsize=8)
    ax.set_xlabel("full decision step, median ms (log scale; whisker: p99; red: median with competitors)")
    for yi, r in zip(y, rows):
        ax.text(max(r.median_ms, r.p99_ms) * 1.1, yi, f"{r.median_ms:.2f} ms  {r.hz:.3g} Hz", va="center", fontsize=8)
    ax.set_xlim(min(values) / 2, max(max(values), max(r.p99_ms for r in rows)) * 10)
    m = report.machine
    ax.set_title(title or f"edgeq bench: 16-rotation step, {m.get('cpu')} ({m.get('usable_cores')} cores)\n"
                 f"load {m.get('load_start')} -> {m.get('load_end')}, competitors {report.settings.get('load') or 0}"
                 + ("  NOT QUIET" if report.warning else ""), fontsize=9)
    return save_figure(fig, path, dpi=120)


def _read(path: Path) -> Dict[str, Any]:
    try:
        data = json.loads(Path(path).read_text())
    except OSError as e:
        raise EdgeqError(f"cannot read '{path}': {e.strerror}") from None
    except ValueError:
        raise EdgeqError(f"'{path}' is not JSON; expected a file written by edgeq bench --json") from None
    if not isinstance(data, dict) or not isinstance(data.get("rows"), list):
        raise EdgeqError(f"'{path}' has no 'rows'; expected a file written by edgeq bench --json")
    return data


def format_compare(old_path: Path, new_path: Path) -> str:
    """Ratio table new / old per backend present in both runs (> 1: slower now), loads of both."""
    old, new = _read(old_path), _read(new_path)
    by_old = {r["entry"]: r for r in old["rows"]}
    rows = [["backend", "old ms", "new ms", "new/old", "old p99", "new p99", "p99 new/old", "old Hz", "new Hz"]]
    for r in new["rows"]:
        o = by_old.get(r["entry"])
        if o is None:
            continue
        rows.append([r["entry"], f"{o['median_ms']:.2f}", f"{r['median_ms']:.2f}", f"{r['median_ms'] / o['median_ms']:.2f}",
                     f"{o['p99_ms']:.1f}", f"{r['p99_ms']:.1f}", f"{r['p99_ms'] / o['p99_ms']:.2f}",
                     f"{o['hz']:.1f}", f"{r['hz']:.1f}"])
    if len(rows) == 1:
        raise EdgeqError(f"'{old_path}' and '{new_path}' share no backend entry; nothing to compare")
    lines = _grid(rows, left=1)
    for tag, d in (("old", old), ("new", new)):
        m = d.get("machine", {})
        lines.append(f"{tag}: {m.get('cpu')}, load {m.get('load_start')} -> {m.get('load_end')}"
                     + (f"  ({d['warning']})" if d.get("warning") else ""))
    return "\n".join(lines)
