"""Decision fidelity: does model B choose what model A chooses, and what does B's choice cost A?

Both sides run the full decision step of the runtime: :class:`~edgeq.runtime.preprocess.Preprocessor`,
any backend of the table (``edgeq.runtime.backends.create``: ``ort-fp32``, ``ort-int8``,
``openvino``, ``trt-int8``, ``torch`` ...), :class:`~edgeq.runtime.postprocess.Postprocessor`
(its argmax and its full-Q upsampling). Per heightmap we record

- top-1: the same action (primitive, rotation and pixel); near: same primitive and rotation,
  pixel within ``NEAR_PX`` (Euclidean); same primitive; same rotation within one step (circular);
- regret ``(Q_A(a*) - Q_A(b*)) / (max Q_A - min Q_A)``: what A loses by executing B's action,
  as a share of the range of A's Q volume (0 when they agree);
- the fp32 margin ``(Q_A(a*) - Q_A(runner-up)) / range``, the runner-up being A's best *other
  decision* (another primitive or rotation, or a pixel more than one coarse cell away): how close
  A's decision is to a tie, so disagreements can be split into near-ties and real ones
  (:data:`~edgeq.quant.stats.MARGIN_BINS`);
- max / mean ``|Q_A - Q_B|`` over the full ``(2, K, H, W)`` volume.

Top-1 and near come with a 95 % Wilson interval, the regret p99 with a bootstrap interval.

Refined INT8 (:mod:`edgeq.runtime.refine`): :meth:`Reference.modes` judges one INT8 file in
several modes from a single INT8 pass per heightmap: plain, the k best rotations re-scored, and
adaptive with a bound set on the *other* half of the states (two-fold cross-fitting, so the
bound never judges the states it was measured on). The float maps of the re-scored rotations
are A's own (A is the float twin), taken from A's reference pass. Torch-free.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..errors import EdgeqError
from ..fileio import atomic_write_text
from ..runtime.action import Action
from ..runtime.postprocess import Postprocessor
from ..runtime.preprocess import Preprocessor
from ..runtime.spec import ModelSpec
from .stats import MARGIN_BINS, bootstrap_ci, margin_table, wilson

NEAR_PX = 2.0
_NO_BATCH = np.empty(0, dtype=np.float32)  # Reference.modes: the twin's maps are cached, nothing to feed
CONTRACT = ("input_size", "output_size", "num_rotations", "heightmap_size", "resolution", "workspace", "align_corners")
Key = Tuple[int, int, int, int]


@dataclass(frozen=True)
class StateStats:
    """Fidelity figures of one heightmap (see the module docstring)."""

    top1: bool
    near: bool
    same_primitive: bool
    same_rotation: bool
    regret: float
    margin: float
    abs_max: float
    abs_sum: float
    rel_mean: float
    cells: int
    rescored: int = 0  # rotations the float twin re-scored (refined modes)
    gap: float = 0.0  # INT8 best minus the INT8 score of A's best rotation (Q units)


@dataclass(frozen=True)
class FidelityReport:
    a: str
    b: str
    source: str
    images: int
    top1: float
    near: float
    same_primitive: float
    same_rotation: float
    regret_mean: float  # regret as a share of A's Q range
    regret_p95: float
    regret_p99: float
    regret_max: float
    q_abs_max: float
    q_abs_mean: float
    q_rel_mean: float  # mean |Q_A - Q_B| / range of Q_A
    margin_median: float  # fp32 margin of A's decision, share of the range
    top1_ci: Tuple[float, float] = (0.0, 1.0)  # 95 % Wilson
    near_ci: Tuple[float, float] = (0.0, 1.0)
    regret_p99_ci: Tuple[float, float] = (0.0, 0.0)  # 95 % bootstrap
    by_margin: List[Dict[str, Any]] = field(default_factory=list)  # margin bin -> n, top1, near, regret
    backend_a: str = ""
    backend_b: str = ""
    mode: str = "int8"  # int8 (plain) | refine k=N | refine adaptive
    rescored_mean: float = 0.0  # rotations re-scored by the float twin per step (refined modes)
    rescored_max: int = 0
    cpu: str = ""  # the CPU and its int8 class the figures were measured on
    others: List[Dict[str, Any]] = field(default_factory=list)  # the same states in the other modes (summaries)

    def describe(self) -> str:
        lo, hi = self.top1_ci
        mode = "" if self.mode == "int8" else f" [{self.mode}: {self.rescored_mean:.2f} rotations re-scored on average, max {self.rescored_max}]"
        lines = [
            f"decision fidelity of {Path(self.b).name} ({self.backend_b}){mode} vs {Path(self.a).name} ({self.backend_a}) "
            f"on {self.images} held-out heightmaps ({self.source}){' on ' + self.cpu if self.cpu else ''}:",
            f"  top-1 action agreement {100 * self.top1:.1f}% (95% CI {100 * lo:.1f}-{100 * hi:.1f}), "
            f"near (same primitive+rotation, <= {NEAR_PX:g} px) {100 * self.near:.1f}% "
            f"(CI {100 * self.near_ci[0]:.1f}-{100 * self.near_ci[1]:.1f}), "
            f"same primitive {100 * self.same_primitive:.1f}%, same rotation +-1 {100 * self.same_rotation:.1f}%",
            f"  regret (share of the Q range) mean {100 * self.regret_mean:.2f}%, p95 {100 * self.regret_p95:.2f}%, "
            f"p99 {100 * self.regret_p99:.2f}% (CI {100 * self.regret_p99_ci[0]:.2f}-{100 * self.regret_p99_ci[1]:.2f}), "
            f"max {100 * self.regret_max:.2f}%",
            f"  |Q error| max {self.q_abs_max:.4g}, mean {self.q_abs_mean:.4g} ({100 * self.q_rel_mean:.2f}% of the Q range); "
            f"fp32 margin median {100 * self.margin_median:.2f}% of the range",
            "  agreement by fp32 margin:  " + "; ".join(
                f"{b['bin']}: {b['n']} states, top-1 {100 * b['top1']:.0f}%, near {100 * b['near']:.0f}%"
                for b in self.by_margin if b["n"]),
        ]
        if self.others:
            lines += ["  " + line for line in modes_lines([self.summary()] + self.others)]
        return "\n".join(lines)

    def summary(self) -> Dict[str, Any]:
        """The headline figures (what an INT8 file keeps in its metadata)."""
        keys = ("images", "top1", "near", "regret_p95", "regret_p99", "regret_max", "source", "mode",
                "rescored_mean", "rescored_max", "cpu")
        return {k: getattr(self, k) for k in keys}

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)


def modes_lines(summaries: Sequence[Dict[str, Any]]) -> List[str]:
    """The table of one INT8 file's modes (plain, k, adaptive): top-1, near, regret p99, re-scored."""
    lines = [f"{'mode':<18}{'top-1':>8}{'near':>8}{'regret p99':>12}{'re-scored':>11}"]
    for o in summaries:
        lines.append(f"{o['mode']:<18}{100 * o['top1']:7.1f}%{100 * o['near']:7.1f}%{100 * o['regret_p99']:11.3f}%"
                     f"{o['rescored_mean']:8.2f}/{o['rescored_max']:<2}")
    return lines


