"""Policy states: the heightmaps a reference policy itself visits in the simulator.

Decision fidelity and calibration should be measured where the policy acts, not on arbitrary
tabletops: :func:`policy_states` plays the reference (fp32) model greedily in
:class:`edgeq.sim.SimEnv` (the runtime's second-best rule: an exact repeat of the previous
action is replaced by the runner-up; VPG's reset rule: empty table or more than 10 actions
without reward) and records every heightmap it decided on. A seed names one stream of
rollouts; :data:`HELDOUT_OFFSET` separates the held-out streams (fidelity) from the
calibration / training streams, so they never share a scene.

Rolling out costs a network call and a physics step per state, so the states are cached in one
compressed ``.npz`` per (model file, scenes, seed) in ``cache_dir`` (default: a
``policy-states`` folder beside the model, where a user sees it), written atomically as soon as
a stream is rolled out: a run that dies later (in calibration, in the fidelity report) keeps it,
and its rerun rolls out nothing again. A cache holding at least the asked number is reused. A
cache that cannot be read (truncated, garbled, arrays of the wrong shape or type) is reported in
one line on the ``edgeq`` logger and rolled out again, replacing it; given explicitly as data
(``--data states.npz``), the same problem is a one-line error. Needs pybullet (the ``sim``
extra); torch-free.
"""

from __future__ import annotations

import json
import logging
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from ..errors import EdgeqError, choice_error
from ..fileio import PathLike, atomic_path, file_sha256
from .source import Heightmap, HeightmapSource

SCENES = ("random", "scenarios")
HELDOUT_OFFSET = 100_000  # held-out stream of seed s: s + HELDOUT_OFFSET (calibration uses s)
#: compare's default states of seed s: the scene set s + COMPARE_OFFSET, disjoint from calibrate's
#: held-out set (the one an INT8 file's refine bound is fitted on)
COMPARE_OFFSET = 200_000
#: calibrate's held-out set (and compare's): at most this many states per scene, from independent scenes
HELDOUT_PER_SCENE = 2
SCENARIO_ACTIONS = 30  # actions per scenario episode before the next scenario (scenes="scenarios")
MAX_CACHE_ARRAY_BYTES = 8 << 30  # one array of a policy-state file, uncompressed
_log = logging.getLogger("edgeq")


class PolicyStates(HeightmapSource):
    """Heightmaps held in memory (``colors (N, H, W, 3) uint8``, ``depths (N, H, W) float32``)."""

    def __init__(
        self,
        colors: np.ndarray,
        depths: np.ndarray,
        description: str,
        meta: Optional[Dict[str, Any]] = None,
        outputs: Optional[np.ndarray] = None,
    ) -> None:
        if len(colors) != len(depths):
            raise EdgeqError(
                f"{len(colors)} colour and {len(depths)} depth heightmaps; expected the same number"
            )
        if outputs is not None and len(outputs) != len(colors):
            raise EdgeqError(
                f"{len(outputs)} network outputs for {len(colors)} heightmaps; expected one per heightmap"
            )
        self.colors, self.depths = colors, depths
        self.description = description
        self.meta = dict(meta or {})
        #: the rolling-out model's network output on each state ``(N, K, 2, o, o)`` float32, when
        #: kept (held-out sets): the fp32 reference of a fidelity report, computed once
        #: (``meta["outputs_backend"]`` names the backend, ``meta["model_sha256"]`` the model)
        self.outputs = outputs

    def __len__(self) -> int:
        return len(self.colors)

    def _load(self, index: int) -> Heightmap:
        return self.colors[index], self.depths[index]

    def head(self, n: int) -> PolicyStates:
        """The first ``n`` states (a stream's prefix is the same rollout)."""
        if n > len(self):
            raise EdgeqError(f"asked for {n} policy states but {self.description} has {len(self)}")
        meta = dict(self.meta, count=n)
        if "scene_sizes" in meta:  # the scenes the first n states come from
            sizes, left = [], n
            for size in meta["scene_sizes"]:
                if left <= 0:
                    break
                sizes.append(min(int(size), left))
                left -= sizes[-1]
            meta.update(scene_sizes=sizes, scenes=len(sizes))
        outputs = self.outputs[:n] if self.outputs is not None else None
        return PolicyStates(self.colors[:n], self.depths[:n], _describe(meta), meta, outputs)


