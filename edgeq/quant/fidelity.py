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
  (:data:`~edgeq.quant.fidelity_stats.MARGIN_BINS`);
- max / mean ``|Q_A - Q_B|`` over the full ``(2, K, H, W)`` volume.

Top-1 and near come with a 95 % Wilson interval, the regret p99 with a bootstrap interval.

Refined INT8 (:mod:`edgeq.runtime.refine`): :meth:`Reference.modes` judges one INT8 file in
several modes from a single INT8 pass per heightmap: plain, the k best rotations re-scored, and
adaptive with a bound set on the *other* half of the states (two-fold cross-fitting, so the
bound never judges the states it was measured on). The float maps of re-scored whole rotations
are the twin's own pass (A's when A is the twin); the cells row runs the deployed cells graph
through the runtime's refined step (:mod:`edgeq.quant.fidelity_cells`), never the twin's pass,
so a wrong or broken cells graph shows in the report as it shows in a ``Runtime``. Torch-free.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..errors import EdgeqError
from ..runtime.action import Action
from ..runtime.postprocess import Postprocessor
from ..runtime.preprocess import Preprocessor
from ..runtime.refine.rule import DEFAULT_COVERAGE
from ..runtime.refine.rule import cells_rule as fit_cells_rule
from ..runtime.spec import ModelSpec
from .fidelity_stats import MARGIN_BINS, bootstrap_ci, margin_table, wilson
from .reference_cache import CONTRACT  # the spec fields two models must share to be compared

NEAR_PX = 2.0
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
    rescored: int = 0  # rotations the float twin touched (refined modes)
    gap: float = 0.0  # INT8 best minus the INT8 score of A's best rotation (Q units)
    float_work: float = 0.0  # rotation-equivalents of float work in this step (refined modes)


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
    mode: str = "int8"  # a refine Mode label: int8 | cells | rotations k=N | rotations adaptive | fp32 twin
    rescored_mean: float = 0.0  # rotations the float twin touched per step (refined modes)
    rescored_max: int = 0
    float_work_mean: float = 0.0  # rotation-equivalents of float work per step (refined modes)
    float_work_max: float = 0.0
    cpu: str = ""  # the CPU and its int8 class the figures were measured on
    others: List[Dict[str, Any]] = field(
        default_factory=list
    )  # the same states in the other modes (summaries)

    def describe(self) -> str:
        lo, hi = self.top1_ci
        mode = (
            ""
            if self.mode in ("int8", "draft alone")
            else (
                f" [{self.mode}: float work {self.float_work_mean:.2f} "
                f"rotation-equivalents per step, max {self.float_work_max:.2f}]"
            )
        )
        lines = [
            f"decision fidelity of {Path(self.b).name} ({self.backend_b}){mode} vs {Path(self.a).name} "
            f"({self.backend_a}) on {self.images} held-out heightmaps "
            f"({self.source}){' on ' + self.cpu if self.cpu else ''}:",
            f"  top-1 action agreement {100 * self.top1:.1f}% (95% CI {100 * lo:.1f}-{100 * hi:.1f}), near "
            f"(same primitive+rotation, <= {NEAR_PX:g} px) {100 * self.near:.1f}% (CI "
            f"{100 * self.near_ci[0]:.1f}-{100 * self.near_ci[1]:.1f}), same primitive "
            f"{100 * self.same_primitive:.1f}%, same rotation +-1 {100 * self.same_rotation:.1f}%",
            f"  regret (share of the Q range) mean {100 * self.regret_mean:.2f}%, p95 "
            f"{100 * self.regret_p95:.2f}%, p99 {100 * self.regret_p99:.2f}% (CI "
            f"{100 * self.regret_p99_ci[0]:.2f}-{100 * self.regret_p99_ci[1]:.2f}), max "
            f"{100 * self.regret_max:.2f}%",
            f"  |Q error| max {self.q_abs_max:.4g}, mean {self.q_abs_mean:.4g} "
            f"({100 * self.q_rel_mean:.2f}% of the Q range); fp32 margin median "
            f"{100 * self.margin_median:.2f}% of the range",
            "  agreement by fp32 margin:  "
            + "; ".join(
                f"{b['bin']}: {b['n']} states, top-1 {100 * b['top1']:.0f}%, near {100 * b['near']:.0f}%"
                for b in self.by_margin
                if b["n"]
            ),
        ]
        if self.others:
            lines += ["  " + line for line in modes_lines([self.summary()] + self.others)]
        return "\n".join(lines)

    def summary(self) -> Dict[str, Any]:
        """The headline figures (what an INT8 file keeps in its metadata)."""
        keys = (
            "images",
            "top1",
            "near",
            "regret_p95",
            "regret_p99",
            "regret_max",
            "source",
            "mode",
            "rescored_mean",
            "rescored_max",
            "float_work_mean",
            "float_work_max",
            "cpu",
        )
        return {k: getattr(self, k) for k in keys}

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)


