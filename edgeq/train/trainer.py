"""`edgeq train`: the paper's deep Q-learning in the simulator, one named step at a time (docs/design.md §4).

One iteration (:meth:`_Run.iteration`): **act** on the heightmap s epsilon-greedily (random
primitive, greedy place and angle, as VPG); **execute** in the simulator and reward r (grasp
success 1, push that changed the heightmap 0.5); **target** ``y = r + gamma * max Q'(s')`` (0
future when the scene is empty); **learn**: one SGD step on the Huber loss of the executed pixel
of this transition plus one replayed past transition (rank-based prioritized replay). New scene
when empty or after 10 actions without reward; the spawn area shrinks quadratically.
Checkpoints, the resume state and the success plot are written every ``checkpoint_every``
iterations, all atomically.

``Q'`` is the target network (the paper; synced every ``target_sync_every`` updates), or with
``target_network=False`` the online network before this update (VPG): then the one 16-rotation
forward on s' gives both the future value and the next action (VPG acts one update late too),
which saves a forward pass per iteration.
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, List, Optional, Tuple, Union

import numpy as np
import torch

from ..errors import EdgeqError
from ..fileio import atomic_write_text
from ..models import checkpoint, default_spec
from ..version import __version__
from .config import TrainConfig
from .logger import IterationRow, RunLogger, quantize_depth, read_log
from .meter import Clock, ProgressBar
from .qlearning import QLearner, choose_action, init_batchnorm
from .replay import RankReplay, Transition

Key = Tuple[int, int, int, int]


@dataclass
class TrainResult:
    run_dir: Path
    iterations: int  # total executed in the run folder
    new_iterations: int  # executed by this call
    grasp_success: float  # over the last success_window iterations (NaN: no grasp)
    push_success: float
    wall_s: float  # this call
    ms_per_iteration: float  # this call: sim + forwards + update + logging
    checkpoint: Path


@dataclass
class _Step:
    """What one iteration did, passed from step to step."""

    batch: np.ndarray
    action: Any
    explore: bool
    reward: float = 0.0
    success: bool = False
    done: bool = False  # s' is empty (terminal)
    reset: bool = False  # a new scene follows
    label: float = 0.0
    loss: float = float("nan")
    next_coarse: Optional[np.ndarray] = None  # online Q of s' (target_network=False)


def scene_seed(seed: int, episode: int, tag: int = 0) -> int:
    """Seed of scene ``episode`` (tag 1: BatchNorm initialisation scenes)."""
    return int(np.random.SeedSequence([seed, tag, episode]).generate_state(1)[0])


def window_rate(prims: List[int], rewards: List[float], primitive: int, window: int) -> float:
    p, r = np.array(prims[-window:], dtype=int), np.array(rewards[-window:])
    mask = p == primitive
    return float((r[mask] > 0).mean()) if mask.any() else float("nan")


def train(
    config: TrainConfig,
    run_dir: Union[str, Path],
    resume: bool = False,
    progress: bool = True,
    on_iteration: Optional[Callable[[int, float, float], None]] = None,
) -> TrainResult:
    """Train ``config.arch`` in the simulator into ``run_dir`` (or continue it with ``resume``).

    ``on_iteration(done, grasp, push)`` is called after each iteration and its checkpoint, if any
    (``edgeq sweep`` reports to Ray Tune from it)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        run = _Run(config, Path(run_dir), resume)
        return run.loop(progress, on_iteration)
    finally:
        torch.set_num_threads(threads)


def _observe(env: Any) -> Tuple[np.ndarray, np.ndarray]:
    """The sim's heightmap with depth quantised as its PNG stores it (replay sees the same state)."""
    color, depth = env.heightmap()
    return color, quantize_depth(depth)


