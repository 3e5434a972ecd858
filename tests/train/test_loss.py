"""The executed-pixel Q and loss: same value as the runtime's Q maps, gradient only through it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from edgeq.models import default_spec
from edgeq.runtime.postprocess import Postprocessor
from edgeq.train.loss import PixelQ, huber_loss

SPEC = default_spec("fcn-160-4l")


@pytest.fixture(scope="module")
def post() -> Postprocessor:
    return Postprocessor(SPEC)


def test_pixel_q_equals_runtime_full_q(post: Postprocessor) -> None:
    """Reference: the runtime's own unrotate + full_q (OpenCV remap + bilinear matrices)."""
    rng = np.random.default_rng(0)
    net_out = rng.standard_normal(post.output_shape).astype(np.float32)
    full = post.full_q(post.unrotate(net_out))  # (2, K, H, W)
    pq = PixelQ(post)
    h, w = SPEC.heightmap_size
    keys = [
        (int(rng.integers(2)), int(rng.integers(16)), int(rng.integers(h)), int(rng.integers(w)))
        for _ in range(300)
    ]
    keys += [(1, 0, 0, 0), (0, 15, h - 1, w - 1), (1, 3, 0, w - 1), (0, 8, h // 2, w // 2)]
    out = torch.from_numpy(net_out)
    got = pq(out[[k for _, k, _, _ in keys]], keys).numpy()
    want = np.array([full[p, k, r, c] for p, k, r, c in keys])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_gradient_only_through_executed_pixel(post: Postprocessor) -> None:
    """d loss / d output is zero outside the (<= 4) coarse cells behind the executed pixel, and
    changing the output anywhere else leaves the loss unchanged."""
    pq = PixelQ(post)
    key = (1, 5, 101, 140)
    out = torch.randn(1, 2, 20, 20, requires_grad=True)
    loss = huber_loss(pq(out, [key]), torch.tensor([1.0]))
    loss.backward()
    flat, w = pq.terms(5, 101, 140)
    grad = out.grad.numpy()
    assert 1 <= flat.size <= 4 and np.all(grad[0, 0] == 0)  # push channel untouched
    mask = np.zeros(400, bool)
    mask[flat] = True
    g = grad[0, 1].reshape(-1)
    assert np.all(g[~mask] == 0) and np.all(g[mask] != 0)
    # perturb every other cell (and the other primitive): the loss does not move
    with torch.no_grad():
        noise = torch.randn(1, 2, 20, 20) * 5
        noise.view(1, 2, -1)[0, 1, torch.from_numpy(flat)] = 0
        loss2 = huber_loss(pq(out + noise, [key]), torch.tensor([1.0]))
    assert float(loss2) == pytest.approx(float(loss.detach()), abs=1e-6)


def test_huber_is_smooth_l1_by_hand() -> None:
    q, y = torch.tensor([0.2, 3.0]), torch.tensor([0.0, 0.5])
    # |d| < 1: 0.5 d^2 ; else |d| - 0.5
    assert float(huber_loss(q, y)) == pytest.approx(0.5 * 0.04 + (2.5 - 0.5))