def modes_lines(summaries: Sequence[Dict[str, Any]]) -> List[str]:
    """The table of one INT8 file's modes: top-1, near, regret p99, and the float work per step
    in rotation-equivalents (one = one rotation's fp32 pass; the fp32 twin alone costs K)."""
    lines = [f"{'mode':<20}{'top-1':>8}{'near':>8}{'regret p99':>12}{'float work (rot-eq)':>22}"]
    for o in summaries:
        fw = f"{o.get('float_work_mean', 0.0):.2f} (max {o.get('float_work_max', 0.0):.2f})"
        lines.append(
            f"{o['mode']:<20}{100 * o['top1']:7.1f}%{100 * o['near']:7.1f}%{100 * o['regret_p99']:11.3f}%"
            f"{fw:>22}"
        )
    return lines


def default_backend(path: Union[str, Path]) -> str:
    """ONNX Runtime for the file's precision (``ort-fp32`` / ``ort-int8``); ``torch`` for a checkpoint."""
    from ..runtime.backends import model_precision

    if Path(path).suffix.lower() == ".pt":
        return "torch"
    return "ort-int8" if model_precision(path) == "int8-qdq" else "ort-fp32"


class Side:
    """One model on one backend of the runtime's table."""

    def __init__(
        self, path: Union[str, Path], backend: Optional[str] = None, threads: Optional[int] = None
    ) -> None:
        from ..runtime.backends import open_backend

        self.path = Path(path)
        self.backend_name = backend or default_backend(path)
        self.backend, self.spec, self.info = open_backend(self.backend_name, self.path, threads)

    @classmethod
    def of(cls, backend: Any, path: Union[str, Path], spec: ModelSpec, info: Dict[str, Any]) -> Side:
        """A Side on a backend opened elsewhere (e.g. an INT8 file's float twin, by open_twin)."""
        side = cls.__new__(cls)
        side.path, side.backend_name, side.backend, side.spec, side.info = (
            Path(path),
            backend.name,
            backend,
            spec,
            info,
        )
        return side

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        from ..runtime.backends.base import q_maps

        return q_maps(self.backend, batch)

    def close(self) -> None:
        self.backend.close()


