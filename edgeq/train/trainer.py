"""`edgeq train`: the paper's deep Q-learning in the simulator, top to bottom (DESIGN.md section 4).

One iteration: see the heightmap s, act epsilon-greedily (random primitive, greedy place and
angle, as VPG), execute in the simulator, reward r (grasp success 1, push that changed the
heightmap 0.5), observe s', target ``y = r + gamma * max Q_target(s')`` (0 future when the scene
is empty), then one SGD step on the Huber loss of the executed pixel of this transition plus
one replayed past transition (rank-based prioritized replay). New scene when empty or after 10
actions without reward; the spawn area shrinks quadratically. Checkpoints, the resume state and
the success plot are written every ``checkpoint_every`` iterations, all atomically.
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, List, Tuple, Union

import numpy as np
import torch

from .. import __version__
from ..errors import EdgeqError
from ..fileio import atomic_write_text
from ..models import checkpoint, default_spec
from .config import TrainConfig
from .logger import RunLogger, quantize_depth, read_log
from .meter import Clock, ProgressBar
from .qlearning import QLearner, choose_action, init_batchnorm
from .replay import RankReplay, Transition
from .resume import check_resumable, load_resume, load_run_config, save_resume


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


def scene_seed(seed: int, episode: int, tag: int = 0) -> int:
    """Seed of scene ``episode`` (tag 1: BatchNorm initialisation scenes)."""
    return int(np.random.SeedSequence([seed, tag, episode]).generate_state(1)[0])


def window_rate(prims: List[int], rewards: List[float], primitive: int, window: int) -> float:
    p, r = np.array(prims[-window:], dtype=int), np.array(rewards[-window:])
    mask = p == primitive
    return float((r[mask] > 0).mean()) if mask.any() else float("nan")


def train(config: TrainConfig, run_dir: Union[str, Path], resume: bool = False, progress: bool = True) -> TrainResult:
    """Train ``config.arch`` in the simulator into ``run_dir`` (or continue it with ``resume``)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        return _train(config, Path(run_dir), resume, progress)
    finally:
        torch.set_num_threads(threads)