@dataclass(frozen=True)
class RolloutOptions:
    """How :func:`rollout_states` plays: scene kind, objects per random scene, backend of the model."""

    scenes: str = "random"  # random: VPG's randomly dropped blocks | scenarios: the 10 shipped test scenes
    num_objects: int = 10
    backend: str = "ort-fp32"

    def check(self) -> None:
        if self.scenes not in SCENES:
            raise choice_error("policy-state scenes", self.scenes, SCENES)


def _describe(meta: Dict[str, Any]) -> str:
    if meta.get("sampling") == "scenes":
        per = meta.get("per_scene")
        return (
            f"policy states: {meta['count']} heightmaps of {Path(meta['model']).name} rollouts from "
            f"{meta['scenes']} independent {meta.get('scene_kind', 'random')} scenes "
            f"({'at most ' + str(per) if per else 'whole episodes'} per scene, scene seeds of set "
            f"{meta['seed']})"
        )
    return (
        f"policy states: {meta['count']} heightmaps of {Path(meta['model']).name} rollouts "
        f"({meta['scenes']} scenes, seed {meta['seed']})"
    )


def rollout_states(
    model: PathLike, count: int, seed: int, options: RolloutOptions = RolloutOptions(), progress: bool = False
) -> PolicyStates:
    """Play ``model`` greedily in the simulator until ``count`` heightmaps were decided on."""
    from ..progress import progress_bar
    from ..runtime.runtime import Runtime
    from ..sim import Grid, SimEnv, list_scenarios, should_reset

    options.check()
    if not isinstance(count, int) or count < 1:
        raise EdgeqError(f"number of policy states {count!r} must be a whole number >= 1")
    rt = Runtime(model, backend=options.backend)
    s = rt.spec
    colors: List[np.ndarray] = []
    depths: List[np.ndarray] = []
    names = list_scenarios() if options.scenes == "scenarios" else []
    with rt, SimEnv(seed=seed, num_objects=options.num_objects, grid=Grid.of(s)) as env, progress_bar(
        f"rolling out {Path(model).name} (seed {seed})", count, progress
    ) as advance:
        episode = 0
        while len(colors) < count:
            _new_scene(env, names, episode, seed)
            rt.reset()
            dry = actions = 0
            color, depth = env.heightmap()
            while len(colors) < count:
                colors.append(color)
                depths.append(depth)
                advance(1)
                result = env.execute(rt.step(color, depth))
                actions += 1
                dry = 0 if result.success else dry + 1
                color, depth = env.heightmap()
                if (
                    should_reset(depth, dry)
                    or env.objects_outside_workspace()
                    or (names and actions >= SCENARIO_ACTIONS)
                ):
                    break
            episode += 1
    meta = {
        "model": str(model),
        "model_sha256": file_sha256(model),
        "seed": seed,
        "count": count,
        "scenes": options.scenes,
        "num_objects": options.num_objects,
        "backend": options.backend,
        "episodes": episode,
    }
    return PolicyStates(np.stack(colors), np.stack(depths).astype(np.float32), _describe(meta), meta)


def _new_scene(env: Any, names: List[str], episode: int, seed: int) -> None:
    """Random blocks (seeded stream) or the next shipped scenario, slightly jittered."""
    if names:
        env.load_scenario(
            names[episode % len(names)], jitter_m=0.005, jitter_rad=0.1, seed=seed * 1000 + episode
        )
    else:
        env.reset()


def cache_file(model: PathLike, seed: int, scenes: str, cache_dir: Optional[PathLike] = None) -> Path:
    """``<cache_dir>/<model stem>-<sha12>-<scenes>-seed<seed>.npz``."""
    model = Path(model)
    folder = Path(cache_dir) if cache_dir is not None else model.parent / "policy-states"
    return folder / f"{model.stem}-{file_sha256(model)[:12]}-{scenes}-seed{seed}.npz"


