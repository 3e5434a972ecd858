"""Policy states from independent scenes, rolled out in parallel worker processes.

:func:`edgeq.data.policy_states.scene_states` asks for "N states, at most M per scene": scene
``j`` of set ``seed`` starts the simulator from its own seed (:func:`scene_seed`), so a scene's
states depend on ``(seed, j)`` only, never on which process played it or what it played before.
That makes the scenes independent samples (what a conformal bound fitted on them needs) and lets
:func:`play_scenes` hand them to ``workers`` processes (each one Runtime and one SimEnv, ONNX
Runtime with ``cpu_count // workers`` threads) and still return the same states as one process:
the scenes ``0 .. J`` in order, ``J`` the first scene at which ``count`` states are reached
(states stream back one by one, so the set is complete as soon as its last state is played;
workers still playing later scenes are then stopped).

A worker that fails sends its error back (one line, raised here as :class:`EdgeqError`); one
that dies is noticed within a second. Workers are forked where the OS can (nothing of the parent's
ONNX Runtime or pybullet state is used in them), else spawned. Needs pybullet (the ``sim`` extra); torch-free.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

from ..errors import EdgeqError

#: a whole episode (``per_scene`` None) ends by VPG's reset rule or after this many actions
MAX_SCENE_ACTIONS = 50
#: below this many states the scenes are played in this process (starting workers costs seconds)
MIN_PARALLEL_STATES = 24
SceneResult = Tuple[np.ndarray, np.ndarray, Optional[np.ndarray]]  # colors, depths, outputs of one scene


@dataclass(frozen=True)
class SceneJob:
    """What every scene of one set is played with (picklable: it goes to the workers)."""

    model: str
    seed: int
    per_scene: Optional[int]  # at most this many states per scene; None: the whole episode
    scenes: str = "random"  # random | scenarios (edgeq.data.policy_states.SCENES)
    num_objects: int = 10
    backend: str = "ort-fp32"
    keep_outputs: bool = False  # keep the network output of every state (a fidelity reference)
    threads: Optional[int] = None  # ONNX Runtime threads of each player (None: the library default)


def scene_seed(seed: int, scene: int) -> int:
    """The simulator seed of scene ``scene`` of set ``seed`` (NumPy's SeedSequence of both)."""
    return int(np.random.SeedSequence([int(scene), int(seed) & 0xFFFFFFFFFFFFFFFF]).generate_state(1)[0])


def default_workers(count: int) -> int:
    """Processes for ``count`` states: ``EDGEQ_ROLLOUT_WORKERS`` if set, else 2 on 2+ cores (1 for
    few states)."""
    text = os.environ.get("EDGEQ_ROLLOUT_WORKERS", "")
    if text.strip():
        try:
            value = int(text)
        except ValueError:
            raise EdgeqError(f"EDGEQ_ROLLOUT_WORKERS={text!r} must be a whole number >= 1") from None
        if value < 1:
            raise EdgeqError(f"EDGEQ_ROLLOUT_WORKERS={text!r} must be a whole number >= 1")
        return value
    return 1 if count < MIN_PARALLEL_STATES else min(2, os.cpu_count() or 1)


class _Recorder:
    """A backend that keeps a copy of its last output (the state's fp32 reference), else the same."""

    def __init__(self, backend: Any) -> None:
        self._backend = backend
        self.last: Optional[np.ndarray] = None

    def infer(self, feeds: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        out = self._backend.infer(feeds)
        self.last = np.array(out[self._backend.output_name], dtype=np.float32, copy=True)
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self._backend, name)


class Player:
    """One Runtime and one SimEnv that play scenes of a :class:`SceneJob`."""

    def __init__(self, job: SceneJob) -> None:
        from ..runtime.runtime import Runtime
        from ..sim import Grid, SimEnv, list_scenarios

        self.job = job
        self.rt = Runtime(job.model, backend=job.backend, threads=job.threads)
        self.recorder = _Recorder(self.rt.backend)
        self.rt.backend = self.recorder
        s = self.rt.spec
        try:
            self.env = SimEnv(seed=job.seed & 0xFFFFFFFF, num_objects=job.num_objects, grid=Grid.of(s))
        except BaseException:
            self.rt.close()
            raise
        self.names = list_scenarios() if job.scenes == "scenarios" else []

    def play(
        self,
        scene: int,
        on_state: Optional[Callable[[np.ndarray, np.ndarray, Optional[np.ndarray]], None]] = None,
    ) -> SceneResult:
        """The states of scene ``scene``: its first heightmap, then one per action, up to
        ``per_scene``; ``on_state(color, depth, output)`` is called as each one is decided on."""
        from ..sim import should_reset

        job, env, rt = self.job, self.env, self.rt
        sseed = scene_seed(job.seed, scene)
        if self.names:
            env.load_scenario(self.names[scene % len(self.names)], jitter_m=0.005, jitter_rad=0.1, seed=sseed)
        else:
            env.reset(seed=sseed)
        rt.reset()
        limit = job.per_scene or MAX_SCENE_ACTIONS
        colors: List[np.ndarray] = []
        depths: List[np.ndarray] = []
        outputs: List[np.ndarray] = []
        dry = 0
        color, depth = env.heightmap()
        while len(colors) < limit:
            colors.append(color)
            depths.append(depth.astype(np.float32, copy=False))
            action = rt.step(color, depth)
            if job.keep_outputs:
                outputs.append(self.recorder.last)
            if on_state is not None:
                on_state(colors[-1], depths[-1], outputs[-1] if job.keep_outputs else None)
            if len(colors) >= limit:
                break
            result = env.execute(action)
            dry = 0 if result.success else dry + 1
            color, depth = env.heightmap()
            if should_reset(depth, dry) or env.objects_outside_workspace():
                break
        outs = np.stack(outputs) if job.keep_outputs else None
        return np.stack(colors), np.stack(depths), outs

    def close(self) -> None:
        try:
            self.env.close()
        finally:
            self.rt.close()


def _worker(job: SceneJob, tasks: Any, results: Any) -> None:
    """A worker process: play the scenes it is given, sending each state as it comes, until None."""
    import signal

    # the parent stops a worker with SIGTERM and handles Ctrl-C itself; a forked worker must not
    # run the parent's handlers (the CLI's turn SIGTERM into an exception with a traceback)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    results.cancel_join_thread()  # exit without waiting for states the parent no longer reads
    player = None
    try:
        player = Player(job)
        while True:
            scene = tasks.get()
            if scene is None:
                break
            player.play(scene, lambda c, d, o, _s=scene: results.put(("state", _s, (c, d, o))))
            results.put(("end", scene, None))
    except BaseException as e:  # sent back whole: the parent raises it as one line
        text = str(e).splitlines()[0] if str(e) else type(e).__name__
        results.put(("error", -1, f"{type(e).__name__}: {text}"[:500]))
    finally:
        if player is not None:
            player.close()


def _prefix(received: Dict[int, SceneResult], count: int) -> Optional[int]:
    """The last scene J such that scenes 0..J are in and hold >= count states, else None."""
    total, j = 0, 0
    while j in received:
        total += len(received[j][0])
        if total >= count:
            return j
        j += 1
    return None


def play_scenes(
    job: SceneJob, count: int, workers: int = 1, advance: Callable[[int], None] = lambda n: None
) -> List[SceneResult]:
    """Scenes ``0 .. J`` of ``job`` in order, ``J`` the first at which ``count`` states are reached."""
    if workers <= 1:
        received: Dict[int, SceneResult] = {}
        player = Player(job)
        shown = 0
        try:
            while _prefix(received, count) is None:
                scene = len(received)
                received[scene] = player.play(scene)
                step = min(len(received[scene][0]), count - shown)
                shown += step
                advance(step)
        finally:
            player.close()
        return [received[j] for j in range(len(received))]
    return _play_parallel(job, count, workers, advance)


def _enough(parts: Dict[int, List[Tuple[Any, Any, Any]]], ended: set, count: int) -> Optional[List[int]]:
    """States taken from each scene 0..J once scenes 0..J-1 ended and J has what is still needed."""
    taken: List[int] = []
    total, j = 0, 0
    while j in parts:
        have = len(parts[j])
        if total + have >= count:
            return taken + [count - total]
        if j not in ended:
            return None
        taken.append(have)
        total += have
        j += 1
    return None


def _play_parallel(
    job: SceneJob, count: int, workers: int, advance: Callable[[int], None]
) -> List[SceneResult]:
    # fork where there is one: spawn would import the caller's main module again, which breaks a
    # script without a __main__ guard; each worker opens its own ORT session and pybullet client
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    tasks, results = ctx.Queue(), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(job, tasks, results), daemon=True) for _ in range(workers)]
    for p in procs:
        p.start()
    parts: Dict[int, List[Tuple[Any, Any, Any]]] = {}
    ended: set = set()
    issued = shown = 0
    try:
        while True:
            taken = _enough(parts, ended, count)
            if taken is not None:
                break
            sizes = [len(parts[j]) for j in ended]
            per = float(np.mean(sizes)) if sizes else float(job.per_scene or 8)
            under_way = sum(len(v) for v in parts.values())
            in_flight = issued - len(ended)
            # every worker busy and one scene queued each, while the scenes under way may fall short
            while in_flight < 2 * workers and (in_flight == 0 or under_way + in_flight * per < count + per):
                tasks.put(issued)
                parts.setdefault(issued, [])
                issued += 1
                in_flight += 1
            try:
                kind, scene, payload = results.get(timeout=1.0)
            except queue.Empty:
                dead = [p for p in procs if not p.is_alive()]
                if dead:
                    raise EdgeqError(
                        f"a rollout worker process died (exit code {dead[0].exitcode}); "
                        "rerun with EDGEQ_ROLLOUT_WORKERS=1 to see why"
                    ) from None
                continue
            if kind == "error":
                raise EdgeqError(f"rollout worker failed: {payload}")
            if kind == "end":
                ended.add(scene)
                continue
            parts[scene].append(payload)
            if shown < count - 1:  # the last one when the states are complete
                shown += 1
                advance(1)
    finally:
        for p in procs:  # the scenes still under way are not needed
            p.terminate()
        for p in procs:
            p.join(timeout=10)
        tasks.cancel_join_thread()
        for q in (tasks, results):
            q.close()
    advance(count - shown)
    out: List[SceneResult] = []
    for j, n in enumerate(taken):
        got = parts[j][:n]
        outs = np.stack([g[2] for g in got]) if job.keep_outputs else None
        out.append((np.stack([g[0] for g in got]), np.stack([g[1] for g in got]), outs))
    return out