def default_backend(path: Union[str, Path]) -> str:
    """ONNX Runtime for the file's precision (``ort-fp32`` / ``ort-int8``); ``torch`` for a checkpoint."""
    from ..runtime.backends import model_precision

    if Path(path).suffix.lower() == ".pt":
        return "torch"
    return "ort-int8" if model_precision(path) == "int8-qdq" else "ort-fp32"


class Side:
    """One model on one backend of the runtime's table."""

    def __init__(self, path: Union[str, Path], backend: Optional[str] = None, threads: Optional[int] = None) -> None:
        from ..runtime.backends import create

        self.path = Path(path)
        self.backend_name = backend or default_backend(path)
        self.backend, self.spec, self.info = create(self.backend_name, self.path, threads)

    @classmethod
    def of(cls, backend: Any, path: Union[str, Path], spec: ModelSpec, info: Dict[str, Any]) -> Side:
        """A Side on a backend opened elsewhere (e.g. an INT8 file's float twin, by open_twin)."""
        side = cls.__new__(cls)
        side.path, side.backend_name, side.backend, side.spec, side.info = Path(path), backend.name, backend, spec, info
        return side

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        return self.backend.infer(batch)

    def close(self) -> None:
        self.backend.close()


def same_contract(a: Side, b: Side) -> None:
    diff = [k for k in CONTRACT if getattr(a.spec, k) != getattr(b.spec, k)]
    if diff:
        raise EdgeqError(
            f"'{a.path}' and '{b.path}' differ in {', '.join(f'{k} ({getattr(a.spec, k)} vs {getattr(b.spec, k)})' for k in diff)}; "
            "compare models that take the same heightmaps"
        )


