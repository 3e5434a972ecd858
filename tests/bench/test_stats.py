"""Robust statistics, ratio spreads and the load verdict, against hand-worked figures."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edgeq.bench.stats import Summary, load_verdict, machine_info, ratio_spread, rss_mb


def test_summary_hand_worked() -> None:
    # 1..100: linear-interpolated percentiles (numpy's default, position q*(n-1))
    s = Summary.of(list(range(1, 101)))
    assert (s.n, s.median, s.min) == (100, 50.5, 1.0)
    assert s.p90 == pytest.approx(90.1) and s.p99 == pytest.approx(99.01)
    assert s.iqr == pytest.approx(75.25 - 25.75)
    assert s.tail == pytest.approx(99.01 / 50.5)
    empty = Summary.of([])
    assert empty.n == 0 and math.isnan(empty.median)


def test_ratio_spread() -> None:
    r = ratio_spread([2.0, 1.0, 3.0, float("nan"), 4.0])
    assert r == {"n": 4, "median": 2.5, "p25": 1.75, "p75": 3.25, "min": 1.0, "max": 4.0}
    assert ratio_spread([])["n"] == 0


def test_load_verdict() -> None:
    quiet = {"load_start": [1.1, 0.9, 0.5], "load_end": [1.2, 1.0, 0.6], "usable_cores": 2}
    assert load_verdict(quiet) is None  # the benchmark's own core only
    busy = {"load_start": [5.0, 4.0, 3.0], "load_end": [1.0, 1.0, 1.0], "usable_cores": 2}
    msg = load_verdict(busy)
    assert msg is not None and msg.startswith("WARNING: load average 5.00 on 2 cores")
    # the benchmark's own competitors do not count as outside load
    loaded = {"load_start": [1.0, 1, 1], "load_end": [2.2, 1, 1], "usable_cores": 2}
    assert load_verdict(loaded, competitors=1) is None and load_verdict(loaded) is not None


def test_machine_info_and_rss() -> None:
    m = machine_info()
    assert m["usable_cores"] >= 1 and m["threads"] == m["usable_cores"] and len(m["load_start"]) == 3
    a = rss_mb()
    block = np.ones(50_000_000 // 8)  # 50 MB touched
    assert rss_mb() - a > 40
    del block