class _Run:
    """One training run: its learner, replay, simulator and logs, and the steps of an iteration."""

    def __init__(self, config: TrainConfig, run_dir: Path, resume: bool) -> None:
        from ..sim import SimEnv
        from .resume import check_resumable, load_resume, load_run_config

        self.config, self.run_dir, self.spec = config, run_dir, default_spec(config.arch)
        self.resume_path = run_dir / "models" / "resume.pt"
        if resume:
            check_resumable(config, load_run_config(run_dir), run_dir)
        elif (run_dir / "config.json").exists():
            raise EdgeqError(
                f"'{run_dir}' already holds a training run; pass resume=True to continue it or choose "
                "another run_dir",
                params=("resume", "run_dir"),
            )
        torch.manual_seed(config.seed)
        random.seed(config.seed)
        self.learner = QLearner(config, self.spec)
        self.replay = RankReplay(config.replay_power)
        self.rng = np.random.default_rng(config.seed)  # exploration and replay draws
        self.start, self.episode, self.wall_before = 0, 0, 0.0
        if resume:
            state = load_resume(self.resume_path, self.learner, self.replay, self.rng)
            self.start, self.episode, self.wall_before = state.iteration, state.episode + 1, state.wall_s
            if self.start >= config.iterations:
                raise EdgeqError(
                    f"'{run_dir}' already has {self.start} iterations; pass iterations > "
                    f"{self.start} to continue",
                    params=("iterations",),
                )
        self.logger = RunLogger(run_dir)
        self.env = SimEnv(
            seed=config.seed,
            num_objects=config.num_objects,
            spawn_scale=config.spawn_scale_start,
            blocks=config.blocks,
        )
        if resume:
            self.logger.truncate(self.start)  # rows written after the last checkpoint
        else:
            self._initialise()
        self.prims: List[int] = read_log(run_dir, "executed-action")[:, 0].astype(int).tolist()
        self.rewards: List[float] = read_log(run_dir, "reward-value")[:, 0].tolist()
        self.clock = Clock()
        self.ckpt_path = self.logger.models_dir / "latest.pt"

    def _initialise(self) -> None:
        """A new run: config, info, BatchNorm statistics from a few scenes, target = online."""
        atomic_write_text(self.run_dir / "config.json", self.config.to_json() + "\n")
        self.logger.write_info(self.spec)
        batches = []
        for i in range(self.config.bn_init_scenes):
            self.env.reset(seed=scene_seed(self.config.seed, i, tag=1))
            batches.append(self.learner.inputs(*_observe(self.env)))
        init_batchnorm(self.learner.model, batches)
        self.learner.sync_target()

    def new_scene(self, iteration: int) -> Tuple[np.ndarray, np.ndarray]:
        from ..sim import spawn_scale_at

        c = self.config
        seed = scene_seed(c.seed, self.episode)
        if (
            c.packed_share > 0
            and np.random.default_rng(scene_seed(c.seed, self.episode, tag=2)).random() < c.packed_share
        ):
            self.env.reset_packed(num_objects=c.num_objects, seed=seed)
        else:
            scale = spawn_scale_at(
                iteration, c.spawn_schedule_iterations, c.spawn_scale_start, c.spawn_scale_end
            )
            self.env.reset(num_objects=c.num_objects, spawn_scale=scale, seed=seed)
        return _observe(self.env)

    def loop(
        self, progress: bool, on_iteration: Optional[Callable[[int, float, float], None]] = None
    ) -> TrainResult:
        """Iterations ``start .. config.iterations``, with reports and checkpoints."""
        c = self.config
        self.state = self.new_scene(self.start)
        self.coarse: Optional[np.ndarray] = None  # online Q of the current state when already known
        self.previous, self.no_reward = None, 0
        self.grasp = self.push = float("nan")
        self.t0 = time.perf_counter()
        bar = ProgressBar(progress, self.start, c.iterations)
        try:
            for it in range(self.start, c.iterations):
                step = self.iteration(it)
                self.grasp, self.push = (
                    window_rate(self.prims, self.rewards, p, c.success_window) for p in (1, 0)
                )
                bar.advance(self.grasp, self.push, c.epsilon(it), step.loss)
                self.report(it + 1, step.loss)
                if on_iteration is not None:
                    on_iteration(it + 1, self.grasp, self.push)
        finally:
            bar.close()
            self.env.close()
        n = c.iterations - self.start
        wall = time.perf_counter() - self.t0
        return TrainResult(
            self.run_dir,
            c.iterations,
            n,
            self.grasp,
            self.push,
            wall,
            1000.0 * wall / max(n, 1),
            self.ckpt_path,
        )

    def iteration(self, it: int) -> _Step:
        """act -> execute -> target -> learn -> log, then the next state (or a new scene)."""
        with self.clock("io"):
            self.logger.save_state(it, *self.state)
        step = self.act(it)
        next_state = self.execute(step)
        with self.clock("target"):
            step.label = step.reward + self.config.gamma * self.future(step, next_state)
        self.learn(it, step, next_state)
        key = step.action.key()
        row = IterationRow(key, step.reward, step.label, step.action.q, not step.explore, step.success)
        self.logger.log_iteration(it, row)
        self.prims.append(key[0])
        self.rewards.append(step.reward)
        if step.reset:
            self.logger.log_clearance(it)
            self.episode += 1
            with self.clock("sim"):
                next_state = self.new_scene(it + 1)
            self.previous, self.no_reward, self.coarse = None, 0, None
        else:
            self.previous, self.coarse = step.action, step.next_coarse
        self.state = next_state
        return step

    def act(self, it: int) -> _Step:
        """Epsilon-greedy over the primitive, greedy place and angle (VPG)."""
        with self.clock("act"):
            color, depth = self.state
            batch = self.learner.inputs(color, depth)
            coarse = self.coarse if self.coarse is not None else self.learner.coarse(batch)
            explore = bool(self.rng.random() < self.config.epsilon(it))
            primitive = int(self.rng.integers(2)) if explore else None
            action = choose_action(self.learner.post, coarse, depth, primitive, self.previous)
        return _Step(batch, action, explore)

    def execute(self, step: _Step) -> Tuple[np.ndarray, np.ndarray]:
        """Run the action, reward it, drop blocks that left the workspace; returns s'."""
        from ..sim import should_reset

        c = self.config
        with self.clock("sim"):
            result = self.env.execute(step.action)
            step.success = bool(result.success)
            grasp = step.action.key()[0] == 1
            step.reward = (c.grasp_reward if grasp else c.push_reward) if step.success else 0.0
            for name in self.env.objects_outside_workspace():
                self.env.remove_object(name)
            color, depth = _observe(self.env)
        self.no_reward = 0 if step.reward > 0 else self.no_reward + 1
        step.done = should_reset(depth, 0, c.reset_after_no_reward)  # empty scene: terminal
        step.reset = step.done or should_reset(depth, self.no_reward, c.reset_after_no_reward)
        return color, depth

    def future(self, step: _Step, next_state: Tuple[np.ndarray, np.ndarray]) -> float:
        """``max Q'(s')``: the target network's, or the online one's before this update (VPG)."""
        if step.done:
            return 0.0
        if self.config.target_network:
            return self.learner.target_value(*next_state)
        coarse = self.learner.coarse(self.learner.inputs(*next_state))
        if not step.reset:
            step.next_coarse = coarse  # the next action comes from the same forward (VPG)
        return self.learner.value(coarse)

    def learn(self, it: int, step: _Step, next_state: Tuple[np.ndarray, np.ndarray]) -> None:
        """Store the transition, replay past ones (rank-based) and take one SGD step."""
        c, replay, key = self.config, self.replay, step.action.key()
        candidates = replay.candidates(key[0], step.reward) if c.replay_balance else None
        picks = [replay.sample(self.rng, candidates) for _ in range(c.replay_samples)]
        picks = [i for i in picks if i is not None]
        index = replay.add(
            Transition(
                it,
                key[0],
                key[1],
                key[2],
                key[3],
                step.reward,
                bool(step.done),
                bool(step.reset and not step.done),
                step.label,
                step.action.q,
                self.learner.target_version,
            )
        )
        if step.reset and not step.done:
            self.logger.save_state(it, *next_state, final=True)
        items = [(step.batch, key, step.label)]
        with self.clock("replay"):
            items.extend(self.replay_item(replay[i]) for i in picks)
        version = self.learner.target_version  # the replayed labels' (update may sync the target)
        with self.clock("update"):
            step.loss, predicted = self.learner.update(items)
        for i, (_, _, y), q in zip([index] + picks, items, predicted):
            replay.update(i, y, q, version if i != index else replay[i].label_version)

    def replay_item(self, t: Transition) -> Tuple[np.ndarray, Key, float]:
        """A past transition's network input, key and target (recomputed with the target network)."""
        batch = self.learner.inputs(*self.logger.load_state(t.iteration))
        label = t.label
        if t.done:
            label = t.reward
        elif self.config.replay_refresh_targets and t.label_version != self.learner.target_version:
            nxt = (
                self.logger.load_state(t.iteration, final=True)
                if t.next_final
                else self.logger.load_state(t.iteration + 1)
            )
            label = t.reward + self.config.gamma * self.learner.target_value(*nxt)
        return batch, (t.primitive, t.rotation, t.row, t.col), label

    def report(self, done_iters: int, loss: float) -> None:
        """The progress.log line and, on schedule, checkpoint, snapshot, resume state and plot."""
        c = self.config
        it = done_iters - 1
        if done_iters % c.log_every == 0 or done_iters == c.iterations:
            elapsed = time.perf_counter() - self.t0
            line = (
                f"it {done_iters} grasp {self.grasp:.3f} push {self.push:.3f} eps {c.epsilon(it):.3f} "
                f"loss {loss:.4f} replay {len(self.replay)} scenes {self.episode} "
                f"s/it {elapsed / (done_iters - self.start):.2f} wall_s {self.wall_before + elapsed:.0f} "
                f"ms {self.clock.summary(done_iters - self.start)}"
            )
            with open(self.run_dir / "progress.log", "a", encoding="utf-8") as f:
                f.write(line + "\n")
        if done_iters % c.checkpoint_every == 0 or done_iters == c.iterations:
            self.checkpoint(done_iters)

    def checkpoint(self, done_iters: int) -> None:
        from .plot import plot_run
        from .resume import ResumePoint, save_resume

        c, last = self.config, self.replay[len(self.replay) - 1]
        if not last.done and not last.next_final:  # s' would be overwritten by a new scene on resume
            self.logger.save_state(done_iters - 1, *self.state, final=True)
            last.next_final = True
        meta = {
            "iteration": done_iters,
            "seed": c.seed,
            "config": c.to_dict(),
            "grasp_success": self.grasp,
            "push_success": self.push,
            "success_window": c.success_window,
            "trained": True,
            "wall_s": self.wall_before + time.perf_counter() - self.t0,
            "edgeq_version": __version__,
        }
        checkpoint.save(self.ckpt_path, self.learner.model, c.arch, self.spec, meta)
        if c.snapshot_every and done_iters % c.snapshot_every == 0:
            snap = self.logger.models_dir / f"snapshot-{done_iters:06d}.pt"
            checkpoint.save(snap, self.learner.model, c.arch, self.spec, meta)
        point = ResumePoint(done_iters, self.episode, meta["wall_s"])
        save_resume(self.resume_path, self.learner, self.replay, self.rng, point, c)
        plot_run(self.run_dir, self.run_dir / "training.png", c.success_window)
