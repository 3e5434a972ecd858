"""Dev-only check: the zoo's recorded exact MAC and parameter counts (docs/design.md §3, the
paper's Table 1 counted the torchinfo way) against edgeq's counter AND against torchinfo itself,
an independent counter that runs the real forward pass."""

from __future__ import annotations

import pytest
import torch

from edgeq.models import create_model
from edgeq.models.counting import count

from .test_zoo import DRAFTS, TABLE1

torchinfo = pytest.importorskip("torchinfo", reason="torchinfo is a dev dependency: pip install 'edgeq[dev]'")


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.slow) if TABLE1[n][0] >= 320 else n for n in TABLE1]
)
def test_recorded_counts_match_edgeq_and_torchinfo(name: str) -> None:
    size, macs, params = TABLE1[name]
    model = create_model(name).eval()
    ours = count(model, size)
    with torch.no_grad():
        theirs = torchinfo.summary(model, input_size=(1, 4, size, size), verbose=0, device="cpu")
    assert (ours.macs, ours.params) == (macs, params)
    assert (theirs.total_mult_adds, theirs.total_params) == (macs, params)


@pytest.mark.parametrize("name", list(DRAFTS))
def test_draft_counts_match_edgeq_and_torchinfo(name: str) -> None:
    size, _, macs, params = DRAFTS[name]
    model = create_model(name).eval()
    with torch.no_grad():
        theirs = torchinfo.summary(model, input_size=(1, 4, size, size), verbose=0, device="cpu")
    assert (count(model, size).macs, count(model, size).params) == (macs, params)
    assert (theirs.total_mult_adds, theirs.total_params) == (macs, params)
