"""A study file (``edgeq sweep study.yaml``): which trials to train and what to do with each.

::

    name: small                      # default: the file's stem
    output: ../studies/small         # the study folder (default: studies/<name> beside the file)
    grid:                            # cartesian product over TrainConfig fields (arch, seed, ...)
      arch: [fcn-80-3l, fcn-160-4l]
      seed: [0, 1]
    trials:                          # and/or an explicit list; each entry is combined with the grid
      - {arch: fcn-80-5l, lr: 5.0e-5}
    train: {iterations: 300, target_network: false}   # TrainConfig fields shared by every trial
    evaluate: {scenarios: [edgeq, vpg], runs: 2}       # edgeq's 10 scenarios and/or VPG's 11 cases
    calibrate: {images: 100, heldout: 50}              # INT8 + policy-state fidelity, then evaluate INT8
    bench: {backend: [ort-fp32, ort-int8], steps: 20}  # optional
    resources: {cpus-per-trial: 1, max-failures: 2}

The file is read with ``yaml.safe_load`` and checked whole before anything runs: an unknown key,
a value of the wrong type, a TrainConfig value out of range or a missing input file is one
:class:`EdgeqError` naming the key (the CLI prints it and exits 2). Stage option names take
dashes or underscores. Every trial's TrainConfig is built here, so a bad grid value fails before
Ray starts; every value of a trial is checked here too (seeds ``0 .. 2**32 - 1``, integers within
:data:`MAX_INT`, finite numbers), so nothing is first refused inside a trial after Ray started.

Bounds: at most :data:`MAX_TRIALS` trials, counted from the grid's and the list's sizes before
anything is expanded (a 1000 x 1000 x 1000 grid is one line, not an out-of-memory kill). Why
10,000: every trial trains a network (minutes to hours) and Ray Tune holds every trial of a grid
in its driver and in each experiment checkpoint; the paper's study has a few dozen, so 10,000 is
far beyond any real study while keeping ``study.json`` (~1 KB a trial) near 10 MB, under the
report's read bound. The checks are linear in the number of trials. ``resources`` are bounded
here (``cpus-per-trial`` 1 .. :data:`MAX_CPUS`) and checked against the cluster's CPUs when Ray
has started (:mod:`edgeq.sweep.tuner`).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

from ..errors import EdgeqError
from ..fileio import PathLike
from ..recipe import KIND_TEXT, check_keys, read_mapping
from ..runtime.bounds import quote

#: Scenario sets a study evaluates on: edgeq's 10 scenarios, VPG's 11 test cases.
SCENARIO_SETS = ("edgeq", "vpg")
STAGES = ("train", "evaluate", "calibrate", "bench")

#: The options a study gives each stage of a trial (edgeq.sweep.trial passes them on; the other
#: fields of the stage's options object keep their defaults). Their kinds come from the options
#: classes, as a recipe's (:func:`edgeq.recipe.stage_schema`); beside them, the study's own keys.
STAGE_KEYS: Dict[str, Tuple[str, ...]] = {
    "evaluate": ("scenarios", "runs", "max-actions", "max-failures", "seed", "backend"),
    "calibrate": (
        "images",
        "heldout",
        "data",
        "method",
        "per-channel",
        "quantize-head",
        "activations",
        "target",
        "seed",
    ),
    "bench": ("backend", "steps", "warmup", "steps-slow", "seed"),
}
OWN_KEYS: Dict[str, Dict[str, str]] = {
    "evaluate": {"int8-backend": "str"},
    "resources": {"cpus-per-trial": "int", "max-failures": "int", "max-concurrent": "int"},
}


def stage_schema(stage: str) -> Dict[str, str]:
    """Accepted keys of a study's ``stage`` and their kinds (int, float, bool, str, list, input)."""
    from ..recipe import stage_schema as recipe_schema

    kinds = recipe_schema(stage) if stage in STAGE_KEYS else {}
    return {**{k: kinds[k] for k in STAGE_KEYS.get(stage, ())}, **OWN_KEYS.get(stage, {})}


