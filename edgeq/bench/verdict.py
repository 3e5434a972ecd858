"""Which file and backend to deploy on this machine, and why, from a bench run's own figures.

The candidates are the rows a robot can run (every backend but ``vpg-loop``, VPG's per-rotation
loop that edgeq replaces) that were timed in full (not the slow rule). The verdict is the one with
the fastest median full step; the reason is measured in the same run: the median of its per-round
ratios to the next fastest candidate (both timed in the same interleaved rounds, so the ratio
survives a load that milliseconds do not), and how often it took the reference row's action.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from .stats import ratio_spread

NOT_DEPLOYED = ("vpg-loop",)


def _call(row: Any) -> str:
    opts = "".join(f", {k}={v!r}" for k, v in (row.options or {}).items())
    return f"edgeq.Runtime('{row.file}', backend='{row.backend}'{opts})"


def verdict(
    rows: Sequence[Any], round_medians: Sequence[Dict[int, float]], reference: Optional[Any] = None
) -> Optional[Dict[str, Any]]:
    """The deploy verdict of a run's ``rows`` (``round_medians[i]``: row i's quiet median step per
    round), or None when no row is a candidate. ``reference``: the row the agreement is with."""
    cand = [i for i, r in enumerate(rows) if r.backend not in NOT_DEPLOYED and not r.slow]
    if not cand:
        return None
    # decisions first: where the run holds rows that decide like the fp32 policy (an fp32 file, or
    # INT8 refined by its float twin, or the twin alone), the verdict is the fastest of those; a
    # faster plain INT8 row is named beside it with how often it agreed
    exact = [i for i in cand if _exact(rows[i])]
    inexact_first = sorted((i for i in cand if i not in exact), key=lambda i: rows[i].median_ms)
    pool = exact or cand
    order = sorted(pool, key=lambda i: rows[i].median_ms)
    best = rows[order[0]]
    out: Dict[str, Any] = {
        "entry": best.entry,
        "backend": best.backend,
        "file": best.file,
        "options": dict(best.options or {}),
        "precision": best.precision,
        "median_ms": best.median_ms,
        "hz": best.hz,
        "call": _call(best),
    }
    why: List[str] = [f"the fastest full step here, {best.median_ms:.2f} ms ({best.hz:.1f} Hz)"]
    if len(order) > 1:
        nxt = rows[order[1]]
        a, b = round_medians[order[1]], round_medians[order[0]]
        spread = ratio_spread([a[r] / b[r] for r in sorted(a) if r in b and b[r] > 0])
        out.update(runner_up=nxt.entry, runner_up_ms=nxt.median_ms, ratio=spread)
        iqr = f", IQR {spread['p25']:.2f}-{spread['p75']:.2f}" if spread["n"] > 1 else ""
        tie = spread["n"] > 1 and spread["p25"] <= 1.0
        out["tie"] = tie
        why.append(
            f"{spread['median']:.2f}x faster than the next, {nxt.entry} {nxt.median_ms:.2f} ms "
            f"(median of {spread['n']} per-round ratios{iqr}"
            + ("; the ratios' IQR reaches 1: either will do here" if tie else "")
            + ")"
        )
    else:
        why.append("the only backend timed (add others with -b to compare)")
    if reference is not None and best is not reference and best.agreement is not None:
        out.update(agreement=best.agreement, agreement_with=reference.entry)
        n = len(best.actions)
        why.append(
            f"same action as the reference ({reference.entry}) on {100 * best.agreement:.0f}% "
            f"of {n} heightmaps"
        )
    if exact and inexact_first and rows[inexact_first[0]].median_ms < best.median_ms:
        fast = rows[inexact_first[0]]
        agree = (
            f", same action as the reference on {100 * fast.agreement:.0f}%"
            if fast.agreement is not None
            else ""
        )
        why.append(
            f"the fastest exact path ({_mode(best)}); {fast.entry} is {best.median_ms / fast.median_ms:.2f}x "
            f"faster but {'the draft alone' if getattr(fast, 'draft', False) else 'plain INT8'} decides "
            f"otherwise{agree}"
        )
        out["faster_inexact"] = fast.entry
    out["text"] = (
        f"deploy on this machine: {Path(best.file).name} on {best.entry.partition('@')[0]}: "
        + "; ".join(why)
        + f"; in code: {out['call']}"
    )
    return out


def _exact(row: Any) -> bool:
    """Whether a row decides like its fp32 policy: the policy's fp32 file (not a draft's), or a
    refined / twin-alone step."""
    plain_fp32 = not str(row.precision).startswith("int8") and not getattr(row, "draft", False)
    return plain_fp32 or bool(getattr(row, "refine", None))


def _mode(row: Any) -> str:
    f = getattr(row, "refine", None)
    return str(f.get("mode")) if f else str(row.precision)
