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

COLUMNS = (
    "backend",
    "model",
    "steps",
    "median ms",
    "p90",
    "p99",
    "min",
    "IQR",
    "p99/p50",
    "Hz",
    "cpu ms",
    "step/net",
    "outside ms",
    "GMAC/s",
    "x ref",
    "ratio IQR",
    "agree",
    "refine",
)
LOAD_COLUMNS = ("loaded ms", "loaded p99", "slowdown", "loaded p99/p50")


def _f(v: Optional[float], fmt: str = ".1f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def _is_ref(r: BenchRow, rows: List[BenchRow]) -> bool:
    """The reference row: marked in the run; a JSON of an older edgeq: the first row."""
    return r.reference or (not any(x.reference for x in rows) and r is rows[0])


def _cells(r: BenchRow, with_load: bool, ref: bool = False) -> List[str]:
    """One row's cells; the reference row (``ref``) reads ``ref`` in both ``x ref`` and ``agree``."""
    agree = "ref" if ref else f"{100 * r.agreement:.0f}%" if r.agreement is not None else "-"
    ratio = r.ratio or {}
    spread = (
        f"{ratio['p25']:.2f}-{ratio['p75']:.2f}"
        if "p25" in ratio and ratio.get("n", 0) > 1 and not ref
        else "-"
    )
    x_ref = "ref" if ref else _f(ratio.get("median"), ".2f")
    cells = [
        r.entry,
        f"{r.arch} {r.precision}",
        _steps(r),
        _f(r.median_ms, ".2f"),
        _f(r.p90_ms),
        _f(r.p99_ms),
        _f(r.min_ms),
        _f(r.iqr_ms, ".2f"),
        _f(r.tail, ".2f"),
        f"{r.hz:.2f}" if r.hz < 10 else f"{r.hz:.1f}",
        _f(r.cpu_ms),
        _f(r.step_per_network, ".2f"),
        _f(r.outside_ms, ".2f"),
        _f(r.step_gmacs_per_s, ".0f"),
        x_ref,
        spread,
        agree,
        _refine_cell(r),
    ]
    if with_load:
        ld = r.loaded or {}
        slow = ld.get("slowdown") or {}
        cells += [
            _f(ld.get("median_ms"), ".2f"),
            _f(ld.get("p99_ms")),
            _f(slow.get("median"), ".2f"),
            _f(ld.get("tail"), ".2f"),
        ]
    return cells


def _refine_cell(r: BenchRow) -> str:
    """``cells 0.9 rot-eq 21.0 ms 22%``: mode, float work per step (rotation-equivalents), float ms
    and share."""
    f = r.refine
    if not f:
        return "-"
    return (
        f"{f['mode']} {f['float_work_mean']:.1f} rot-eq {f['float_ms']:.1f} ms {100 * f['float_share']:.0f}%"
    )


def _steps(r: BenchRow) -> str:
    """Timed steps; ``3*`` when the slow rule gave fewer than --steps (explained under the table)."""
    return (
        f"{r.steps}*"
        if r.slow or (r.steps_requested is not None and r.steps < r.steps_requested)
        else str(r.steps)
    )


def slow_note(report: BenchReport) -> Optional[str]:
    """The line that explains the ``*`` of the steps column, or None when every backend got --steps."""
    slow = [r for r in report.rows if _steps(r).endswith("*")]
    if not slow:
        return None
    s = report.settings
    return (
        f"* slow rule: first step > {s.get('slow_s')} s, so {', '.join(r.entry for r in slow)} timed "
        f"{'/'.join(sorted({str(r.steps) for r in slow}))} quiet steps instead of --steps {s.get('steps')} "
        f"(--steps-slow {s.get('steps_slow')}, --slow-s)"
    )


def _grid(rows: List[List[str]], left: int = 2) -> List[str]:
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = [
        "  ".join(c.ljust(w) if i < left else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
        for row in rows
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return lines


def load_line(machine: Dict[str, Any], settings: Dict[str, Any]) -> str:
    m = machine
    return (
        f"machine: {m.get('cpu')} (int8 class {m.get('int8_class', '?')}), {m.get('cores')} cores "
        f"({m.get('usable_cores')} usable), {m.get('threads')} threads per backend; load average (1/5/15 "
        f"min) {m.get('load_start')} at start, {m.get('load_end')} at end; competitors: "
        f"{settings.get('load') or 0}"
    )


def format_table(report: BenchReport) -> str:
    """Fixed-width table: one row per backend, ratios to the reference, load and headline lines."""
    with_load = any(r.loaded for r in report.rows)
    header = list(COLUMNS) + (list(LOAD_COLUMNS) if with_load else [])
    rows = report.rows
    lines = _grid([header] + [_cells(r, with_load, _is_ref(r, rows)) for r in rows])
    ref = next(r for r in rows if _is_ref(r, rows))
    s = report.settings
    other = [r.entry for r in rows if r.agreement is None and not _is_ref(r, rows)]
    slow = " (a slow row: ratio of medians)" if any(r.slow for r in rows) else ""
    lines.append(
        f"ref: {ref.entry} (the first backend given), the one reference of x ref and agree. "
        f"x ref: median step / ref's, per round ({s.get('rounds')} interleaved rounds of "
        f"{s.get('per_round')} steps), IQR of those ratios{slow}; agree: same action as ref on the "
        f"same heightmaps"
        + (f" ('-': {', '.join(other)}, another architecture)" if other else "")
        + "; cpu ms: process CPU per step"
    )
    h = report.extra.get("headline")
    if h and h.get("best"):
        parts = [
            f"best edgeq step {h['best']} {h['best_median_ms']:.2f} ms, step/network "
            f"{h['best_step_per_network']:.2f}"
        ]
        if "vs_torch_fp32" in h:
            parts.append(f"{h['vs_torch_fp32']:.1f}x torch fp32")
        if "vs_vpg_loop" in h:
            parts.append(f"{h['vs_vpg_loop']:.0f}x the VPG loop")
        if "share_of_int8_peak_step" in h:
            parts.append(
                f"{100 * h['share_of_int8_peak_step']:.0f}% of the int8 peak "
                f"({h['int8_peak_gmacs_per_s']:.0f} GMAC/s; network alone "
                f"{100 * h['share_of_int8_peak_network']:.0f}%)"
            )
        lines.append("; ".join(parts))
    note = slow_note(report)
    if note:
        lines.append(note)
    if any(r.refine for r in report.rows):
        lines.append(
            "refine: the float twin's part of the step (mode; float work per step in rotation-equivalents, "
            "1 = one rotation's fp32 pass, the twin alone 16; median float ms and share of the step); "
            "'-': plain"
        )
    lines.append(load_line(report.machine, s) + f"; full steps on {s['heightmaps']}")
    if report.warning:
        lines.append(report.warning)
    v = report.extra.get("verdict")
    if v:
        busy = " (a busy machine's figures: the ratio holds better than the ms)" if report.warning else ""
        lines.append(v["text"] + busy)
    return "\n".join(lines)


def write_json(report: BenchReport, path: Path) -> Path:
    atomic_write_text(path, json.dumps(report.to_dict(), indent=2) + "\n")
    return Path(path)


def write_plot(report: BenchReport, path: Path, title: Optional[str] = None) -> Path:
    """Horizontal bars of median step ms per backend, p99 whiskers, loaded medians (when measured).

    The picture states what a reader needs without the terminal: the model(s), each backend with
    its precision and timed steps (the slow rule marked), the machine, threads and load. The axis
    is linear unless the medians span more than 30x (then log), and ends just past the labels.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report.rows
    s, m = report.settings, report.machine
    fig, ax = plt.subplots(figsize=(9, 0.55 * len(rows) + 2.4))
    labels = [
        f"{_short_entry(r.entry)}  ({r.precision})\n{r.steps} steps"
        + (" (slow rule)" if _steps(r).endswith("*") else "")
        for r in rows
    ]
    values = [r.median_ms for r in rows]
    colors = [
        "#b07aa1" if r.backend == "vpg-loop" else "#59a14f" if "int8" in r.precision else "#4e79a7"
        for r in rows
    ]
    y = list(range(len(rows)))[::-1]
    err = [[0.0] * len(rows), [max(0.0, r.p99_ms - r.median_ms) for r in rows]]
    ax.barh(y, values, color=colors, xerr=err, error_kw={"elinewidth": 0.8, "capsize": 2}, height=0.6)
    refined = [(yi, r) for yi, r in zip(y, rows) if r.refine]
    for yi, r in refined:  # the float twin's share of the step, at the bar's end
        f = r.refine
        ax.barh([yi], [f["float_ms"]], left=[r.median_ms - f["float_ms"]], color="#f28e2b", height=0.6)
        ax.text(
            r.median_ms - f["float_ms"] / 2,
            yi,
            f"{f['float_work_mean']:.1f} rot-eq",
            ha="center",
            va="center",
            fontsize=7,
        )
    loaded = [(yi, r.loaded["median_ms"]) for yi, r in zip(y, rows) if r.loaded and r.loaded.get("median_ms")]
    for yi, v in loaded:
        ax.plot([v], [yi], marker="v", color="#e15759", markersize=7, linestyle="none")
    right = max(max(r.p99_ms for r in rows), max((v for _, v in loaded), default=0.0))
    log = max(values) / max(min(values), 1e-9) > 30
    if log:
        ax.set_xscale("log")
        ax.set_xlim(min(values) / 1.5, right * 4)
    else:
        ax.set_xlim(0, right * 1.45)
    for yi, r in zip(y, rows):
        end = max(r.median_ms, r.p99_ms, (r.loaded or {}).get("median_ms") or 0.0)
        ax.text(
            end * 1.2 if log else end + 0.04 * right,
            yi,
            f"{r.median_ms:.2f} ms  {r.hz:.3g} Hz",
            va="center",
            fontsize=8,
        )
    ax.set_yticks(y)
    ax.set_yticklabels(labels, fontsize=8)
    ax.set_ylim(-0.6, len(rows) - 0.4)
    parts = ["full decision step, median ms" + (" (log scale)" if log else ""), "whisker: p99"]
    if loaded:
        parts.append(f"red triangle: median with {s.get('load')} competitor(s)")
    label = "; ".join(parts)
    if refined:
        label += "\norange: the float twin's part (median ms; float work in rotation-equivalents per step)"
    ax.set_xlabel(label, fontsize=9)
    ax.grid(axis="x", alpha=0.3)
    models = sorted({r.model for r in rows})
    warn = (
        "\nNOT QUIET: the load average exceeds the cores left free; compare ratios, not ms"
        if report.warning
        else ""
    )
    ax.set_title(
        title
        or (
            f"edgeq bench, one 16-rotation step: {', '.join(models)}\n{m.get('cpu')} (int8 class "
            f"{m.get('int8_class', '?')}), {m.get('usable_cores')} cores, {m.get('threads')} threads per "
            f"backend, {s.get('rounds')} interleaved rounds of {s.get('per_round')} steps\nload average "
            f"{_load(m.get('load_start'))} at start, {_load(m.get('load_end'))} at end, competitors "
            f"{s.get('load') or 0}{warn}"
        ),
        fontsize=8.5,
        loc="left",
    )
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)


def _short_entry(entry: str) -> str:
    """``ort-int8@/long/path/m.int8.onnx`` -> ``ort-int8@m.int8.onnx`` (the axis has room for names)."""
    head, at, src = entry.partition("@")
    return head + at + Path(src).name if at else entry


def _load(v: Any) -> str:
    return "/".join(f"{x:.2f}" for x in v) if isinstance(v, (list, tuple)) else str(v)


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
    rows = [
        ["backend", "old ms", "new ms", "new/old", "old p99", "new p99", "p99 new/old", "old Hz", "new Hz"]
    ]
    for r in new["rows"]:
        o = by_old.get(r["entry"])
        if o is None:
            continue
        rows.append(
            [
                r["entry"],
                f"{o['median_ms']:.2f}",
                f"{r['median_ms']:.2f}",
                f"{r['median_ms'] / o['median_ms']:.2f}",
                f"{o['p99_ms']:.1f}",
                f"{r['p99_ms']:.1f}",
                f"{r['p99_ms'] / o['p99_ms']:.2f}",
                f"{o['hz']:.1f}",
                f"{r['hz']:.1f}",
            ]
        )
    if len(rows) == 1:
        raise EdgeqError(f"'{old_path}' and '{new_path}' share no backend entry; nothing to compare")
    lines = _grid(rows, left=1)
    for tag, d in (("old", old), ("new", new)):
        m = d.get("machine", {})
        lines.append(
            f"{tag}: {m.get('cpu')} (int8 class {m.get('int8_class', '?')}), load {m.get('load_start')} -> "
            f"{m.get('load_end')}" + (f"  ({d['warning']})" if d.get("warning") else "")
        )
    return "\n".join(lines)
