"""What QAT fine-tunes on, and its two losses (docs/design.md §4 and §6).

- **Transitions from the simulator** (``--sim``): the FP32 model plays greedy (second-best
  rule) in :class:`edgeq.sim.SimEnv`; each executed action gives a reward (grasp success 1,
  push that changed the depth heightmap 0.5) and the target ``y = r + gamma * max Q_fp32(s')``
  (the FP32 model is the fixed target network; no bootstrap when the scene emptied). The loss is
  the trainer's: Huber on the executed pixel only (:mod:`edgeq.train.loss`, ``PixelQ`` reads the
  pixel with the runtime's own rotation/upsampling), on that rotation's input.
- **Heightmaps only** (``--distill``: policy states of the FP32 model, a VPG log or an .npz
  folder, no rewards used): distillation to the FP32 model's Q maps, Huber between the
  fake-quant and FP32 outputs over every coarse cell of all 16 rotations, plus a margin term that
  keeps the FP32 argmax on top of the runtime's decision volume (:mod:`edgeq.qat.decision`). It
  keeps the quantized policy's decisions where the FP32 policy's are, which is what "no loss of
  task performance" asks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..runtime.postprocess import Postprocessor
from ..runtime.preprocess import Preprocessor

Heightmap = Tuple[np.ndarray, np.ndarray]
Key = Tuple[int, int, int, int]  # (primitive, rotation, row, col)


@dataclass(frozen=True)
class SimTransition:
    """One executed action: its state (index into the states list), action key, reward, target."""

    state: int
    key: Key
    reward: float
    target: float


@dataclass(frozen=True)
class SimPlay:
    """How the FP32 policy plays for its transitions: ``count`` greedy actions in a simulator of
    ``num_objects`` blocks seeded ``seed``, targets discounted by ``gamma``."""

    count: int
    seed: int = 0
    gamma: float = 0.5
    num_objects: int = 10


@dataclass(frozen=True)
class Margin:
    """The distillation's margin term: ``weight`` times :func:`~edgeq.qat.decision.margin_loss`
    with ``keep`` on the decision ``volume`` of the outputs."""

    volume: Callable[[torch.Tensor], torch.Tensor]
    weight: float
    keep: float = 0.5


def q_maps(model: nn.Module, pre: Preprocessor, color: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """``(K, 2, o, o)`` network output of one heightmap (no gradient)."""
    with torch.no_grad():
        return model(torch.from_numpy(pre(color, depth))).numpy()


def collect_sim_transitions(
    model: nn.Module,
    pre: Preprocessor,
    post: Postprocessor,
    play: SimPlay,
    on_step: Optional[Callable[[int], None]] = None,
) -> Tuple[List[Heightmap], List[SimTransition]]:
    """Play ``play.count`` greedy actions of ``model`` in the simulator: (states, transitions)."""
    from ..sim import Grid, SimEnv, should_reset

    count, seed, gamma, num_objects = play.count, play.seed, play.gamma, play.num_objects
    states: List[Heightmap] = []
    transitions: List[SimTransition] = []
    with SimEnv(seed=seed, num_objects=num_objects, grid=Grid.of(pre.spec)) as env:
        env.reset()
        color, depth = env.heightmap()
        previous, dry = None, 0
        for i in range(count):
            out = q_maps(model, pre, color, depth)
            action, _ = post.decide(out, depth, previous)
            result = env.execute(action)
            reward = (
                (1.0 if result.success else 0.0)
                if action.primitive == "grasp"
                else (0.5 if result.success else 0.0)
            )
            n_color, n_depth = env.heightmap()
            states.append((color, depth))
            empty = should_reset(n_depth, 0)
            bootstrap = 0.0 if empty else float(q_maps(model, pre, n_color, n_depth).max())
            transitions.append(
                SimTransition(len(states) - 1, action.key(), reward, reward + gamma * bootstrap)
            )
            dry = 0 if reward > 0 else dry + 1
            previous = action
            if should_reset(n_depth, dry):
                env.reset()
                n_color, n_depth = env.heightmap()
                previous, dry = None, 0
            color, depth = n_color, n_depth
            if on_step is not None:
                on_step(i + 1)
    return states, transitions


def transition_loss(
    net: nn.Module,
    pre: Preprocessor,
    post: Postprocessor,
    states: Sequence[Heightmap],
    batch: Sequence[SimTransition],
    beta: float = 1.0,
) -> torch.Tensor:
    """The trainer's loss: Huber of Q(s, a) at the executed pixel against the target, summed."""
    from ..train.loss import PixelQ, huber_loss

    x = torch.stack([torch.from_numpy(pre(*states[t.state])[t.key[1]]) for t in batch])
    q = PixelQ(post)(net(x), [t.key for t in batch])
    target = torch.tensor([t.target for t in batch], dtype=torch.float32)
    return huber_loss(q, target, beta)


def distill_loss(
    net: nn.Module,
    teacher: nn.Module,
    x: torch.Tensor,
    beta: float = 1.0,
    margin: Optional[Margin] = None,
) -> torch.Tensor:
    """Huber between the fake-quant net's and the FP32 model's outputs (mean over every cell), plus
    the ``margin`` term (None: none; ``x`` must then be one heightmap's K rotations)."""
    from .decision import margin_loss

    with torch.no_grad():
        target = teacher(x)
    out = net(x)
    loss = F.smooth_l1_loss(out, target, reduction="mean", beta=beta)
    if margin is not None and margin.weight > 0:
        loss = loss + margin.weight * margin_loss(margin.volume(out), margin.volume(target), margin.keep)
    return loss