def same_contract(a: Side, b: Side) -> None:
    diff = [k for k in CONTRACT if getattr(a.spec, k) != getattr(b.spec, k)]
    if diff:
        raise EdgeqError(
            f"'{a.path}' and '{b.path}' differ in "
            f"{', '.join(f'{k} ({getattr(a.spec, k)} vs {getattr(b.spec, k)})' for k in diff)}; compare "
            "models that take the same heightmaps"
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
        near=tuple(key_a[:2]) == tuple(key_b[:2])
        and float(np.hypot(key_a[2] - key_b[2], key_a[3] - key_b[3])) <= NEAR_PX,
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


def state_stats(
    post: Postprocessor, coarse_a: np.ndarray, key_a: Key, coarse_b: np.ndarray, key_b: Key
) -> StateStats:
    """:func:`decision_stats` from coarse maps ``(2, K, o, o)``, upsampled by the runtime's ``full_q``."""
    return decision_stats(
        post.full_q(coarse_a), post.full_q(coarse_b), key_a, key_b, decision_radius(post.spec)
    )


@dataclass(frozen=True)
class ModesPlan:
    """The refine modes :meth:`Reference.modes` judges an INT8 file in.

    ``fixed``: the k's of the ``rotations k=N`` rows. ``bound`` / ``cap``: the rotation rule to
    judge, ``cells_rule`` = (bound, cap) the cells rule (an INT8 file's own); None: each half judged
    with the rule fitted on the other half at ``coverage`` (cross-fitting). ``cells``: the cells
    graph that is deployed, which runs the cells row: a ``(path, geometry)`` pair (the graph
    calibrate is about to put beside the INT8 file, :class:`~edgeq.quant.fidelity_cells.GraphCells`)
    or an object with ``decide(mode, batch, net_int8, depth, twin_net)`` (the file's own Refiner,
    :class:`~edgeq.quant.fidelity_cells.FileRefiner`); None: no cells row. ``twin``: the float twin
    when it is not A (a :class:`Side`), whose full pass the whole rotations take; None: A's own maps.
    """

    fixed: Tuple[int, ...] = (1, 2, 4)
    bound: Optional[float] = None
    cap: Optional[int] = None
    cells_rule: Optional[Tuple[float, int]] = None
    coverage: float = DEFAULT_COVERAGE
    cells: Any = None
    twin: Any = None
    proposer: str = "int8"  # what B is: an INT8 copy of A, or a draft (the rows' labels say which)


class Reference:
    """Model A's decisions on a fixed list of heightmaps, computed once, to compare many B's against."""

    def __init__(
        self,
        side: Side,
        source: Any,
        indices: Sequence[int],
        progress: bool = False,
        cache_dir: Union[None, str, Path, bool] = None,
    ) -> None:
        """A's outputs come from the rollout that made the states when it kept them, else from
        the reference cache (:mod:`edgeq.quant.reference_cache`; ``cache_dir`` None: the
        ``policy-states`` folder beside A, False: no cache), else they are computed (and cached)."""
        from ..progress import note, progress_bar
        from . import reference_cache

        self.side, self.source, self.indices = side, source, [int(i) for i in indices]
        self.spec: ModelSpec = side.spec
        self.pre, self.post = Preprocessor(self.spec), Postprocessor(self.spec)
        self.decisions: List[Tuple[np.ndarray, Key]] = []
        self.nets: List[np.ndarray] = []  # A's network output per heightmap (the float twin's maps)
        #: where A's outputs came from: "rollout", the cache file, or "" (computed by this Reference)
        self.reused = ""
        n, label = len(self.indices), f"reference decisions ({side.backend_name})"
        K, o = self.spec.num_rotations, self.spec.output_size
        nets = reference_cache.outputs_of(source, self.indices, side.path, side.backend_name)
        key = path = None
        if nets is not None:
            self.reused = "rollout"
        elif cache_dir is not False:
            digest = reference_cache.states_digest(source, self.indices, self.spec.heightmap_size)
            key = reference_cache.reference_key(side.path, side.backend_name, self.spec, digest)
            path = reference_cache.cache_path(side.path, key, None if cache_dir is None else cache_dir)
            nets = reference_cache.load(path, key, n, (K, 2, o, o))
            self.reused = str(path) if nets is not None else ""
        if nets is not None:
            if progress:
                where = "the rollout that made the states" if self.reused == "rollout" else f"cache {path}"
                note(f"{label}: {n} from {where}, not computed again")
            for j, i in enumerate(self.indices):
                act, coarse = self.post.decide(nets[j], self._depth(i))
                self.decisions.append((coarse, act.key()))
                self.nets.append(np.asarray(nets[j], dtype=np.float32))
            return
        with progress_bar(label, n, progress) as advance:
            for i in self.indices:
                color, depth = self.source.check(i, self.spec.heightmap_size)
                net = np.asarray(side(self.pre(color, depth)), dtype=np.float32)
                act, coarse = self.post.decide(net, depth)
                self.decisions.append((coarse, act.key()))
                self.nets.append(net)
                advance(1)
        if path is not None and key is not None and self.nets:
            reference_cache.save(path, key, np.stack(self.nets))

    def _batch(self, i: int) -> np.ndarray:
        color, depth = self.source.check(i, self.spec.heightmap_size)
        return self.pre(color, depth)

    def _depth(self, i: int) -> np.ndarray:
        return self.source.check(i, self.spec.heightmap_size)[1]

    def _decide(self, side: Any, i: int) -> Tuple[Action, np.ndarray]:
        color, depth = self.source.check(i, self.spec.heightmap_size)
        return self.post.decide(side(self.pre(color, depth)), depth)

    def modes(
        self, b: Any, label: str, backend_b: str = "", plan: ModesPlan = ModesPlan(), progress: bool = False
    ) -> Tuple[Dict[str, FidelityReport], List[Dict[str, Any]]]:
        """Fidelity of INT8 model ``b`` in every refine mode of ``plan``, from one pass of ``b`` per
        heightmap: plain (``int8``), ``rotations k=N`` for the ``fixed`` k's, ``rotations adaptive``,
        ``cells`` (when the plan names the deployed cells graph) and the ``fp32 twin`` alone; and
        what each heightmap's float-best action measures against the INT8 maps (``gap``/``rank``:
        its rotation's, ``pixel_gap``: its pixel's), from which the stored bounds are taken."""
        cells = plan.cells
        if isinstance(cells, tuple):  # the graph about to be deployed: run it, closed when done
            from .fidelity_cells import GraphCells

            cells = GraphCells(plan.cells[0], plan.cells[1], self.post)
        try:
            return self._modes(b, label, backend_b, dataclasses.replace(plan, cells=cells), progress)
        finally:
            if cells is not plan.cells:
                cells.close()

    def _modes(
        self, b: Any, label: str, backend_b: str, plan: ModesPlan, progress: bool
    ) -> Tuple[Dict[str, FidelityReport], List[Dict[str, Any]]]:
        from ..progress import progress_bar
        from ..runtime.refine import (
            FloatSide,
            Mode,
            StepInput,
            bound_from_gaps,
            cap_from_ranks,
            gap_and_rank,
            pixel_gap,
            refined_step,
        )

        n, by = len(self.indices), plan.proposer
        plain, cells_label = Mode("plain", proposer=by).label, Mode("cells", 0, 0.0, 1, by).label
        nets8: List[np.ndarray] = []
        with progress_bar(
            f"{'draft' if by == 'draft' else 'INT8'} decisions ({label})", n, progress
        ) as advance:
            for i in self.indices:
                nets8.append(np.asarray(b(self._batch(i)), dtype=np.float32))
                advance(1)
        measured: List[Dict[str, Any]] = []
        for n8, (_, key) in zip(nets8, self.decisions):
            c8 = self.post.unrotate(n8)
            g, r = gap_and_rank(self.post, c8, key[1])
            measured.append({"gap": g, "rank": r, "pixel_gap": pixel_gap(self.post, c8, key)})
        gaps = [m["gap"] for m in measured]
        ranks = [m["rank"] for m in measured]
        pgaps = [m["pixel_gap"] for m in measured]
        K = self.spec.num_rotations
        bound, cap, coverage, cells_rule = plan.bound, plan.cap, plan.coverage, plan.cells_rule

        def cells_mode(bound: float, cap: int) -> Any:
            return Mode("cells", bound=bound, cap=cap, proposer=by)

        def rotations(k: int, bound: Optional[float] = None) -> Any:
            return Mode("rotations", k=k, bound=bound, proposer=by)

        def halves(make: Any) -> List[Any]:
            odd, even = make(1), make(0)
            return [odd if j % 2 == 0 else even for j in range(n)]

        policies: List[Tuple[str, Any]] = [(plain, None)]
        policies += [(rotations(k).label, [rotations(k)] * n) for k in plan.fixed]
        adaptive = rotations(1, 0.0).label
        if bound is not None:
            policies.append((adaptive, [rotations(int(cap or K), float(bound))] * n))
        elif n >= 2:
            policies.append(
                (
                    adaptive,
                    halves(
                        lambda h: rotations(
                            cap_from_ranks(ranks[h::2], K, coverage), bound_from_gaps(gaps[h::2], coverage)
                        )
                    ),
                )
            )
        if plan.cells is not None:
            if cells_rule is not None:
                policies.append((cells_label, [cells_mode(float(cells_rule[0]), int(cells_rule[1]))] * n))
            elif n >= 2:
                policies.append(
                    (
                        cells_label,
                        halves(lambda h: cells_mode(*fit_cells_rule(pgaps[h::2], ranks[h::2], K, coverage))),
                    )
                )
        twin, twin_nets = plan.twin, None
        if twin is not None:
            with progress_bar(f"float twin ({twin.backend_name})", n, progress) as advance:
                twin_nets = []
                for i in self.indices:
                    twin_nets.append(np.asarray(twin(self._batch(i)), dtype=np.float32))
                    advance(1)
        reports: Dict[str, FidelityReport] = {}
        # one line at most every progress interval: the modes are judged per state (the cells row runs
        # the cells graph on the blocks each state needs)
        with progress_bar(
            f"judging {len(policies)} modes ({label})", n * len(policies), progress
        ) as advance_modes:
            for mode, per_state in policies:
                stats: List[StateStats] = []
                for j, i in enumerate(self.indices):
                    coarse_a, key_a = self.decisions[j]
                    depth = self._depth(i)
                    touched, work = 0, 0.0
                    if per_state is None:
                        act_b, coarse_b = self.post.decide(nets8[j], depth)
                    else:
                        net_a = self.nets[j] if twin_nets is None else twin_nets[j]
                        if mode == cells_label:  # the deployed cells graph, as a Runtime runs it
                            act_b, coarse_b, rec = plan.cells.decide(
                                per_state[j], self._batch(i), nets8[j], depth, net_a
                            )
                        else:
                            act_b, coarse_b, rec = refined_step(
                                self.post,
                                per_state[j],
                                StepInput(nets8[j], depth, None),
                                FloatSide(lambda sel, _n=net_a: _n[sel]),
                            )
                        touched, work = len(rec.rotations), rec.float_work
                    s = state_stats(self.post, coarse_a, key_a, coarse_b, act_b.key())
                    stats.append(dataclasses.replace(s, rescored=touched, gap=gaps[j], float_work=work))
                    advance_modes(1)
                reports[mode] = self.summarize(stats, label, backend_b, mode)
        if twin_nets is None:  # the twin is A: its decisions are A's own, at a full float pass
            stats = [
                dataclasses.replace(state_stats(self.post, c, k, c, k), rescored=K, float_work=float(K))
                for c, k in self.decisions
            ]
            reports["fp32 twin"] = self.summarize(
                stats, str(self.side.path), self.side.backend_name, "fp32 twin"
            )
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
        return self.summarize(stats, label, backend_b)

    def summarize(
        self, stats: List[StateStats], b: str, backend_b: str = "", mode: str = "int8"
    ) -> FidelityReport:
        """Aggregate per-heightmap figures of ``b`` (on ``backend_b``, in refine ``mode``) against A
        into a :class:`FidelityReport`."""
        if not stats:
            raise EdgeqError("no heightmaps to compare")
        from ..runtime.cpu import cpu_label

        n = len(stats)
        r = np.asarray([s.regret for s in stats])
        top1 = np.asarray([s.top1 for s in stats])
        near = np.asarray([s.near for s in stats])
        margins = np.asarray([s.margin for s in stats])
        return FidelityReport(
            a=str(self.side.path),
            b=b,
            source=self.source.description,
            images=n,
            top1=float(top1.mean()),
            near=float(near.mean()),
            same_primitive=float(np.mean([s.same_primitive for s in stats])),
            same_rotation=float(np.mean([s.same_rotation for s in stats])),
            regret_mean=float(r.mean()),
            regret_p95=float(np.percentile(r, 95)),
            regret_p99=float(np.percentile(r, 99)),
            regret_max=float(r.max()),
            q_abs_max=max(s.abs_max for s in stats),
            q_abs_mean=sum(s.abs_sum for s in stats) / sum(s.cells for s in stats),
            q_rel_mean=float(np.mean([s.rel_mean for s in stats])),
            margin_median=float(np.median(margins)),
            top1_ci=wilson(int(top1.sum()), n),
            near_ci=wilson(int(near.sum()), n),
            regret_p99_ci=bootstrap_ci(r, lambda x: float(np.percentile(x, 99))),
            by_margin=margin_table(margins, top1, near, r, MARGIN_BINS),
            backend_a=self.side.backend_name,
            backend_b=backend_b,
            mode=mode,
            rescored_mean=float(np.mean([s.rescored for s in stats])),
            rescored_max=int(max(s.rescored for s in stats)),
            float_work_mean=float(np.mean([s.float_work for s in stats])),
            float_work_max=float(max(s.float_work for s in stats)),
            cpu=cpu_label(),
        )


@dataclass(frozen=True)
class CompareOptions:
    """What :func:`compare` does (``edgeq compare``'s options)."""

    images: int = 100  # held-out heightmaps to compare on
    #: where they come from: "sim", "synth" / None, a policy-state .npz, a folder or a
    #: HeightmapSource (:func:`resolve_states`)
    data: Any = None
    seed: int = 0  # seed of the draw / of the held-out rollouts
    backend_a: Optional[str] = None  # None: :func:`default_backend`
    backend_b: Optional[str] = None
    #: for an INT8 B that names its float twin, the mode the headline figures are of (``auto``: the
    #: file's default, as ``Runtime`` runs it; ``0``: plain INT8; ``k``: the k best rotations)
    refine: Union[str, int] = "auto"
    #: where "sim" keeps its policy states (None: the ``policy-states`` folder beside A)
    cache_dir: Optional[Union[str, Path]] = None


def resolve_states(
    options: CompareOptions, model_a: Union[str, Path], spec: ModelSpec, progress: bool
) -> Any:
    """Held-out heightmaps of ``options.data``: ``"sim"`` = policy states of A (A on its default
    backend) from the compare scene set of ``options.seed`` (``seed + COMPARE_OFFSET``, at most
    ``HELDOUT_PER_SCENE`` per scene: never the states calibrate fits a refine bound on), with A's
    outputs kept by the rollout (the reference); ``"synth"`` / None = ``options.images`` synthetic
    tabletops (seed ``seed + 1000``), a policy-state ``.npz``, a folder, or a HeightmapSource."""
    from ..data import HeightmapSource, SynthSource, open_source

    data, n_images, seed = options.data, options.images, options.seed
    if isinstance(data, HeightmapSource):
        return data
    if data is None or str(data) == "synth":
        return SynthSource(n_images, seed + 1000, spec.heightmap_size, spec.resolution, spec.workspace)
    from ..data.policy_states import (
        COMPARE_OFFSET,
        HELDOUT_PER_SCENE,
        RolloutOptions,
        executed_states,
        load_cache,
        scene_states,
    )

    if str(data) == "sim":
        opts = RolloutOptions(backend=default_backend(model_a))
        return scene_states(
            model_a,
            n_images,
            seed + COMPARE_OFFSET,
            HELDOUT_PER_SCENE,
            opts,
            options.cache_dir,
            progress,
            keep_outputs=True,
        )
    if Path(data).suffix == ".npz" and Path(data).is_file():
        states = load_cache(Path(data))
        if states is None:
            raise EdgeqError(f"'{data}' is not a policy-state file")
        return states
    return executed_states(open_source(data))


def compare(
    a_path: Union[str, Path],
    b_path: Union[str, Path],
    options: CompareOptions = CompareOptions(),
    progress: bool = False,
) -> FidelityReport:
    """Decision fidelity of model B against reference A on ``options.images`` heightmaps drawn with
    ``options.seed`` (:class:`CompareOptions`). For an INT8 B that names its float twin the report
    is of the mode ``options.refine`` asks for, and also lists plain, k = 1, 2, 4 and adaptive with
    the file's bound."""
    n_images = options.images
    if not isinstance(n_images, int) or n_images < 1:
        raise EdgeqError(f"images={n_images!r} must be a whole number >= 1", params=("images",))
    a = Side(a_path, options.backend_a)
    b = Side(b_path, options.backend_b)
    try:
        same_contract(a, b)
        states = resolve_states(options, a_path, a.spec, progress)
        indices = states.draw(n_images, options.seed) if len(states) != n_images else list(range(n_images))
        from ..data.checks import check_heightmaps  # Runtime.step's checks, before any work

        check_heightmaps(states, indices, a.spec, progress)
        states = _with_bound_note(states, indices, b.info)
        ref = Reference(a, states, indices, progress)
        from ..runtime.refine import file_request, parse_request

        request = parse_request(options.refine, a.spec.num_rotations)
        mode, entry, _ = file_request(b.info, b.path.name, request, a.spec.num_rotations)
        if entry is None or mode.kind == "plain":
            return ref.against(b, str(b.path), b.backend_name, progress)
        return _refined_report(ref, a, b, entry, mode, progress)
    finally:
        a.close()
        b.close()


def _with_bound_note(states: Any, indices: Sequence[int], info_b: Dict[str, Any]) -> Any:
    """``states`` whose description (what every fidelity table of them prints) also says whether
    B's refine bound was fitted on them (:func:`edgeq.quant.reference_cache.bound_note`)."""
    if not isinstance(info_b.get("refine"), dict):
        return states
    from .reference_cache import bound_note, state_set

    note = bound_note(info_b, state_set(states, indices))
    try:
        states.description = f"{states.description}; {note}"
    except AttributeError:  # a source whose description cannot be set: left as it is
        pass
    return states


def _refined_report(
    ref: Reference, a: Side, b: Side, entry: Any, mode: Any, progress: bool
) -> FidelityReport:
    """The headline report of B's refine ``mode`` (a :class:`edgeq.runtime.refine.Mode`), with
    the other modes' summaries attached. B's file set is opened by its own Refiner, as a
    ``Runtime`` opens it (its checks, its cells graph: the cells row runs it); whole rotations take
    B's own twin's pass (A's own maps when A is that twin)."""
    from ..fileio import file_sha256
    from ..runtime.refine import Mode
    from .fidelity_cells import FileRefiner

    files = FileRefiner(b.path, b.spec, b.info, b.backend_name, entry.cells is not None)
    try:
        twin = None
        if file_sha256(a.path) != entry.float_sha256:  # judge B's own twin, not A
            twin = Side.of(files.twin, b.path.parent / entry.float_model, b.spec, {"precision": "fp32"})
        fixed = sorted(
            {1, 2, 4, mode.k if mode.kind == "rotations" and not mode.adaptive else entry.default_k}
        )
        plan = ModesPlan(
            fixed=tuple(fixed),
            bound=entry.bound,
            cap=entry.max_rotations,
            cells_rule=(entry.cells.bound, entry.cells.cap) if entry.cells is not None else None,
            cells=files if entry.cells is not None else None,
            twin=twin,
            proposer="draft" if entry.draft else "int8",
        )
        reports, _ = ref.modes(b, str(b.path), b.backend_name, plan, progress)
    finally:
        files.close()
    main = mode.label if mode.label in reports else Mode("plain", proposer=plan.proposer).label
    head = reports[main]
    return dataclasses.replace(head, others=[r.summary() for m, r in reports.items() if m != main])