def margin_of(q: np.ndarray, key: Key, radius: float) -> float:
    """``Q[key]`` minus the best *other decision*: another primitive or rotation, or the same one
    more than ``radius`` px away (a smooth Q map's neighbours of the argmax are the same decision)."""
    p, k, r, c = key
    flat = q.reshape(q.shape[0] * q.shape[1], -1).max(axis=1)
    flat[p * q.shape[1] + k] = -np.inf
    sl = q[p, k]
    yy, xx = np.ogrid[: sl.shape[0], : sl.shape[1]]
    far = (yy - r) ** 2 + (xx - c) ** 2 > radius * radius
    same = float(sl[far].max()) if far.any() else -np.inf
    other = max(float(flat.max()), same)
    return float(q[key]) - other if np.isfinite(other) else 0.0


def decision_stats(qa: np.ndarray, qb: np.ndarray, key_a: Key, key_b: Key, radius: float) -> StateStats:
    """Compare two decisions from their full Q volumes ``(2, K, H, W)`` and argmax keys."""
    span = float(qa.max() - qa.min()) or 1.0
    err = np.abs(qa - qb)
    k = qa.shape[1]
    dk = abs(key_a[1] - key_b[1]) % k
    return StateStats(
        top1=tuple(key_a) == tuple(key_b),
        near=tuple(key_a[:2]) == tuple(key_b[:2]) and float(np.hypot(key_a[2] - key_b[2], key_a[3] - key_b[3])) <= NEAR_PX,
        same_primitive=key_a[0] == key_b[0],
        same_rotation=min(dk, k - dk) <= 1,
        regret=(float(qa[tuple(key_a)]) - float(qa[tuple(key_b)])) / span,
        margin=margin_of(qa, tuple(key_a), radius) / span,
        abs_max=float(err.max()),
        abs_sum=float(err.sum(dtype=np.float64)),
        rel_mean=float(err.mean(dtype=np.float64)) / span,
        cells=int(err.size),
    )


def decision_radius(spec: ModelSpec) -> float:
    """One coarse cell in heightmap pixels (P / o): farther than this is another decision."""
    return spec.pad_size / spec.output_size


def state_stats(post: Postprocessor, coarse_a: np.ndarray, key_a: Key, coarse_b: np.ndarray, key_b: Key) -> StateStats:
    """:func:`decision_stats` from coarse maps ``(2, K, o, o)``, upsampled by the runtime's ``full_q``."""
    return decision_stats(post.full_q(coarse_a), post.full_q(coarse_b), key_a, key_b, decision_radius(post.spec))