def load_cache(path: Path, strict: bool = True) -> Optional[PolicyStates]:
    """The states saved at ``path`` (None if absent). A file that is not a readable policy-state
    file is a one-line :class:`EdgeqError` (``strict``) or, for a cache, a logged note and None
    (the caller rolls out again and replaces it)."""
    if not path.is_file():
        return None
    try:
        return _read_states(path)
    except EdgeqError as e:
        if strict:
            raise
        _log.warning(f"note: {e}; rolling out again (the file is replaced)")
        return None


def _read_states(path: Path) -> PolicyStates:
    from ..runtime.bounds import json_text

    bad = f"policy-state file '{path}' is not readable"
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = sorted({"colors", "depths", "meta"} - set(z.files))
            if missing:
                raise EdgeqError(f"{bad}: it lacks {', '.join(missing)} (expected colors, depths, meta)")
            for name in ("colors", "depths"):
                size = z.zip.getinfo(f"{name}.npy").file_size
                if size > MAX_CACHE_ARRAY_BYTES:
                    raise EdgeqError(
                        f"{bad}: its {name} array is {size:,} bytes; accepted: at most "
                        f"{MAX_CACHE_ARRAY_BYTES:,}"
                    )
            meta = json_text(str(z["meta"]), f"{bad}: its meta")
            colors, depths = z["colors"], z["depths"]
            outputs = None
            if "outputs" in z.files:
                size = z.zip.getinfo("outputs.npy").file_size
                if size > MAX_CACHE_ARRAY_BYTES:
                    raise EdgeqError(
                        f"{bad}: its outputs array is {size:,} bytes; accepted: at most "
                        f"{MAX_CACHE_ARRAY_BYTES:,}"
                    )
                outputs = z["outputs"]
    except EdgeqError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile) as e:
        raise EdgeqError(
            f"{bad} ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'no details'})"[:300]
        ) from None
    if not isinstance(meta, dict) or not {"model", "seed", "count", "scenes"} <= set(meta):
        raise EdgeqError(f"{bad}: its meta is not a policy-state record (model, seed, count, scenes)")
    if colors.dtype != np.uint8 or colors.ndim != 4 or colors.shape[3:] != (3,):
        raise EdgeqError(f"{bad}: colors are {colors.dtype} {colors.shape}; expected uint8 (N, H, W, 3)")
    if depths.dtype != np.float32 or depths.shape != colors.shape[:3]:
        raise EdgeqError(
            f"{bad}: depths are {depths.dtype} {depths.shape}; expected float32 {colors.shape[:3]}"
        )
    if len(colors) < 1:
        raise EdgeqError(f"{bad}: it holds no states")
    if outputs is not None:
        if (
            outputs.dtype != np.float32
            or outputs.ndim != 5
            or len(outputs) != len(colors)
            or outputs.shape[2] != 2
        ):
            raise EdgeqError(
                f"{bad}: outputs are {outputs.dtype} {outputs.shape}; expected float32 "
                f"({len(colors)}, K, 2, o, o)"
            )
        if not np.isfinite(outputs).all() or not isinstance(meta.get("outputs_backend"), str):
            raise EdgeqError(f"{bad}: its outputs are not finite or name no backend")
    sizes = meta.get("scene_sizes")
    if sizes is not None and (
        not isinstance(sizes, list)
        or not all(isinstance(x, int) and x >= 1 for x in sizes)
        or sum(sizes) != len(colors)
    ):
        raise EdgeqError(f"{bad}: its scene sizes do not add up to its {len(colors)} states")
    if meta.get("sampling") == "scenes" and (sizes is None or meta.get("scenes") != len(sizes)):
        raise EdgeqError(f"{bad}: its number of scenes does not match its scene sizes")
    meta["count"] = len(colors)
    return PolicyStates(colors, depths, _describe(meta), meta, outputs)