def _train(config: TrainConfig, run_dir: Path, resume: bool, progress: bool) -> TrainResult:
    from ..sim import SimEnv, should_reset, spawn_scale_at

    spec = default_spec(config.arch)
    resume_path = run_dir / "models" / "resume.pt"
    if resume:
        check_resumable(config, load_run_config(run_dir), run_dir)
    elif (run_dir / "config.json").exists():
        raise EdgeqError(f"'{run_dir}' already holds a training run; pass --resume to continue it or choose another --out")

    torch.manual_seed(config.seed)
    random.seed(config.seed)
    learner = QLearner(config, spec)
    replay = RankReplay(config.replay_power)
    rng = np.random.default_rng(config.seed)  # exploration and replay draws
    start, episode, wall_before = 0, 0, 0.0
    if resume:
        state = load_resume(resume_path, learner, replay, rng)
        start, episode, wall_before = state["iteration"], state["episode"] + 1, state["wall_s"]
        if start >= config.iterations:
            raise EdgeqError(f"'{run_dir}' already has {start} iterations; pass --iterations > {start} to continue")
    logger = RunLogger(run_dir)
    env = SimEnv(seed=config.seed, num_objects=config.num_objects, spawn_scale=config.spawn_scale_start)
    if resume:
        logger.truncate(start)  # rows written after the last checkpoint
    else:
        atomic_write_text(run_dir / "config.json", config.to_json() + "\n")
        logger.write_info(spec)
        bn_batches = []
        for i in range(config.bn_init_scenes):
            env.reset(seed=scene_seed(config.seed, i, tag=1))
            bn_batches.append(learner.inputs(*_observe(env)))
        init_batchnorm(learner.model, bn_batches)
        learner.sync_target()
    prims: List[int] = read_log(run_dir, "executed-action")[:, 0].astype(int).tolist()  # for running success
    rewards: List[float] = read_log(run_dir, "reward-value")[:, 0].tolist()

    def new_scene(iteration: int) -> Tuple[np.ndarray, np.ndarray]:
        scale = spawn_scale_at(iteration, config.spawn_schedule_iterations, config.spawn_scale_start, config.spawn_scale_end)
        env.reset(num_objects=config.num_objects, spawn_scale=scale, seed=scene_seed(config.seed, episode))
        return _observe(env)

    color, depth = new_scene(start)
    previous, no_reward = None, 0
    grasp = push = float("nan")
    t0 = time.perf_counter()
    bar = ProgressBar(progress, start, config.iterations)
    clock = Clock()
    ckpt_path = logger.models_dir / "latest.pt"
    try:
        for it in range(start, config.iterations):
            with clock("io"):
                logger.save_state(it, color, depth)

            # -- act: epsilon-greedy over the primitive, greedy place and angle (VPG) --------
            with clock("act"):
                batch = learner.inputs(color, depth)
                coarse = learner.coarse(batch)
                explore = bool(rng.random() < config.epsilon(it))
                primitive = int(rng.integers(2)) if explore else None
                action = choose_action(learner.post, coarse, depth, primitive, previous)
                key = action.key()

            # -- execute, reward, observe s' -------------------------------------------------
            with clock("sim"):
                result = env.execute(action)
                success = bool(result.success)
                reward = (config.grasp_reward if key[0] == 1 else config.push_reward) if success else 0.0
                for name in env.objects_outside_workspace():
                    env.remove_object(name)
                next_color, next_depth = _observe(env)
            no_reward = 0 if reward > 0 else no_reward + 1
            done = should_reset(next_depth, 0, config.reset_after_no_reward)  # empty scene: terminal
            reset = done or should_reset(next_depth, no_reward, config.reset_after_no_reward)

            # -- target, store, learn (current transition + rank-based replay) ---------------
            with clock("target"):
                future = 0.0 if done else learner.target_value(next_color, next_depth)
            label = reward + config.gamma * future
            candidates = (replay.candidates(key[0], reward) if config.replay_balance else None)
            picks = [replay.sample(rng, candidates) for _ in range(config.replay_samples)]
            picks = [i for i in picks if i is not None]
            index = replay.add(Transition(it, key[0], key[1], key[2], key[3], reward, bool(done), bool(reset and not done),
                                          label, action.q, learner.target_version))
            if reset and not done:
                logger.save_state(it, next_color, next_depth, final=True)
            items = [(batch, key, label)]
            with clock("replay"):
                for i in picks:
                    items.append(_replay_item(replay[i], learner, logger, config))
            version = learner.target_version  # the replayed labels' (update may sync the target)
            with clock("update"):
                loss, predicted = learner.update(items)
            for i, (_, _, y), q in zip([index] + picks, items, predicted):
                replay.update(i, y, q, version if i != index else replay[i].label_version)

            logger.log_iteration(it, key, reward, label, action.q, not explore, success)
            prims.append(key[0])
            rewards.append(reward)
            if reset:
                logger.log_clearance(it)
                episode += 1
                with clock("sim"):
                    next_color, next_depth = new_scene(it + 1)
                previous, no_reward = None, 0
            else:
                previous = action
            color, depth = next_color, next_depth

            # -- report and checkpoint ------------------------------------------------------
            done_iters = it + 1
            grasp, push = (window_rate(prims, rewards, p, config.success_window) for p in (1, 0))
            bar.advance(grasp, push, config.epsilon(it), loss)
            if done_iters % config.log_every == 0 or done_iters == config.iterations:
                elapsed = time.perf_counter() - t0
                line = (f"it {done_iters} grasp {grasp:.3f} push {push:.3f} eps {config.epsilon(it):.3f} "
                        f"loss {loss:.4f} replay {len(replay)} scenes {episode} "
                        f"s/it {elapsed / (done_iters - start):.2f} wall_s {wall_before + elapsed:.0f} "
                        f"ms {clock.summary(done_iters - start)}")
                with open(run_dir / "progress.log", "a", encoding="utf-8") as f:
                    f.write(line + "\n")
            if done_iters % config.checkpoint_every == 0 or done_iters == config.iterations:
                last = replay[len(replay) - 1]
                if not last.done and not last.next_final:  # s' would be overwritten by a new scene on resume
                    logger.save_state(it, color, depth, final=True)
                    last.next_final = True
                meta = {"iteration": done_iters, "seed": config.seed, "config": config.to_dict(),
                        "grasp_success": grasp, "push_success": push, "success_window": config.success_window,
                        "trained": True, "wall_s": wall_before + time.perf_counter() - t0,
                        "edgeq_version": __version__}
                checkpoint.save(ckpt_path, learner.model, config.arch, spec, meta)
                if config.snapshot_every and done_iters % config.snapshot_every == 0:
                    checkpoint.save(logger.models_dir / f"snapshot-{done_iters:06d}.pt", learner.model, config.arch, spec, meta)
                save_resume(resume_path, learner, replay, rng, done_iters, episode, meta["wall_s"], config)
                _plot(run_dir, config.success_window)
    finally:
        bar.close()
        env.close()
    n = config.iterations - start
    wall = time.perf_counter() - t0
    return TrainResult(run_dir, config.iterations, n, grasp, push, wall, 1000.0 * wall / max(n, 1), ckpt_path)


def _observe(env: Any) -> Tuple[np.ndarray, np.ndarray]:
    """The sim's heightmap with depth quantised as its PNG stores it (replay sees the same state)."""
    color, depth = env.heightmap()
    return color, quantize_depth(depth)


def _replay_item(t: Transition, learner: QLearner, logger: RunLogger, config: TrainConfig) -> Tuple[np.ndarray, Tuple[int, int, int, int], float]:
    """A past transition's network input, key and target (recomputed with the target network)."""
    batch = learner.inputs(*logger.load_state(t.iteration))
    label = t.label
    if t.done:
        label = t.reward
    elif config.replay_refresh_targets and t.label_version != learner.target_version:
        next_state = logger.load_state(t.iteration, final=True) if t.next_final else logger.load_state(t.iteration + 1)
        label = t.reward + config.gamma * learner.target_value(*next_state)
    return batch, (t.primitive, t.rotation, t.row, t.col), label


def _plot(run_dir: Path, window: int) -> None:
    from .plot import plot_run

    plot_run(run_dir, run_dir / "training.png", window)