class Reference:
    """Model A's decisions on a fixed list of heightmaps, computed once, to compare many B's against."""

    def __init__(self, side: Side, source: Any, indices: Sequence[int], progress: bool = False) -> None:
        from ..progress import progress_bar

        self.side, self.source, self.indices = side, source, [int(i) for i in indices]
        self.spec: ModelSpec = side.spec
        self.pre, self.post = Preprocessor(self.spec), Postprocessor(self.spec)
        self.decisions: List[Tuple[np.ndarray, Key]] = []
        self.nets: List[np.ndarray] = []  # A's network output per heightmap (the float twin's maps)
        with progress_bar(f"reference decisions ({side.backend_name})", len(self.indices), progress) as advance:
            for i in self.indices:
                color, depth = self.source.check(i, self.spec.heightmap_size)
                net = np.asarray(side(self.pre(color, depth)), dtype=np.float32)
                act, coarse = self.post.decide(net, depth)
                self.decisions.append((coarse, act.key()))
                self.nets.append(net)
                advance(1)

    def _batch(self, i: int) -> np.ndarray:
        color, depth = self.source.check(i, self.spec.heightmap_size)
        return self.pre(color, depth)

    def _depth(self, i: int) -> np.ndarray:
        return self.source.check(i, self.spec.heightmap_size)[1]

    def _decide(self, side: Any, i: int) -> Tuple[Action, np.ndarray]:
        color, depth = self.source.check(i, self.spec.heightmap_size)
        return self.post.decide(side(self.pre(color, depth)), depth)

    def modes(self, b: Any, label: str, backend_b: str = "", fixed: Sequence[int] = (1, 2, 4),
              progress: bool = False, bound: Optional[float] = None,
              twin: Any = None, cap: Optional[int] = None,
              coverage: float = 0.99) -> Tuple[Dict[str, FidelityReport], List[Tuple[float, int]]]:
        """Fidelity of INT8 model ``b`` plain, refined with the ``fixed`` k's and adaptive, from one
        pass of ``b`` per heightmap; and each heightmap's rotation gap
        (:func:`edgeq.runtime.refine.rotation_gap`), from which the stored bound is taken.

        ``bound`` / ``cap``: the adaptive bound and largest rotation count to judge (an INT8
        file's own); None: each half judged with those of the other half (cross-fitting).
        ``twin``: the float twin when it is not A (a :class:`Side`); None: A's own maps.
        Returns the reports and each heightmap's (gap, rank) of A's best rotation."""
        from ..progress import progress_bar
        from ..runtime.refine import (
            RefinePolicy,
            bound_from_gaps,
            cap_from_ranks,
            gap_and_rank,
            refined_decision,
        )

        n = len(self.indices)
        nets8: List[np.ndarray] = []
        with progress_bar(f"INT8 decisions ({label})", n, progress) as advance:
            for i in self.indices:
                nets8.append(np.asarray(b(self._batch(i)), dtype=np.float32))
                advance(1)
        measured = [gap_and_rank(self.post, self.post.unrotate(n8), key[1]) for n8, (_, key) in zip(nets8, self.decisions)]
        gaps = [g for g, _ in measured]
        ranks = [r for _, r in measured]
        K = self.spec.num_rotations
        policies: List[Tuple[str, Any]] = [("int8", None)] + [(f"refine k={k}", [RefinePolicy("fixed", k)] * n) for k in fixed]
        if bound is not None:
            policies.append(("refine adaptive", [RefinePolicy("adaptive", int(cap or K), float(bound))] * n))
        elif n >= 2:  # adaptive: each half judged with the bound and cap of the other half
            halves = [RefinePolicy("adaptive", cap_from_ranks(ranks[1::2], K, coverage), bound_from_gaps(gaps[1::2], coverage)),
                      RefinePolicy("adaptive", cap_from_ranks(ranks[0::2], K, coverage), bound_from_gaps(gaps[0::2], coverage))]
            policies.append(("refine adaptive", [halves[j % 2] for j in range(n)]))
        twin_nets = None
        if twin is not None:
            with progress_bar(f"float twin ({twin.backend_name})", n, progress) as advance:
                twin_nets = []
                for i in self.indices:
                    twin_nets.append(np.asarray(twin(self._batch(i)), dtype=np.float32))
                    advance(1)
        reports: Dict[str, FidelityReport] = {}
        for mode, per_state in policies:
            stats: List[StateStats] = []
            for j, i in enumerate(self.indices):
                coarse_a, key_a = self.decisions[j]
                depth = self._depth(i)
                rescored = 0
                if per_state is None:
                    act_b, coarse_b = self.post.decide(nets8[j], depth)
                else:
                    net_a = self.nets[j] if twin_nets is None else twin_nets[j]
                    # the float maps are the twin's full output, already computed: no batch to run
                    act_b, coarse_b, rec = refined_decision(self.post, _NO_BATCH, nets8[j], lambda _x, _n=net_a: _n,
                                                            per_state[j], depth, None, pad_to_full=True)
                    rescored = len(rec.rotations)
                s = state_stats(self.post, coarse_a, key_a, coarse_b, act_b.key())
                stats.append(dataclasses.replace(s, rescored=rescored, gap=gaps[j]))
            reports[mode] = summarize(str(self.side.path), label, self.source.description, stats,
                                      self.side.backend_name, backend_b, mode)
        return reports, measured

    def against(self, b: Any, label: str, backend_b: str = "", progress: bool = False) -> FidelityReport:
        """Fidelity of ``b`` (a :class:`Side` or any ``batch -> (K, 2, o, o)`` callable) against A."""
        from ..progress import progress_bar

        stats: List[StateStats] = []
        with progress_bar(f"comparing decisions ({label})", len(self.indices), progress) as advance:
            for i, (coarse_a, key_a) in zip(self.indices, self.decisions):
                act_b, coarse_b = self._decide(b, i)
                stats.append(state_stats(self.post, coarse_a, key_a, coarse_b, act_b.key()))
                advance(1)
        return summarize(str(self.side.path), label, self.source.description, stats, self.side.backend_name, backend_b)


