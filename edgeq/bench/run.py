"""Time full decision steps (heightmap in, action out) per backend, interleaved, on realistic heightmaps.

Each entry is a backend, optionally with options and its own zoo model
(``openvino:pin=1``, ``vpg-loop@vpg``). The steps of a run, each a function below:

1. ``prepare_entries``: the file each backend runs (:mod:`edgeq.bench.prepare`), an
   ``edgeq.Runtime`` on it, one first step that tells slow backends (> ``slow_s``) from fast ones;
2. ``warm_up`` the fast ones;
3. ``measure_rounds``: ``rounds`` rounds, in each every fast backend takes ``per_round`` steps
   (A B C A B C ..., the order rotated each round), a slow one a single step until it has
   ``steps_slow``; with ``--load N`` each round is run twice, quiet and with N CPU-bound
   competitors (:mod:`edgeq.bench.load`), so both phases see the same ambient load (slow
   backends run in the quiet phase only);
4. ``summarise``: per backend median / p90 / p99 / min / IQR, CPU ms per step, the ratio to the
   reference row per round (with its spread), slowdown under load per round, decision agreement
   with the reference row (rows of another architecture: none);
5. the verdict (:mod:`edgeq.bench.verdict`): which file and backend to deploy here, and why.

The reference is ONE row, the first backend given (``--peers``: torch fp32, what a user writes
without edgeq): ``x ref`` and ``agree`` of every row are against it. Before the timed steps, when
they will take over a minute, ``log`` gets an estimate of their duration
(:mod:`edgeq.bench.estimate`).

The repeat rule is off so every backend sees the same decisions to make.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple, Union

import numpy as np

from ..errors import EdgeqError
from ..runtime.backends import backend_info
from ..runtime.cpu import int8_class, isa_info
from .estimate import LONG_S, probe
from .load import Competitors
from .options import BenchOptions, entry_options
from .prepare import FP32, ModelFiles, auto_backend
from .stats import Summary, load_now, load_verdict, machine_info, ratio_spread

Progress = Callable[[str, int, int], None]  # (what, done, total)
Log = Callable[[str], None]
Scene = Tuple[np.ndarray, np.ndarray]


@dataclass
class BenchRow:
    """The figures of one backend (milliseconds per full step unless named otherwise)."""

    entry: str
    backend: str
    describe: str
    model: str
    arch: str
    file: str
    file_mb: float
    precision: str
    steps: int
    median_ms: float
    p90_ms: float
    p99_ms: float
    min_ms: float
    iqr_ms: float
    tail: float  # p99 / p50
    hz: float
    cpu_ms: float  # median CPU time of the process per step (all its threads)
    inference_ms: float
    outside_ms: float  # step time minus network time (preprocess + postprocess + checks)
    inference_share: float
    step_per_network: float  # median step / median network time
    macs_per_step: Optional[int]
    gmacs_per_s: Optional[float]  # over the network time
    step_gmacs_per_s: Optional[float]  # over the whole step
    ratio: Dict[str, float]  # this row's median / the reference's, per round: spread
    ratio_to: Optional[str]
    loaded: Optional[Dict[str, Any]]  # under --load: median, p99, tail, slowdown spread
    agreement: Optional[float]  # same action as the reference row, share of the heightmaps
    agreement_with: Optional[str]
    options: Dict[str, Any] = field(default_factory=dict)
    actions: List[List[int]] = field(default_factory=list, repr=False)
    #: the float re-scoring stage of a refined INT8 row (edgeq.runtime.refine): its mode, the
    #: median float-pass ms, its share of the step, rotations re-scored per step (mean, max)
    refine: Optional[Dict[str, Any]] = None
    steps_requested: Optional[int] = None  # --steps; fewer timed (steps < this) only by the slow rule
    slow: bool = False  # first step > slow_s: timed --steps-slow steps in the quiet phase only
    reference: bool = False  # the one reference row of x ref and agree (the first backend given)
    draft: bool = False  # the row's file is a policy's draft: it decides for the policy only refined


@dataclass
class BenchReport:
    rows: List[BenchRow]
    settings: Dict[str, Any]
    machine: Dict[str, Any]
    extra: Dict[str, Any] = field(default_factory=dict)  # peers: int8 peak, headline ratios

    @property
    def warning(self) -> Optional[str]:
        return load_verdict(self.machine, int(self.settings.get("load") or 0))

    def to_dict(self) -> Dict[str, Any]:
        return {
            "settings": self.settings,
            "machine": self.machine,
            "warning": self.warning,
            "rows": [asdict(r) for r in self.rows],
            **self.extra,
        }


@dataclass
class Entry:
    """One backend being measured: its runtime and the samples taken so far."""

    name: str
    source: str
    options: Dict[str, Any]
    label: str
    path: Path
    runtime: Any
    slow: bool = False
    first_s: float = 0.0  # the first step's wall time, seconds
    next_scene: int = 0
    samples: Dict[str, List[Tuple[int, float, float, float]]] = field(
        default_factory=lambda: {"quiet": [], "loaded": []}
    )
    actions: Dict[int, Tuple[int, int, int, int]] = field(default_factory=dict)
    refined: Dict[str, List[Tuple[float, int]]] = field(default_factory=lambda: {"quiet": [], "loaded": []})

    def step(self, scenes: List[Scene], phase: str, rnd: int) -> None:
        """One timed step: (round, total ms, inference ms, CPU ms) into ``samples[phase]``."""
        j = self.next_scene % len(scenes)
        self.next_scene += 1
        c0 = time.process_time()
        action = self.runtime.step(*scenes[j], previous=None)
        cpu = (time.process_time() - c0) * 1000.0
        self.actions.setdefault(j, action.key())
        total, inf = self.runtime.timings("total")[-1], self.runtime.timings("inference")[-1]
        self.samples[phase].append((rnd, total, inf, cpu))
        rec = getattr(self.runtime, "last_refined", None)
        if action.rescored and rec is not None:  # a refined INT8 step: float-stage ms and float work
            self.refined[phase].append((self.runtime.timings("refine")[-1], float(rec.float_work)))


def parse_entries(backends: Union[str, List[str]], default_source: str) -> List[Tuple[str, str]]:
    """``"vpg-loop@vpg,torch,ort-int8"`` -> [(backend, model source)], names checked."""
    return [(name, src) for name, src, _ in parse_entries_full(backends, default_source)]


def parse_entries_full(
    backends: Union[str, List[str]], default_source: str
) -> List[Tuple[str, str, Dict[str, Any]]]:
    """``"openvino:pin=1,vpg-loop@vpg"`` -> [(backend, model source, options)], names checked."""
    items = backends.split(",") if isinstance(backends, str) else list(backends)
    out: List[Tuple[str, str, Dict[str, Any]]] = []
    for raw in (x.strip() for x in items):
        if not raw:
            continue
        head, _, source = raw.partition("@")
        name, _, opts = head.partition(":")
        name = name.strip().lower()
        if name != "auto":  # auto: the default Runtime's own choice
            name = backend_info(name).name  # unknown -> did-you-mean
        out.append((name, source.strip() or default_source, entry_options(name, opts)))
    if not out:
        raise EdgeqError("give at least one backend, e.g. backends=ort-fp32,ort-int8", params=("backends",))
    return out


def _entry_label(name: str, src: str, options: Dict[str, Any], default_source: str) -> str:
    opts = "".join(f":{k}={v}" for k, v in options.items())
    return f"{name}{opts}" + (f"@{src}" if src != default_source else "")


def _build_runtime(name: str, path: Path, threads: Optional[int], options: Dict[str, Any]) -> Any:
    from ..runtime.runtime import Runtime

    opts = dict(options)
    threads = opts.pop("threads", threads)  # an entry's own threads (ort-int8:threads=2) over --threads
    return Runtime(path, backend=name, threads=threads, **opts)


def prepare_entries(
    entries: List[Tuple[str, str, Dict[str, Any]]],
    options: BenchOptions,
    scenes: List[Scene],
    progress: bool,
    log: Optional[Log],
) -> Tuple[List[Entry], Dict[str, ModelFiles]]:
    """Files, runtimes and one first step per entry (the first step decides slow or fast), as the
    checked ``options`` say (their ``source``, ``slow_s``, ``threads``, ``seed``, ``cache`` and
    ``quantize``).

    ``options.refine_rows`` (e.g. ``("0", "twin", "4")``): an entry whose INT8 file names its float
    twin and that sets no ``refine`` option is also timed with each of these (plain INT8, the fp32
    twin alone, fixed k ...), beside its default (refined) row."""
    default_source, threads = options.source, options.threads
    refine_rows = tuple(options.refine_rows or ())
    files: Dict[str, ModelFiles] = {}
    out: List[Entry] = []
    todo = list(entries)
    while todo:
        name, src, backend_options = todo.pop(0)
        if src not in files:
            files[src] = ModelFiles(
                src, seed=options.seed, cache_dir=options.cache, progress=progress, quantize=options.quantize
            )
        if name == "auto":  # the file as given, or the kind of the backend auto picks for an arch
            # a model file (an engine too) runs as given; for a zoo arch, what auto picks for fp32
            arch = getattr(files[src], "arch", None)
            kind = files[src].source_kind or (
                files[src].kind_for(backend_info(auto_backend(None, arch, threads))) if arch else FP32
            )
        else:
            kind = files[src].kind_for(backend_info(name))
        if log:
            log(f"{name}: preparing {kind} model of {files[src].label}")
        path = files[src].get(kind)
        rt = _build_runtime(name, path, threads, backend_options)
        if refine_rows and "refine" not in backend_options and rt.refine_mode.refines:
            todo[0:0] = [(name, src, {**backend_options, "refine": v}) for v in refine_rows]
        label = _entry_label(name, src, backend_options, default_source)
        if name == "auto":  # say what the default Runtime runs here
            label += f" ({rt.backend.name}, {rt.refine_mode.label})"
        e = Entry(name, src, backend_options, label, path, rt)
        if log:
            log(f"{e.label}: first step ({rt.describe()})")
        t0 = time.perf_counter()
        e.actions[0] = rt.step(*scenes[0], previous=None).key()
        e.next_scene = 1
        e.first_s = time.perf_counter() - t0
        e.slow = e.first_s > options.slow_s
        if e.slow:  # no warm-up to spare: the first step is a timed one
            total, inf = rt.timings("total")[-1], rt.timings("inference")[-1]
            e.samples["quiet"].append((0, total, inf, float("nan")))
        out.append(e)
    return out, files


def warm_up(
    entries: List[Entry], scenes: List[Scene], warmup: int, progress: Optional[Progress], done: int = 1
) -> None:
    """Untimed steps of the fast entries (``done`` of the ``warmup`` were taken already)."""
    for e in entries:
        if e.slow:
            continue
        left = max(0, warmup - done)
        for i in range(left):
            e.runtime.step(*scenes[(e.next_scene + done - 1 + i) % len(scenes)], previous=None)
            if progress:
                progress(f"warm {e.label}", i + 1, left)
        e.runtime.reset_stats()


def measure_rounds(
    entries: List[Entry],
    scenes: List[Scene],
    options: BenchOptions,
    competitors: Optional[Competitors],
    progress: Optional[Progress],
) -> int:
    """Interleaved rounds (order rotated per round) until each fast entry has ``options.steps``
    steps per phase, ``options.per_round`` per round (a slow one ``options.steps_slow``, quiet only);
    under --load a quiet then a loaded phase per round. Returns the number of rounds."""
    steps, per_round, steps_slow = options.steps, options.per_round, options.steps_slow
    rounds = max(1, -(-steps // per_round))
    phases = ["quiet"] + (["loaded"] if competitors is not None and competitors.n else [])
    total = rounds * len(phases)
    done = 0
    for rnd in range(rounds):
        shift = rnd % len(entries)
        order = entries[shift:] + entries[:shift]
        for phase in phases:
            if competitors is not None:
                competitors.resume() if phase == "loaded" else competitors.pause()
            for e in order:
                if e.slow:  # seconds a step: quiet steps only, a loaded one would say little
                    if phase == "quiet" and len(e.samples[phase]) < steps_slow:
                        e.step(scenes, phase, rnd)
                    continue
                for _ in range(min(per_round, steps - len(e.samples[phase]))):
                    e.step(scenes, phase, rnd)
            done += 1
            if progress:
                progress("rounds", done, total)
    if competitors is not None:
        competitors.pause()
    return rounds


def _round_medians(samples: List[Tuple[int, float, float, float]]) -> Dict[int, float]:
    by: Dict[int, List[float]] = {}
    for rnd, total, _, _ in samples:
        by.setdefault(rnd, []).append(total)
    return {r: float(np.median(v)) for r, v in by.items()}


def _per_round_ratio(a: Dict[int, float], b: Dict[int, float]) -> List[float]:
    return [a[r] / b[r] for r in sorted(a) if r in b and b[r] > 0]


def _macs_per_step(spec: Any, info: Dict[str, Any]) -> Optional[int]:
    per_image = info.get("macs_per_image")
    if per_image is None:
        try:
            from ..models import model_info

            per_image = model_info(spec.arch).exact_macs
        except (EdgeqError, ImportError):
            return None
    return int(per_image) * spec.num_rotations


def _loaded_figures(e: Entry, quiet: Summary) -> Optional[Dict[str, Any]]:
    if not e.samples["loaded"]:
        return None
    s = Summary.of([t for _, t, _, _ in e.samples["loaded"]])
    slow = _per_round_ratio(_round_medians(e.samples["loaded"]), _round_medians(e.samples["quiet"]))
    return {
        "steps": s.n,
        "median_ms": s.median,
        "p90_ms": s.p90,
        "p99_ms": s.p99,
        "min_ms": s.min,
        "iqr_ms": s.iqr,
        "tail": s.tail,
        "slowdown": ratio_spread(slow) if slow else {"n": 1, "median": s.median / quiet.median},
    }


def summarise(e: Entry, files: ModelFiles, reference: Optional[Entry]) -> BenchRow:
    """The row of one entry: robust step statistics, ratios per round (to ``reference``), load
    figures (agreement: :func:`_rows`, against the reference row)."""
    rt, q = e.runtime, e.samples["quiet"]
    tot = np.array([t for _, t, _, _ in q])
    inf = np.array([i for _, _, i, _ in q])
    cpu = [c for _, _, _, c in q if np.isfinite(c)]
    s = Summary.of(tot)
    med_inf = float(np.median(inf))
    macs = _macs_per_step(rt.spec, rt.file_info)
    ratio: Dict[str, float] = {}
    if reference is not None:
        ratio = ratio_spread(_per_round_ratio(_round_medians(q), _round_medians(reference.samples["quiet"])))
    n_scenes = max(e.actions) + 1 if e.actions else 0
    return BenchRow(
        entry=e.label,
        backend=e.name,
        describe=rt.backend.describe(),
        model=files.label,
        arch=rt.spec.arch,
        file=str(e.path),
        file_mb=Path(e.path).stat().st_size / 1e6,
        precision="bf16" if e.name == "torch-bf16" else str(rt.file_info.get("precision", "fp32")),
        steps=s.n,
        median_ms=s.median,
        p90_ms=s.p90,
        p99_ms=s.p99,
        min_ms=s.min,
        iqr_ms=s.iqr,
        tail=s.tail,
        hz=1000.0 / s.median,
        cpu_ms=float(np.median(cpu)) if cpu else float("nan"),
        inference_ms=med_inf,
        outside_ms=float(np.median(tot - inf)),
        inference_share=float(np.median(inf / tot)),
        step_per_network=s.median / med_inf if med_inf > 0 else float("nan"),
        macs_per_step=macs,
        gmacs_per_s=macs / (med_inf / 1000.0) / 1e9 if macs else None,
        step_gmacs_per_s=macs / (s.median / 1000.0) / 1e9 if macs else None,
        ratio=ratio,
        ratio_to=reference.label if reference is not None else None,
        loaded=_loaded_figures(e, s),
        agreement=None,
        agreement_with=None,
        options=dict(e.options),
        actions=[list(e.actions[j]) for j in range(n_scenes) if j in e.actions],
        refine=_refine_figures(e, s.median),
        draft=bool(rt.refiner.file.draft),
    )


def _refine_figures(e: Entry, median_ms: float) -> Optional[Dict[str, Any]]:
    """Mode, float-stage median ms and share of the step, float work per step (rotation-equivalents)."""
    r = e.refined["quiet"]
    mode = e.runtime.refine_mode
    if mode.kind == "twin":
        return {
            "mode": mode.label,
            "float_ms": median_ms,
            "float_share": 1.0,
            "float_work_mean": 16.0,
            "float_work_max": 16.0,
            "float_backend": e.runtime.refiner.twin.describe(),
            "note": e.runtime.path_note,
        }
    if not r or not mode.refines:
        return None
    ms = np.array([m for m, _ in r])
    w = np.array([n for _, n in r])
    out = dict(
        mode.to_dict(),
        mode=mode.label,
        float_ms=float(np.median(ms)),
        float_share=float(np.median(ms)) / median_ms,
        float_work_mean=float(w.mean()),
        float_work_max=float(w.max()),
        float_backend=e.runtime.refiner.describe(),
    )
    return out


def run_bench(
    backends: Union[str, List[str]],
    options: BenchOptions,
    progress: Optional[Progress] = None,
    log: Optional[Log] = None,
) -> BenchReport:
    """Benchmark full steps of each backend in interleaved rounds; see the module docstring.

    ``options``: what to time and how (:class:`BenchOptions`, checked here before any work)."""
    if not isinstance(options, BenchOptions):
        raise EdgeqError(f"options {options!r} is not accepted; expected a BenchOptions")
    options = options.check()
    n_load = int(options.load or 0)
    source = options.source
    entries = parse_entries_full(backends, source)
    from ..data.synth import synth_scenes

    heightmaps = synth_scenes(options.scenes, seed=options.seed)
    machine = machine_info(options.threads)
    machine.update(int8_class=int8_class(), int8=isa_info())  # the CPU's int8 path (edgeq.runtime.cpu)
    runs, files = prepare_entries(entries, options, heightmaps, progress is not None, log)
    try:
        plan = probe(runs, heightmaps, options, int(machine["threads"]), int(machine["usable_cores"]))
        if log and plan.seconds > LONG_S:
            log(plan.line())
        warm_up(runs, heightmaps, options.warmup, progress, done=2 if options.warmup >= 2 else 1)
        with Competitors(n_load) as comp:
            rounds = measure_rounds(runs, heightmaps, options, comp if n_load else None, progress)
        machine["load_end"] = load_now()
        rows = _rows(runs, files, options.steps)
        verdict = _verdict(runs, rows)
    finally:
        for e in runs:
            e.runtime.close()
    settings = {
        **options.settings(),
        "backends": [_entry_label(n, s, o, "") for n, s, o in entries],
        "rounds": rounds,
        "reference": rows[0].entry,
        "estimate": plan.to_dict(),
        "heightmaps": f"edgeq.data.synth seed {options.seed}, {options.scenes} scenes",
    }
    return BenchReport(rows, settings, machine, extra={"verdict": verdict} if verdict else {})


def _median(e: Entry) -> float:
    return float(np.median([t for _, t, _, _ in e.samples["quiet"]]))


def _rows(runs: List[Entry], files: Dict[str, ModelFiles], steps: int) -> List[BenchRow]:
    """One row per entry, against ONE reference: the first entry (ratios per round; a slow row or
    a slow reference: the ratio of medians; agreement on rows of the reference's architecture,
    whatever their file or precision: another architecture, e.g. VPG's net, decides otherwise)."""
    ref = runs[0]
    rows: List[BenchRow] = []
    for e in runs:
        per_round = not e.slow and not ref.slow
        row = summarise(e, files[e.source], ref if per_round else None)
        if not per_round:  # single steps in some rounds only
            row.ratio, row.ratio_to = {"n": 1, "median": row.median_ms / _median(ref)}, ref.label
        if e is not ref and _decider(e) == _decider(ref):  # an INT8 file of it, or its refined draft
            common = [j for j in e.actions if j in ref.actions]
            same = [ref.actions[j] == e.actions[j] for j in common]
            row.agreement = float(np.mean(same)) if common else None
            row.agreement_with = ref.label
        row.slow, row.steps_requested, row.reference = e.slow, steps, e is ref
        rows.append(row)
    return rows


def _decider(e: Entry) -> str:
    """The architecture whose decisions a row's steps are: a refined draft's are its policy's."""
    rt = e.runtime
    if rt.refiner.file.draft and rt.refine_mode.refines and rt.refiner.twin is not None:
        return str(rt.refiner.twin.spec.arch)
    return str(rt.spec.arch)


def _verdict(runs: List[Entry], rows: List[BenchRow]) -> Optional[Dict[str, Any]]:
    from .verdict import verdict

    return verdict(rows, [_round_medians(e.samples["quiet"]) for e in runs], rows[0])


def phase_progress() -> Tuple[Progress, Callable[[], None]]:
    """A progress callback that shows one bar per phase name (``warm ...``, ``rounds``), and its closer."""
    from ..progress import progress_bar

    state: Dict[str, Any] = {"name": None, "bar": None, "cm": None, "done": 0}

    def progress(name: str, done: int, total: int) -> None:
        if state["name"] != name:
            close()
            state["cm"] = progress_bar(f"{name:<14}", total)
            state["bar"], state["name"], state["done"] = state["cm"].__enter__(), name, 0
        state["bar"](done - state["done"])  # callers may report every n-th step
        state["done"] = done

    def close() -> None:
        if state["cm"] is not None:
            state["cm"].__exit__(None, None, None)
            state["cm"] = None

    return progress, close