TOP_LEVEL = {
    "name": "str",
    "output": "path",
    "grid": "grid",
    "trials": "trials",
    "train": "train",
    **{s: "stage" for s in ("evaluate", "calibrate", "bench", "resources")},
}
EVAL_BACKENDS = ("ort-fp32", "torch", "openvino")
MAX_TRIALS = 10_000  # module docstring: why
MAX_CPUS = 4096  # CPUs per trial (as --cpus)
MAX_FAILURES = 100  # retries per trial
MAX_INT = 10**12  # any other integer of a trial's TrainConfig (iterations, sizes ...)
MAX_SEED = 2**32 - 1
INT8_BACKENDS = ("ort-int8", "openvino")


@dataclass
class TrialSpec:
    """One trial: its folder name, its TrainConfig (as a dict) and the fields that vary."""

    name: str
    train: Dict[str, Any]
    varies: Dict[str, Any]

    @property
    def group(self) -> str:
        """The configuration without its seed (trials of one group are averaged over seeds)."""
        return (
            ", ".join(f"{k}={v}" for k, v in sorted(self.varies.items()) if k != "seed") or self.train["arch"]
        )


@dataclass
class Study:
    """A checked study: absolute paths, stage options with dashes, the expanded trials."""

    path: Path
    name: str
    output: Path
    trials: List[TrialSpec]
    stages: Dict[str, Dict[str, Any]] = field(default_factory=dict)
    resources: Dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> Dict[str, Any]:
        stages = {
            k: {o: (str(v) if isinstance(v, Path) else v) for o, v in opts.items()}
            for k, opts in self.stages.items()
        }
        return {
            "format": "edgeq-study",
            "version": 1,
            "name": self.name,
            "source": str(self.path),
            "stages": stages,
            "resources": self.resources,
            "trials": [
                {"name": t.name, "train": t.train, "varies": t.varies, "group": t.group} for t in self.trials
            ],
        }

    def digest(self) -> str:
        """What a resumed study must not change: the trials and the stages' options."""
        d = self.to_dict()
        key = json.dumps({"trials": d["trials"], "stages": d["stages"]}, sort_keys=True)
        return hashlib.sha256(key.encode()).hexdigest()[:16]


def _train_types() -> Dict[str, type]:
    from ..train import TrainConfig

    return {f.name: type(f.default) for f in fields(TrainConfig)}


def _train_value(path: Path, key: str, name: str, value: Any, types: Dict[str, type]) -> Any:
    if name not in types:
        import difflib

        close = difflib.get_close_matches(name, list(types), n=1, cutoff=0.6)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise EdgeqError(f"{path}: unknown TrainConfig field '{key}'{hint} valid: {', '.join(sorted(types))}")
    kind = types[name]
    lo, hi = (0, MAX_SEED) if name == "seed" else (-MAX_INT, MAX_INT)
    ok = {
        bool: isinstance(value, bool),
        int: isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi,
        float: isinstance(value, (int, float))
        and not isinstance(value, bool)
        and abs(value) <= 1e300
        and math.isfinite(value),
        str: isinstance(value, str) and value.strip() != "" and len(value) <= 1000 and "\x00" not in value,
    }.get(kind)
    if ok is None:  # a field of another type (a list, None): the TrainConfig checks it
        return value
    if not ok:
        want = {
            bool: "true or false",
            int: f"an integer {lo:,} .. {hi:,}",
            float: "a finite number",
            str: "a non-empty string of at most 1,000 characters without NUL bytes",
        }[kind]
        raise EdgeqError(f"{path}: '{key}' is {quote(value)} ({type(value).__name__}); expected {want}")
    return float(value) if kind is float else value


def _stage_value(path: Path, key: str, value: Any, kind: str, base: Path) -> Any:
    from ..recipe import check_value

    return check_value(path, key, value, kind, base)


def _mapping(path: Path, key: str, value: Any, what: str) -> Dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise EdgeqError(f"{path}: '{key}' is {value!r} ({type(value).__name__}); expected {what}")
    return value