def summarize(a: str, b: str, source: str, stats: List[StateStats], backend_a: str = "", backend_b: str = "",
              mode: str = "int8") -> FidelityReport:
    """Aggregate per-heightmap figures into a :class:`FidelityReport`."""
    if not stats:
        raise EdgeqError("no heightmaps to compare")
    from ..runtime.cpu import cpu_label

    n = len(stats)
    r = np.asarray([s.regret for s in stats])
    top1 = np.asarray([s.top1 for s in stats])
    near = np.asarray([s.near for s in stats])
    margins = np.asarray([s.margin for s in stats])
    return FidelityReport(
        a=a, b=b, source=source, images=n,
        top1=float(top1.mean()), near=float(near.mean()),
        same_primitive=float(np.mean([s.same_primitive for s in stats])),
        same_rotation=float(np.mean([s.same_rotation for s in stats])),
        regret_mean=float(r.mean()), regret_p95=float(np.percentile(r, 95)), regret_p99=float(np.percentile(r, 99)),
        regret_max=float(r.max()),
        q_abs_max=max(s.abs_max for s in stats),
        q_abs_mean=sum(s.abs_sum for s in stats) / sum(s.cells for s in stats),
        q_rel_mean=float(np.mean([s.rel_mean for s in stats])),
        margin_median=float(np.median(margins)),
        top1_ci=wilson(int(top1.sum()), n), near_ci=wilson(int(near.sum()), n),
        regret_p99_ci=bootstrap_ci(r, lambda x: float(np.percentile(x, 99))),
        by_margin=margin_table(margins, top1, near, r, MARGIN_BINS),
        backend_a=backend_a, backend_b=backend_b, mode=mode,
        rescored_mean=float(np.mean([s.rescored for s in stats])), rescored_max=int(max(s.rescored for s in stats)),
        cpu=cpu_label(),
    )


def resolve_states(data: Any, model_a: Union[str, Path], spec: ModelSpec, n_images: int, seed: int,
                   progress: bool = False, cache_dir: Optional[Union[str, Path]] = None) -> Any:
    """Held-out heightmaps: ``"sim"`` = policy states of A (held-out stream of ``seed``, A on its
    default backend), ``"synth"`` / None = synthetic tabletops (seed ``seed + 1000``), a policy-state
    ``.npz``, a folder, or a HeightmapSource."""
    from ..data import HeightmapSource, SynthSource, open_source

    if isinstance(data, HeightmapSource):
        return data
    if data is None or str(data) == "synth":
        return SynthSource(n_images, seed + 1000, spec.heightmap_size, spec.resolution, spec.workspace)
    from ..data.policy_states import (
        HELDOUT_OFFSET,
        RolloutOptions,
        executed_states,
        load_cache,
        policy_states,
    )

    if str(data) == "sim":
        opts = RolloutOptions(backend=default_backend(model_a))
        return policy_states(model_a, n_images, seed + HELDOUT_OFFSET, opts, cache_dir, progress)
    if Path(data).suffix == ".npz" and Path(data).is_file():
        states = load_cache(Path(data))
        if states is None:
            raise EdgeqError(f"'{data}' is not a policy-state file")
        return states
    return executed_states(open_source(data))


