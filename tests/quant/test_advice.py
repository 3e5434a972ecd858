"""calibrate's advice on a cells bound that one held-out state sets (split-conformal arithmetic by hand)."""

from __future__ import annotations

from types import SimpleNamespace

from edgeq.quant.advice import bound_line


def test_a_bound_that_is_the_largest_gap_is_said_with_the_states_that_make_it_a_quantile() -> None:
    # coverage 0.99: the ceil((n + 1) 0.99)-th smallest of n. n = 100 -> the 100th (the largest);
    # n = 198 -> ceil(197.01) = 198th (still the largest); n = 199 -> ceil(198) = 198th of 199.
    line = bound_line(SimpleNamespace(states=100, coverage=0.99))
    assert line is not None and "largest of 100 held-out pixel gaps" in line
    assert "at least 199 held-out states" in line
    assert "at least 199" in (bound_line(SimpleNamespace(states=198, coverage=0.99)) or "")
    assert bound_line(SimpleNamespace(states=199, coverage=0.99)) is None
    # coverage 0.995: n = 200 -> ceil(200.995) = 201 > n: the largest; n = 399 -> ceil(400 * 0.995) = 398th
    assert "at least 399 held-out states" in (bound_line(SimpleNamespace(states=200, coverage=0.995)) or "")
    assert bound_line(SimpleNamespace(states=399, coverage=0.995)) is None
    # a file that does not say how many states fitted its bound: nothing to say
    assert bound_line(SimpleNamespace(states=None, coverage=0.99)) is None
    assert bound_line(SimpleNamespace(states=100, coverage=None)) is None