def load_study(path: PathLike, output: Optional[PathLike] = None) -> Study:
    """Read and check the study file ``path``; ``output`` overrides its study folder."""
    path = Path(path)
    raw = read_mapping(path, "study", TOP_LEVEL)
    base = path.parent
    types = _train_types()

    name = _stage_value(path, "name", raw["name"], "str", base) if "name" in raw else path.stem
    if "/" in name or name.startswith("."):
        raise EdgeqError(f"{path}: 'name' {name!r} must be a plain folder name")
    if output is not None:
        out = Path(output)
    elif "output" in raw:
        out = _stage_value(path, "output", raw["output"], "path", base)
    else:
        out = base / "studies" / name

    shared = {}
    for k, v in _mapping(path, "train", raw.get("train"), "a mapping of TrainConfig fields").items():
        shared[str(k)] = _train_value(path, f"train.{k}", str(k), v, types)
    grid: Dict[str, List[Any]] = {}
    for k, v in _mapping(
        path, "grid", raw.get("grid"), "a mapping of TrainConfig field -> list of values"
    ).items():
        values = v if isinstance(v, list) else [v]
        if not values:
            raise EdgeqError(f"{path}: 'grid.{k}' is an empty list; give one or more values")
        grid[str(k)] = [_train_value(path, f"grid.{k}", str(k), x, types) for x in values]
    listed: List[Dict[str, Any]] = [{}]
    if "trials" in raw:
        if not isinstance(raw["trials"], list) or not raw["trials"]:
            raise EdgeqError(
                f"{path}: 'trials' is {raw['trials']!r}; expected a list of mappings of TrainConfig fields"
            )
        listed = []
        for i, item in enumerate(raw["trials"]):
            item = _mapping(path, f"trials[{i}]", item, "a mapping of TrainConfig fields")
            listed.append(
                {str(k): _train_value(path, f"trials[{i}].{k}", str(k), v, types) for k, v in item.items()}
            )
    both = sorted({k for item in listed for k in item} & set(grid))
    if both:
        raise EdgeqError(
            f"{path}: {', '.join(both)} given in both 'grid' and 'trials'; give each field in one of them"
        )

    count = len(listed)
    for values in grid.values():  # counted before anything is expanded
        count *= len(values)
        if count > MAX_TRIALS:
            sizes = " x ".join(str(len(v)) for v in grid.values())
            raise EdgeqError(
                f"{path}: the grid ({sizes}) and {len(listed)} listed trial(s) give more than "
                f"{MAX_TRIALS:,} trials; accepted: at most {MAX_TRIALS:,} trials per study"
            )
    combos = [dict(zip(grid, values)) for values in itertools.product(*grid.values())] if grid else [{}]
    varying_keys = sorted(set(grid) | {k for item in listed for k in item})
    specs: List[TrialSpec] = []
    seen: Dict[str, int] = {}
    for item in listed:
        for combo in combos:
            cfg = {**shared, **item, **combo}
            spec = _trial(path, cfg, varying_keys, seen)
            seen[spec.name] = seen.get(spec.name, 0) + 1
            specs.append(spec)
    twins = sorted(n for n, c in seen.items() if c > 1)  # one pass: linear in the trials
    if twins:
        more = f" and {len(twins) - 5} more" if len(twins) > 5 else ""
        raise EdgeqError(
            f"{path}: the grid and trials give the same trial twice ({', '.join(twins[:5])}{more})"
        )

    stages: Dict[str, Dict[str, Any]] = {"train": {}}
    for stage in ("evaluate", "calibrate", "bench", "resources"):
        if stage not in raw:
            continue
        body = _mapping(path, stage, raw[stage], KIND_TEXT["stage"])
        body = {str(k).replace("_", "-"): v for k, v in body.items()}
        kinds = stage_schema(stage)
        check_keys(path, stage + ".", body, kinds)
        stages[stage] = {k: _stage_value(path, f"{stage}.{k}", v, kinds[k], base) for k, v in body.items()}
        for k, v in stages[stage].items():  # checked here, not first inside a trial after Ray started
            lo, hi = (0, MAX_SEED) if k == "seed" else (0, MAX_INT)
            if kinds[k] == "int" and not lo <= v <= hi:
                raise EdgeqError(
                    f"{path}: '{stage}.{k}' is {quote(v)}; expected a whole number {lo:,} .. {hi:,}"
                )
    resources = {"cpus-per-trial": 1, "max-failures": 2, **stages.pop("resources", {})}
    for k, lo, hi in (
        ("cpus-per-trial", 1, MAX_CPUS),
        ("max-failures", 0, MAX_FAILURES),
        ("max-concurrent", 1, MAX_TRIALS),
    ):
        if k in resources and not lo <= resources[k] <= hi:
            raise EdgeqError(
                f"{path}: 'resources.{k}' is {quote(resources[k])}; expected a whole number {lo} .. {hi:,}"
            )
    _check_stages(path, stages)
    for spec in specs:  # one torch thread per CPU of the trial unless the study says otherwise
        spec.train.setdefault("threads", resources["cpus-per-trial"])
    return Study(path, name, out, specs, stages, resources)