def compare(
    a_path: Union[str, Path],
    b_path: Union[str, Path],
    source: Any = None,
    n_images: int = 100,
    seed: int = 0,
    progress: bool = False,
    backend_a: Optional[str] = None,
    backend_b: Optional[str] = None,
    cache_dir: Optional[Union[str, Path]] = None,
    refine: Union[str, int] = "auto",
) -> FidelityReport:
    """Decision fidelity of model B against reference A on ``n_images`` heightmaps drawn with ``seed``.

    ``source``: see :func:`resolve_states`; the backends default to :func:`default_backend`.
    ``refine``: for an INT8 B that names its float twin, the mode the headline figures are of
    (``auto``: the file's default, as ``Runtime`` runs it; ``0``: plain INT8; ``k``: the k best
    rotations); the report also lists plain, k = 1, 2, 4 and adaptive with the file's bound.
    """
    if not isinstance(n_images, int) or n_images < 1:
        raise EdgeqError(f"--images {n_images!r} must be a whole number >= 1")
    a = Side(a_path, backend_a)
    b = Side(b_path, backend_b)
    try:
        same_contract(a, b)
        states = resolve_states(source, a_path, a.spec, n_images, seed, progress, cache_dir)
        indices = states.draw(n_images, seed) if len(states) != n_images else list(range(n_images))
        from ..data.checks import check_heightmaps  # Runtime.step's checks, before any work

        check_heightmaps(states, indices, a.spec, progress)
        ref = Reference(a, states, indices, progress)
        from ..runtime.refine import parse_refine, twin_entry

        word, k = parse_refine(refine, a.spec.num_rotations)
        entry = twin_entry(b.info, b.path.name) if str(b.info.get("precision", "")).startswith("int8") else None
        if entry is None or word == "off":
            if word not in ("off", "auto"):
                raise EdgeqError(f"--refine {refine} needs an INT8 file that names its float twin; '{b.path.name}' does not")
            return ref.against(b, str(b.path), b.backend_name, progress)
        return _refined_report(ref, a, b, entry, word, k, progress)
    finally:
        a.close()
        b.close()


def _refined_report(ref: Reference, a: Side, b: Side, entry: Dict[str, Any], word: str, k: int, progress: bool) -> FidelityReport:
    """The headline report of B's refine mode, with the other modes' summaries attached."""
    from ..fileio import file_sha256
    from ..runtime.refine import open_twin

    twin = None
    if file_sha256(a.path) != entry["float_sha256"]:  # judge B's own twin, not A
        twin = Side.of(open_twin(b.path, entry, b.spec, b.backend_name, "ort-fp32"),
                       b.path.parent / entry["float_model"], b.spec, {"precision": "fp32"})
    default_k = int(entry.get("default_k", 4))
    try:
        fixed = sorted({1, 2, 4, k if word == "fixed" else default_k})
        reports, _ = ref.modes(b, str(b.path), b.backend_name, fixed, progress, entry.get("bound"), twin,
                               entry.get("max_rotations"))
    finally:
        if twin is not None:
            twin.close()
    if word == "fixed":
        main = f"refine k={k}"
    elif word == "adaptive" or entry.get("default") == "adaptive":
        if "refine adaptive" not in reports:
            raise EdgeqError(f"'{b.path.name}' has no measured adaptive bound; give --refine k")
        main = "refine adaptive"
    else:
        main = f"refine k={default_k}"
    head = reports[main]
    return dataclasses.replace(head, others=[r.summary() for m, r in reports.items() if m != main])


def compare_cli(a_path: Union[str, Path], b_path: Union[str, Path], data: Any, n_images: int, seed: int,
                json_path: Optional[Union[str, Path]] = None, backend_a: Optional[str] = None,
                backend_b: Optional[str] = None) -> FidelityReport:
    """:func:`compare` with a progress bar, optionally writing the report as JSON (atomically)."""
    report = compare(a_path, b_path, data, n_images, seed, True, backend_a, backend_b)
    if json_path is not None:
        atomic_write_text(json_path, json.dumps(report.to_dict(), indent=2, sort_keys=True) + "\n")
    return report
