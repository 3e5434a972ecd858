"""edgeq bench: the estimate before, ONE reference row, the deploy verdict after.

The estimate and verdict are checked on hand-worked numbers; the table on a real (tiny) run,
for what it labels, never for its timings.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any, List

import pytest

from edgeq.bench import format_table, run_bench
from edgeq.bench.estimate import Estimate, FirstSteps, estimate, loaded_factor
from edgeq.bench.options import BenchOptions
from edgeq.bench.verdict import verdict

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
FP32, INT8 = FIXTURES / "tiny-160.onnx", FIXTURES / "tiny-160.int8.onnx"


def test_estimate_by_hand() -> None:
    # 2 fast backends (0.1 s, 0.2 s a step), warm-up 10 (the first step and the probe are 2 of them:
    # 8 left), 60 steps; one slow (3 s), 3 slow steps
    first = FirstSteps([0.1, 0.2], [3.0], probed=True)
    quiet = estimate(
        first, BenchOptions(model="m", warmup=10, steps=60, steps_slow=3), threads=2, usable_cores=2
    )
    assert quiet.seconds == pytest.approx(0.3 * (8 + 60) + 3.0 * 2)  # 26.4
    # 1 competitor, 2 threads on 2 cores: loaded steps at (2 + 1) / 2 = 1.5x
    assert loaded_factor(2, 1, 2) == 1.5 and loaded_factor(1, 1, 4) == 1.0 and loaded_factor(2, 0, 1) == 1.0
    loaded = estimate(
        first, BenchOptions(model="m", warmup=10, steps=60, steps_slow=3, load=1), threads=2, usable_cores=2
    )
    assert loaded.seconds == pytest.approx(0.3 * (8 + 60 + 60 * 1.5) + 6.0)  # 53.4
    assert "a probe step of each of 2 fast backend(s)" in loaded.how and "1.50x" in loaded.how
    assert "1 slow backend(s) x 2 more steps" in loaded.how
    assert Estimate(125.4, "x").line() == "estimate: about 2 min 05 s of timed steps (x)"
    unprobed = estimate(FirstSteps([1.0], [], probed=False), BenchOptions(model="m", warmup=1, steps=5), 1, 1)
    assert "the first step" in unprobed.how and "(0 warm-up + 5 steps" in unprobed.how


def row(entry: str, ms: float, backend: str = "ort-int8", slow: bool = False, agreement: Any = None) -> Any:
    return SimpleNamespace(
        entry=entry,
        backend=backend,
        file=f"/m/{entry}.onnx",
        options={},
        precision="int8",
        median_ms=ms,
        hz=1000 / ms,
        slow=slow,
        agreement=agreement,
        actions=[[0]] * 4,
    )


def test_verdict_by_hand() -> None:
    ref = row("torch", 50.0, backend="torch")
    best = row("openvino", 10.0, backend="openvino", agreement=0.75)
    nxt = row("ort-int8", 20.0)
    vpg = row("vpg-loop@vpg", 1.0, backend="vpg-loop")  # never deployed, even when faster
    slow = row("slow", 5.0, slow=True)  # the slow rule: not timed in full
    rounds: List[Any] = [
        {0: 50.0},
        {0: 10.0, 1: 12.0, 2: 11.0},
        {0: 20.0, 1: 18.0, 2: 33.0},
        {0: 1.0},
        {0: 5.0},
    ]
    v = verdict([ref, best, nxt, vpg, slow], rounds, ref)
    assert v["entry"] == "openvino" and v["runner_up"] == "ort-int8"
    # per-round ratios next / best: 2.0, 1.5, 3.0 -> median 2.0, IQR 1.75-2.5
    assert v["ratio"]["median"] == pytest.approx(2.0) and v["ratio"]["n"] == 3 and not v["tie"]
    assert (
        "2.00x faster than the next, ort-int8 20.00 ms (median of 3 per-round ratios, IQR 1.75-2.50)"
        in v["text"]
    )
    assert "same action as the reference (torch) on 75% of 4 heightmaps" in v["text"]
    assert "edgeq.Runtime('/m/openvino.onnx', backend='openvino')" in v["text"]
    # ratios 0.9, 1.1, 1.2: the lower quartile is 1.0, so either will do
    tie = verdict([best, nxt], [{0: 10.0, 1: 10.0, 2: 10.0}, {0: 9.0, 1: 11.0, 2: 12.0}])
    assert tie["tie"] and "either will do here" in tie["text"]
    alone = verdict([best], [{0: 10.0}])
    assert "the only backend timed" in alone["text"]
    assert verdict([vpg, slow], [{0: 1.0}, {0: 5.0}]) is None


def test_a_draft_alone_is_never_the_exact_verdict() -> None:
    """A policy's draft decides for it only refined: alone (fp32, but another network) it is not
    exact, so a faster draft-alone row is named beside the exact verdict, never as it."""
    twin = SimpleNamespace(**{**vars(row("ort-int8:refine=twin", 150.0)), "precision": "fp32"})
    refined = SimpleNamespace(**{**vars(row("ort-int8", 90.0)), "refine": {"mode": "cells"}})
    alone = SimpleNamespace(
        **{**vars(row("ort-fp32:refine=0@d", 17.0, backend="ort-fp32")), "precision": "fp32"}
    )
    alone.draft = True
    drafted = SimpleNamespace(**{**vars(alone), "entry": "ort-fp32:refine=draft", "median_ms": 170.0})
    drafted.refine = {"mode": "draft"}
    rounds: List[Any] = [{0: 150.0}, {0: 90.0}, {0: 17.0}, {0: 170.0}]
    v = verdict([twin, refined, alone, drafted], rounds, twin)
    assert v["entry"] == "ort-int8"
    faster = verdict([twin, alone], rounds[::2], twin)
    assert faster["entry"] == "ort-int8:refine=twin"  # the draft alone, though 9x faster, is not exact
    assert "is 8.82x faster but the draft alone decides otherwise" in faster["text"]


def _columns(text: str) -> List[dict]:
    """The fixed-width table as one dict per row, the column spans read off the dashes under the header."""
    import re

    lines = text.splitlines()
    spans = [m.span() for m in re.finditer(r"-+", lines[1])]
    head = [lines[0][a:b].strip() for a, b in spans]
    out = []
    for ln in lines[2:]:
        if not ln.strip() or ln.startswith(("ref:", "machine:", "WARNING", "deploy", "refine:", "*")):
            break
        out.append(dict(zip(head, (ln[a:b].strip() for a, b in spans))))
    return out


def test_one_reference_row_and_the_verdict_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import edgeq.bench.run as run

    monkeypatch.setattr(run, "LONG_S", 0.0)  # print the estimate however short the run
    logged: List[str] = []
    rep = run_bench(
        f"ort-fp32,ort-int8@{INT8},ort-fp32:spin=1",
        BenchOptions(model=FP32, steps=2, per_round=1, warmup=2, scenes=2, cache=tmp_path, refine_rows=()),
        log=logged.append,
    )
    assert any(m.startswith("estimate: about 0 min") and "a probe step of each of 3" in m for m in logged)
    a, b, c = rep.rows
    assert [r.reference for r in rep.rows] == [True, False, False] and rep.settings["reference"] == "ort-fp32"
    assert b.ratio_to == c.ratio_to == "ort-fp32" and b.agreement_with == c.agreement_with == "ort-fp32"
    assert b.agreement is not None and c.agreement == 1.0  # the INT8 file of the same net is compared too
    text = format_table(rep)
    cols = _columns(text)
    assert [(r["backend"], r["x ref"], r["agree"]) for r in cols][0] == ("ort-fp32", "ref", "ref")
    assert all(r["x ref"] != "ref" and r["agree"] != "ref" for r in cols[1:])
    assert cols[2]["agree"] == "100%" and cols[1]["agree"].endswith(
        "%"
    )  # one row labelled ref, in both columns
    assert "ref: ort-fp32 (the first backend given), the one reference of x ref and agree" in text
    last = text.splitlines()[-1]
    assert last.startswith("deploy on this machine: ") and "faster than the next" in last
    assert rep.extra["verdict"]["entry"] in {r.entry for r in rep.rows}