def _trial(path: Path, cfg: Dict[str, Any], varying: List[str], seen: Dict[str, int]) -> TrialSpec:
    from ..train import TrainConfig

    try:
        config = TrainConfig(**cfg)
    except EdgeqError as e:
        where = ", ".join(f"{k}={cfg[k]}" for k in varying if k in cfg) or "the shared train options"
        raise EdgeqError(f"{path}: trial {where}: {e}") from None
    d = config.to_dict()
    varies = {k: d[k] for k in varying}
    extra = [f"{k}-{_slug(d[k])}" for k in varying if k not in ("arch", "seed")]
    name = "-".join([config.arch, *extra, f"s{config.seed}"])
    return TrialSpec(name, {**cfg, "arch": config.arch, "seed": config.seed}, varies)


def _slug(v: Any) -> str:
    text = str(v).lower() if isinstance(v, bool) else str(v)
    return "".join(c if c.isalnum() or c in ".-" else "_" for c in text)


def _check_stages(path: Path, stages: Dict[str, Dict[str, Any]]) -> None:
    ev = stages.get("evaluate")
    if ev is not None:
        ev.setdefault("scenarios", ["edgeq"])
        bad = [
            s
            for s in ev["scenarios"]
            if s not in SCENARIO_SETS and not Path(s).exists() and not (path.parent / s).exists()
        ]
        if bad:
            raise EdgeqError(
                f"{path}: 'evaluate.scenarios' names {bad[0]!r}, which is neither a scenario set "
                f"({', '.join(SCENARIO_SETS)}) nor an existing scenario folder "
                "(paths are relative to the study)"
            )
        ev["scenarios"] = [
            s
            if s in SCENARIO_SETS
            else os.path.normpath(path.parent / s)
            if (path.parent / s).exists()
            else s
            for s in ev["scenarios"]
        ]
        if len(set(ev["scenarios"])) != len(ev["scenarios"]):
            raise EdgeqError(f"{path}: 'evaluate.scenarios' names a set twice: {ev['scenarios']}")
        for key, valid in (("backend", EVAL_BACKENDS), ("int8-backend", INT8_BACKENDS)):
            if key in ev and ev[key] not in valid:
                raise EdgeqError(f"{path}: 'evaluate.{key}' is {ev[key]!r}; valid: {', '.join(valid)}")
    cal = stages.get("calibrate")
    if cal is not None:
        if "data" in cal and not cal["data"].exists():
            raise EdgeqError(
                f"{path}: 'calibrate.data' names '{cal['data']}', which does not exist "
                "(paths are relative to the study)"
            )
        from ..quant.ptq import CalibrationOptions

        CalibrationOptions(**calibration_kwargs(cal)).check()
    b = stages.get("bench")
    if b is not None and "backend" not in b:
        raise EdgeqError(
            f"{path}: 'bench.backend' is missing; expected backend names, e.g. [ort-fp32, ort-int8]"
        )


def calibration_kwargs(opts: Dict[str, Any]) -> Dict[str, Any]:
    """A study's calibrate keys as the fields of :class:`~edgeq.quant.ptq.CalibrationOptions`."""
    from ..recipe import stage_fields

    names = {k: name for k, (name, _, _) in stage_fields("calibrate").items()}
    return {names[k]: v for k, v in opts.items() if k in names}
