"""The Q-learning update without the simulator: the loss goes down on fixed transitions."""

from __future__ import annotations

import numpy as np
import torch

from edgeq.models import default_spec
from edgeq.train import TrainConfig
from edgeq.train.qlearning import QLearner, choose_action, init_batchnorm

ARCH = "fcn-80-5l"  # the cheapest zoo model


def scene(rng: np.random.Generator) -> tuple:
    """A synthetic heightmap: grey table with a few coloured blocks."""
    color = np.full((224, 224, 3), 64, np.uint8)
    depth = np.zeros((224, 224), np.float32)
    for _ in range(4):
        r, c = rng.integers(40, 170, size=2)
        color[r : r + 20, c : c + 15] = rng.integers(0, 255, size=3)
        depth[r : r + 20, c : c + 15] = rng.uniform(0.02, 0.05)
    return color, depth


def test_loss_goes_down_on_fixed_batch() -> None:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    learner = QLearner(TrainConfig(arch=ARCH), default_spec(ARCH))  # the paper's SGD settings
    states = [learner.inputs(*scene(rng)) for _ in range(3)]
    init_batchnorm(learner.model, [s[3:6] for s in states])
    items = [
        (states[0], (0, 3, 100, 90), 1.0),
        (states[1], (0, 9, 50, 60), 0.5),
        (states[2], (0, 12, 150, 30), 0.0),
    ]
    losses = [learner.update(items)[0] for _ in range(6)]
    assert losses[-1] < 0.5 * losses[0], losses
    assert all(b <= a * 1.02 for a, b in zip(losses, losses[1:])), losses
    assert learner.updates == 6


def test_update_returns_q_before_step_and_syncs_target() -> None:
    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    learner = QLearner(TrainConfig(arch=ARCH, target_sync_every=2), default_spec(ARCH))
    color, depth = scene(rng)
    batch = learner.inputs(color, depth)
    coarse = learner.coarse(batch)
    action = choose_action(learner.post, coarse, depth)
    _, (q,) = learner.update([(batch, action.key(), 0.0)])
    assert abs(q - action.q) < 1e-4  # the grad pass scores the executed pixel as the runtime did
    assert learner.target_version == 0
    before = [p.clone() for p in learner.target.parameters()]
    learner.update([(batch, action.key(), 0.0)])
    assert learner.target_version == 1
    assert any(not torch.equal(a, b) for a, b in zip(before, learner.target.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(learner.model.parameters(), learner.target.parameters()))


def test_grasp_also_trains_opposite_rotation() -> None:
    learner = QLearner(TrainConfig(arch=ARCH), default_spec(ARCH))
    assert learner.trained_keys((1, 3, 10, 20)) == [(1, 3, 10, 20), (1, 11, 10, 20)]
    assert learner.trained_keys((1, 12, 10, 20)) == [(1, 12, 10, 20), (1, 4, 10, 20)]
    assert learner.trained_keys((0, 3, 10, 20)) == [(0, 3, 10, 20)]


def test_exploration_keeps_primitive_and_second_best_rule() -> None:
    learner = QLearner(TrainConfig(arch=ARCH), default_spec(ARCH))
    rng = np.random.default_rng(2)
    coarse = rng.standard_normal((2, 16, 20, 20)).astype(np.float32)
    depth = np.zeros((224, 224), np.float32)
    for p in (0, 1):
        a = choose_action(learner.post, coarse, depth, primitive=p)
        full = learner.post.full_q(coarse)[p]
        assert a.primitive_index == p and abs(a.q - full.max()) < 1e-5
        b = choose_action(learner.post, coarse, depth, primitive=p, previous=a)
        assert b.key() != a.key() and b.primitive_index == p
