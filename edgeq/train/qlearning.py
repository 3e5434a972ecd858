"""The networks and the update of deep Q-learning, without the simulator (docs/design.md §4).

:class:`QLearner` holds the online and target networks, the optimizer and the runtime's own
pre- and post-processing (:class:`edgeq.runtime.preprocess.Preprocessor`,
:class:`edgeq.runtime.postprocess.Postprocessor`), so a state is seen, scored and decoded during training
exactly as the deployed runtime does it. Both networks run in eval() mode (BatchNorm with fixed
statistics, set once from a few scenes by :func:`init_batchnorm`): the function trained is the
function deployed, whatever the batch size.
"""

from __future__ import annotations

import copy
from typing import List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from ..models import create_model
from ..runtime.action import Action
from ..runtime.postprocess import Postprocessor
from ..runtime.preprocess import Preprocessor
from ..runtime.spec import ModelSpec
from .config import TrainConfig
from .loss import PixelQ, huber_loss

Key = Tuple[int, int, int, int]  # (primitive, rotation, row, col)


def init_batchnorm(model: nn.Module, batches: Sequence[np.ndarray]) -> None:
    """Set every BatchNorm's running statistics to the average over ``batches`` (no grad).

    A data-dependent initialisation: afterwards the model runs in eval() mode for good, so
    BatchNorm is a fixed per-channel affine map that keeps activations at a sane scale.
    """
    bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if not batches or not bns:
        model.eval()
        return
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over the batches
    model.train()
    with torch.no_grad():
        for b in batches:
            model(torch.from_numpy(b))
    for m, mom in zip(bns, saved):
        m.momentum = mom
    model.eval()


def choose_action(
    post: Postprocessor,
    coarse: np.ndarray,
    depth: np.ndarray,
    primitive: Optional[int] = None,
    previous: Optional[Action] = None,
) -> Action:
    """Best action over both primitives, or over ``primitive`` only (VPG's exploration picks
    the primitive at random, the place and angle greedily); the second best when it would
    repeat ``previous`` exactly (paper sec. 2.5)."""
    exclude = previous.key() if previous is not None else None
    if primitive is None:
        key, q = post.best(coarse, exclude)
    else:
        sub = (0,) + tuple(exclude[1:]) if exclude is not None and exclude[0] == primitive else None
        (_, k, row, col), q = post.best(coarse[primitive : primitive + 1], sub)  # type: ignore[arg-type]
        key = (primitive, k, row, col)
    return post.action(key, q, depth)


class QLearner:
    """Online and target networks, SGD, and the executed-pixel Huber update."""

    def __init__(self, config: TrainConfig, spec: ModelSpec, model: Optional[nn.Module] = None) -> None:
        self.config = config
        self.spec = spec
        self.pre = Preprocessor(spec)
        self.post = Postprocessor(spec)
        self.pixel_q = PixelQ(self.post)
        self.model = (model if model is not None else create_model(config.arch)).eval()
        self.target = copy.deepcopy(self.model).eval()
        for p in self.target.parameters():
            p.requires_grad_(False)
        self.optimizer = torch.optim.SGD(
            self.model.parameters(), lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay
        )
        self.updates = 0
        self.target_version = 0  # bumped at every target sync

    def inputs(self, color: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """The runtime's ``(K, 4, R, R)`` network input of a heightmap."""
        return self.pre(color, depth)

    def coarse(self, batch: np.ndarray, target: bool = False) -> np.ndarray:
        """16-rotation forward (no grad) -> ``(2, K, o, o)`` coarse maps in the heightmap frame."""
        net = self.target if target else self.model
        with torch.no_grad():
            out = net(torch.from_numpy(batch)).numpy()
        return self.post.unrotate(out)

    def target_value(self, color: np.ndarray, depth: np.ndarray) -> float:
        """``max Q_target(s')`` over primitives, rotations and pixels (the runtime's full Q);
        the online network's with ``target_network=False`` (VPG)."""
        return self.value(self.coarse(self.inputs(color, depth), target=self.config.target_network))

    def value(self, coarse: np.ndarray) -> float:
        """The largest Q of coarse maps over primitives, rotations and heightmap pixels."""
        _, value = self.post.best(coarse)
        return value

    def trained_keys(self, key: Key) -> List[Key]:
        """The executed (p, k, row, col), plus the rotation 180 deg away for a grasp (parallel jaws)."""
        p, k, row, col = key
        keys = [key]
        if p == 1:
            keys.append((p, (k + self.spec.num_rotations // 2) % self.spec.num_rotations, row, col))
        return keys

    def update(self, items: Sequence[Tuple[np.ndarray, Key, float]]) -> Tuple[float, List[float]]:
        """One SGD step on ``(inputs (K,4,R,R), executed key, target y)`` items.

        Only the executed rotation(s) of each state go through the network (batch = number of
        keys); the loss is the summed Huber loss of their executed-pixel Q. Returns the loss and,
        per item, its Q(s, a) before the step (for the replay priority).
        """
        xs, keys, ys, first = [], [], [], []
        for batch, key, y in items:
            first.append(len(keys))
            for kk in self.trained_keys(key):
                xs.append(batch[kk[1]])
                keys.append(kk)
                ys.append(y)
        x = torch.from_numpy(np.stack(xs))
        q = self.pixel_q(self.model(x), keys)
        loss = huber_loss(q, torch.tensor(ys, dtype=q.dtype), self.config.huber_beta)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        if self.updates % self.config.target_sync_every == 0:
            self.sync_target()
        qs = q.detach().numpy()
        return float(loss.item()), [float(qs[i]) for i in first]

    def sync_target(self) -> None:
        """Copy the online weights into the target network."""
        self.target.load_state_dict(self.model.state_dict())
        self.target_version += 1