def save_cache(states: PolicyStates, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            arrays = {
                "colors": states.colors,
                "depths": states.depths,
                "meta": np.asarray(json.dumps(states.meta)),
            }
            if states.outputs is not None:
                arrays["outputs"] = states.outputs
            np.savez_compressed(f, **arrays)
    return path


def policy_states(
    model: PathLike,
    count: int,
    seed: int,
    options: RolloutOptions = RolloutOptions(),
    cache_dir: Optional[PathLike] = None,
    progress: bool = False,
) -> PolicyStates:
    """``count`` states of the ``seed`` stream of ``model``, from the cache or rolled out (and cached)."""
    options.check()
    path = cache_file(model, seed, options.scenes, cache_dir)
    cached = load_cache(path, strict=False)  # a corrupt cache: one note, rolled out again
    if cached is not None and len(cached) >= count and cached.meta.get("num_objects") == options.num_objects:
        return cached.head(count)
    states = rollout_states(model, count, seed, options, progress)
    save_cache(states, path)
    return states


def calibration_and_heldout(
    model: PathLike,
    counts: Tuple[int, int],
    seed: int,
    options: RolloutOptions = RolloutOptions(),
    cache_dir: Optional[PathLike] = None,
    progress: bool = False,
) -> Tuple[Optional[PolicyStates], Optional[PolicyStates]]:
    """States of the calibration stream (``seed``) and of the disjoint held-out stream, ``counts``
    (calibration, held-out) of them (0: none)."""
    n_calib, n_heldout = counts
    calib = policy_states(model, n_calib, seed, options, cache_dir, progress) if n_calib > 0 else None
    held = (
        policy_states(model, n_heldout, seed + HELDOUT_OFFSET, options, cache_dir, progress)
        if n_heldout > 0
        else None
    )
    return calib, held


def scene_cache_file(
    model: PathLike, seed: int, scenes: str, per_scene: Optional[int], cache_dir: Optional[PathLike] = None
) -> Path:
    """``<cache_dir>/<model stem>-<sha12>-<scenes>-set<seed>-per<M|all>.npz`` (independent scenes)."""
    model = Path(model)
    folder = Path(cache_dir) if cache_dir is not None else model.parent / "policy-states"
    return folder / f"{model.stem}-{file_sha256(model)[:12]}-{scenes}-set{seed}-per{per_scene or 'all'}.npz"


def scene_states(
    model: PathLike,
    count: int,
    seed: int,
    per_scene: Optional[int] = None,
    options: RolloutOptions = RolloutOptions(),
    cache_dir: Optional[PathLike] = None,
    progress: bool = False,
    keep_outputs: bool = False,
    workers: Optional[int] = None,
) -> PolicyStates:
    """``count`` states of ``model``'s greedy play, at most ``per_scene`` per scene (None: whole
    episodes), from about ``count / per_scene`` scenes each started from its own seed
    (:func:`edgeq.data.scene_rollouts.scene_seed` of ``(seed, scene)``): independent scenes, so
    exchangeable samples for a conformal bound, and the same states however many ``workers``
    processes play them (default :func:`~edgeq.data.scene_rollouts.default_workers`).

    ``meta["scenes"]`` is the number of scenes (an int here; the scene kind is ``meta["scene_kind"]``),
    ``meta["scene_sizes"]`` the states of each;
    ``keep_outputs`` keeps the network output of every state (``states.outputs``: the fp32
    reference of a fidelity report, so it is never computed again). Cached like
    :func:`policy_states` (:func:`scene_cache_file`; a longer set serves a shorter request, a set
    without outputs is rolled out again when they are asked for)."""
    from ..progress import progress_bar
    from .scene_rollouts import SceneJob, default_workers, play_scenes

    options.check()
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise EdgeqError(f"number of policy states {count!r} must be a whole number >= 1")
    if per_scene is not None and (
        isinstance(per_scene, bool) or not isinstance(per_scene, int) or per_scene < 1
    ):
        raise EdgeqError(
            f"states per scene {per_scene!r} must be a whole number >= 1 (or None: whole episodes)"
        )
    path = scene_cache_file(model, seed, options.scenes, per_scene, cache_dir)
    cached = load_cache(path, strict=False)  # a corrupt cache: one note, rolled out again
    sha = file_sha256(model)
    if (
        cached is not None
        and len(cached) >= count
        and cached.meta.get("num_objects") == options.num_objects
        and cached.meta.get("model_sha256") == sha
        and cached.meta.get("sampling") == "scenes"
        and cached.meta.get("scene_kind") == options.scenes
        and cached.meta.get("per_scene") == per_scene
        and (
            not keep_outputs
            or (cached.outputs is not None and cached.meta.get("outputs_backend") == options.backend)
        )
    ):
        return cached.head(count)
    workers = default_workers(count) if workers is None else int(workers)
    threads = max(1, (os.cpu_count() or 1) // workers) if workers > 1 else None
    job = SceneJob(
        str(model),
        seed,
        per_scene,
        options.scenes,
        options.num_objects,
        options.backend,
        keep_outputs,
        threads,
    )
    per = f"at most {per_scene} per scene" if per_scene else "whole episodes"
    label = (
        f"rolling out {Path(model).name} (scene set {seed}, {per}, {workers} "
        f"process{'es' if workers > 1 else ''})"
    )
    with progress_bar(label, count, progress) as advance:
        played = play_scenes(job, count, workers, advance)
    colors = np.concatenate([p[0] for p in played])[:count]
    depths = np.concatenate([p[1] for p in played])[:count]
    outputs = np.concatenate([p[2] for p in played])[:count] if keep_outputs else None
    sizes = [len(p[0]) for p in played]
    sizes[-1] -= sum(sizes) - count
    meta = {
        "model": str(model),
        "model_sha256": sha,
        "seed": seed,
        "count": count,
        "scenes": len(sizes),
        "scene_kind": options.scenes,
        "num_objects": options.num_objects,
        "backend": options.backend,
        "sampling": "scenes",
        "per_scene": per_scene,
        "scene_sizes": sizes,
        "episodes": len(sizes),
    }
    if keep_outputs:
        meta["outputs_backend"] = options.backend
        meta["outputs_digests"] = output_digests(sha, options.backend, colors, depths, outputs)
    states = PolicyStates(colors, depths, _describe(meta), meta, outputs)
    save_cache(states, path)
    return states


def output_digests(model_sha256: str, backend: str, colors: Any, depths: Any, outputs: Any) -> List[str]:
    """One SHA-256 per state of (the model file's sha256, the backend, the state's colour and depth
    bytes, the network output kept for it): what ties a kept fp32 reference to its model and state
    (:func:`edgeq.quant.reference_cache.outputs_of` checks it before a report trusts the outputs)."""
    import hashlib

    out = []
    for arrays in zip(colors, depths, outputs):
        h = hashlib.sha256(f"{model_sha256}|{backend}".encode())
        for a in arrays:
            a = np.ascontiguousarray(a)
            h.update(f"{a.dtype}{a.shape}".encode())
            h.update(a.data)
        out.append(h.hexdigest())
    return out


def executed_states(source: HeightmapSource) -> HeightmapSource:
    """The heightmaps of a VPG log on which an action was executed (a row of
    ``transitions/executed-action.log.txt``, VPG's ``[primitive, rotation, y, x]`` per iteration):
    the states the logged policy acted on. Any other source, or a log without that file, is
    returned unchanged."""
    from .readers import VPGLogSource
    from .source import Subset

    if not isinstance(source, VPGLogSource):
        return source
    logs = [
        source.folder / "transitions" / "executed-action.log.txt",
        source.folder.parent / "transitions" / "executed-action.log.txt",
    ]
    log = next((p for p in logs if p.is_file()), None)
    if log is None:
        return source
    try:
        rows = np.loadtxt(log, ndmin=2)
    except ValueError as e:
        raise EdgeqError(f"'{log}' is not a VPG executed-action log (rows of 4 numbers): {e}") from None
    n = len(rows)
    keep = [i for i, (color, _) in enumerate(source.pairs) if int(color.name.split(".")[0]) < n]
    if not keep:
        raise EdgeqError(
            f"'{log}' lists {n} executed actions but none of the log's heightmaps is one of them"
        )
    sub = Subset(source, keep)
    sub.description = f"{source.description}, {len(keep)} executed states"
    return sub
