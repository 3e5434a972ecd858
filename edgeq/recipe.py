"""Recipes: a deployment pipeline in one YAML file (``edgeq run recipe.yaml``).

A recipe names a model and any subset of four stages, run in this order, each with the options
of its command (``edgeq export``, ``calibrate``, ``bench``, ``evaluate``; the option names
without their dashes, ``per-channel`` or ``per_channel`` alike)::

    model: ../edgeq/zoo/fcn-160-4l.pt      # paths are relative to the recipe file
    summary: ../export/quickstart.json     # default: <recipe>.summary.json beside it
    export:    {output: ../export/fcn-160-4l.onnx}
    calibrate: {images: 100, heldout: 20}
    bench:     {backend: [ort-fp32, ort-int8], steps: 20}
    evaluate:  {backend: ort-int8, scenarios: [boxed-in, cross], runs: 1}

Each stage's ``model`` defaults to the artifact of the stage before it (export's ONNX, then
calibrate's INT8 file), else to the recipe's ``model``. The whole file is checked before any
stage runs: an unknown key, a value of the wrong type or a missing input file is a one-line
:class:`EdgeqError` naming the key and what it accepts. Stages call the same library functions
as the commands; each prints its result, and one JSON summary of all of them is written
atomically at the end. The file is read with ``yaml.safe_load``.
"""

from __future__ import annotations

import difflib
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple, Union

from .errors import EdgeqError, MissingDependency
from .fileio import atomic_write_text

STAGES = ("export", "calibrate", "bench", "evaluate")
#: Accepted keys and their kinds: int, float, bool, str, list (a string or a list of strings),
#: path (written), input (read: must exist unless an earlier stage makes it).
SCHEMA: Dict[str, Dict[str, str]] = {
    "export": {"model": "input", "output": "path", "opset": "int", "exporter": "str"},
    "calibrate": {
        "model": "input", "images": "int", "data": "input", "method": "str", "per-channel": "bool",
        "quantize-head": "bool", "activations": "str", "seed": "int", "heldout": "int", "output": "path",
    },
    "bench": {
        "model": "input", "arch": "str", "backend": "list", "steps": "int", "warmup": "int",
        "steps-slow": "int", "slow-s": "float", "threads": "int", "seed": "int", "json": "path",
        "plot": "path", "cache": "path",
    },
    "evaluate": {
        "model": "input", "backend": "str", "scenarios": "list", "runs": "int", "random": "int",
        "max-actions": "int", "max-failures": "int", "seed": "int", "json": "path",
    },
}
TOP_LEVEL = {"model": "input", "summary": "path", **{s: "stage" for s in STAGES}}
KIND_TEXT = {
    "int": "an integer", "float": "a number", "bool": "true or false", "str": "a string",
    "list": "a string or a list of strings", "path": "a file path", "input": "the path of an existing file",
    "stage": "a mapping of options (or nothing, for the defaults)",
}

PathLike = Union[str, Path]
Echo = Callable[[str], None]


@dataclass
class Recipe:
    """A checked recipe: absolute paths, option names with dashes, stages in run order."""

    path: Path
    model: Optional[Path]
    summary: Path
    stages: Dict[str, Dict[str, Any]] = field(default_factory=dict)


@dataclass
class StageResult:
    name: str
    seconds: float
    result: Dict[str, Any]
    artifact: Optional[Path] = None  # the model file it made (export, calibrate)


# -- reading and checking --------------------------------------------------------------------
def load_recipe(path: PathLike) -> Recipe:
    """Read and check ``path``; every problem is one EdgeqError naming the key."""
    path = Path(path)
    if not path.is_file():
        raise EdgeqError(f"recipe '{path}' does not exist" if not path.exists() else f"recipe '{path}' is not a file")
    raw = _read_yaml(path)
    if not isinstance(raw, dict):
        raise EdgeqError(f"{path}: a recipe is a YAML mapping with keys {', '.join(TOP_LEVEL)}; got {type(raw).__name__}")
    base = path.parent
    _check_keys(path, "", raw, TOP_LEVEL)
    top = {k: _value(path, k, raw[k], kind, base) for k, kind in TOP_LEVEL.items() if k in raw and kind != "stage"}
    stages: Dict[str, Dict[str, Any]] = {}
    for name in STAGES:
        if name not in raw:
            continue
        body = raw[name] if raw[name] is not None else {}
        if not isinstance(body, dict):
            raise EdgeqError(f"{path}: '{name}' is {body!r}; expected {KIND_TEXT['stage']}")
        body = {str(k).replace("_", "-"): v for k, v in body.items()}
        _check_keys(path, name + ".", body, SCHEMA[name])
        stages[name] = {k: _value(path, f"{name}.{k}", v, SCHEMA[name][k], base) for k, v in body.items()}
    if not stages:
        raise EdgeqError(f"{path}: the recipe has no stage; give one or more of {', '.join(STAGES)}")
    ev = stages.get("evaluate", {})
    if "scenarios" in ev and "random" in ev:
        raise EdgeqError(f"{path}: give 'evaluate.scenarios' or 'evaluate.random', not both")
    if "scenarios" in ev:  # names of shipped scenarios stay names; files are found beside the recipe
        ev["scenarios"] = [os.path.normpath(base / s) if (base / s).exists() else s for s in ev["scenarios"]]
    summary = top.get("summary") or path.with_name(path.stem + ".summary.json")
    recipe = Recipe(path, top.get("model"), Path(summary), stages)
    _check_flow(recipe)
    return recipe


def _read_yaml(path: Path) -> Any:
    try:
        import yaml
    except ImportError:
        raise MissingDependency("pyyaml", "tools", "recipes") from None
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise EdgeqError(f"{path}: not a text file; expected a YAML recipe") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        raise EdgeqError(f"{path}: not valid YAML{where}: {getattr(e, 'problem', None) or e}") from None


def _check_keys(path: Path, prefix: str, body: Dict[Any, Any], valid: Dict[str, str]) -> None:
    for key in body:
        if key not in valid:
            close = difflib.get_close_matches(str(key), list(valid), n=1, cutoff=0.6)
            hint = f"; did you mean '{prefix}{close[0]}'?" if close else ""
            raise EdgeqError(f"{path}: unknown key '{prefix}{key}'{hint} valid: {', '.join(valid)}")


def _value(path: Path, key: str, value: Any, kind: str, base: Path) -> Any:
    """``value`` of ``key`` checked against ``kind``; paths made absolute from the recipe's folder."""
    ok = {
        "int": isinstance(value, int) and not isinstance(value, bool),
        "float": isinstance(value, (int, float)) and not isinstance(value, bool),
        "bool": isinstance(value, bool),
        "str": isinstance(value, str) and value.strip() != "",
        "list": (isinstance(value, str) and value.strip() != "")
        or (isinstance(value, list) and bool(value) and all(isinstance(v, str) and v.strip() for v in value)),
        "path": isinstance(value, str) and value.strip() != "",
        "input": isinstance(value, str) and value.strip() != "",
    }[kind]
    if not ok:
        raise EdgeqError(f"{path}: '{key}' is {value!r} ({type(value).__name__}); expected {KIND_TEXT[kind]}")
    if kind in ("path", "input"):
        return Path(os.path.normpath(base / Path(value).expanduser()))
    if kind == "list":
        return [value] if isinstance(value, str) else list(value)
    return float(value) if kind == "float" else value


def _check_flow(recipe: Recipe) -> None:
    """Each stage has a model (its own, made earlier, or the recipe's); inputs exist; nothing
    writes over a file the recipe reads."""
    made: List[Path] = []
    reads: List[Tuple[str, Path]] = [("recipe", recipe.path)]
    if recipe.model is not None:
        _exists(recipe, "model", recipe.model, made)
        reads.append(("model", recipe.model))
    for name, opts in recipe.stages.items():
        if "data" in opts:
            _exists(recipe, f"{name}.data", opts["data"], made, folder=True)
            reads.append((f"{name}.data", opts["data"]))
        if "model" in opts:
            _exists(recipe, f"{name}.model", opts["model"], made)
            reads.append((f"{name}.model", opts["model"]))
        elif not (name == "bench" and "arch" in opts) and recipe.model is None and not made:
            raise EdgeqError(f"{recipe.path}: '{name}' has no model; give '{name}.model' or a top-level 'model'")
        if name == "bench" and "backend" not in opts:
            raise EdgeqError(f"{recipe.path}: 'bench.backend' is missing; expected backend names, e.g. [ort-fp32, ort-int8]")
        if name in ("export", "calibrate"):
            made.append(_artifact_path(recipe, name))
    for key, out in [("summary", recipe.summary)] + [(f"{n}.{k}", v) for n, o in recipe.stages.items()
                                                     for k, v in o.items() if SCHEMA[n][k] == "path"]:
        for what, src in reads:
            if out.resolve() == src.resolve():
                raise EdgeqError(f"{recipe.path}: '{key}' would write over '{src}', the recipe's {what}; choose another file")


def _exists(recipe: Recipe, key: str, p: Path, made: List[Path], folder: bool = False) -> None:
    if any(p.resolve() == m.resolve() for m in made):
        return
    if not p.exists():
        raise EdgeqError(f"{recipe.path}: '{key}' names '{p}', which does not exist (paths are relative to the recipe)")
    if folder != p.is_dir():
        raise EdgeqError(f"{recipe.path}: '{key}' names '{p}'; expected {'a folder' if folder else 'a file'}")


def _artifact_path(recipe: Recipe, stage: str) -> Path:
    """Where ``stage`` (export, calibrate) writes its model: its ``output`` or the command's default."""
    opts = recipe.stages[stage]
    if "output" in opts:
        return opts["output"]
    model = _stage_model(recipe, stage, _previous_artifacts(recipe, stage))
    if stage == "export":
        from .export.onnx_export import default_output  # lazy: torch

        return Path(default_output(model))
    from .quant.calibrate import default_output as int8_output  # lazy: onnx, onnxruntime

    return Path(int8_output(model))


def _previous_artifacts(recipe: Recipe, stage: str) -> List[Path]:
    order = list(recipe.stages)
    return [_artifact_path(recipe, s) for s in order[: order.index(stage)] if s in ("export", "calibrate")]


def _stage_model(recipe: Recipe, stage: str, made: List[Path]) -> Path:
    """The model a stage runs on: its own, else the last artifact made before it, else the recipe's."""
    own = recipe.stages[stage].get("model")
    if own is not None:
        return own
    if made:
        return made[-1]
    if recipe.model is None:
        raise EdgeqError(f"{recipe.path}: '{stage}' has no model; give '{stage}.model' or a top-level 'model'")
    return recipe.model


# -- running ---------------------------------------------------------------------------------
def run_recipe(path: PathLike, echo: Echo = print, progress: bool = True) -> Dict[str, Any]:
    """Run the recipe at ``path``: its stages in order, each printed through ``echo``; returns
    the summary written (atomically) to the recipe's ``summary`` file."""
    recipe = load_recipe(path)
    made: List[Path] = []
    results: List[StageResult] = []
    runners = {"export": _run_export, "calibrate": _run_calibrate, "bench": _run_bench, "evaluate": _run_evaluate}
    for name, opts in recipe.stages.items():
        model = None if name == "bench" and "arch" in opts and "model" not in opts else _stage_model(recipe, name, made)
        echo(f"== {name}" + (f" {model}" if model is not None else f" --arch {opts['arch']}"))
        start = time.perf_counter()
        text, result, artifact = runners[name](opts, model, progress)
        results.append(StageResult(name, round(time.perf_counter() - start, 3), result, artifact))
        echo(text)
        if artifact is not None:
            made.append(artifact)
    summary = {
        "recipe": str(recipe.path),
        "stages": {r.name: {"seconds": r.seconds, **r.result} for r in results},
        "artifacts": [str(p) for p in made],
    }
    atomic_write_text(recipe.summary, json.dumps(_jsonable(summary), indent=2) + "\n")
    echo(f"wrote {recipe.summary}")
    return summary


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=str))


Outcome = Tuple[str, Dict[str, Any], Optional[Path]]


def _run_export(opts: Dict[str, Any], model: Path, progress: bool) -> Outcome:
    from .export import export_onnx

    kw = {k: opts[k] for k in ("opset", "exporter") if k in opts}
    r = export_onnx(model, opts.get("output"), **kw)
    result = {"path": str(r.path), "info": r.info, "parity": asdict(r.parity), "ops": r.ops}
    return r.describe(), result, Path(r.path)


def _run_calibrate(opts: Dict[str, Any], model: Path, progress: bool) -> Outcome:
    from .quant.calibrate import CalibrationOptions, calibrate, result_dict

    names = {"images": "images", "method": "method", "per-channel": "per_channel", "quantize-head": "quantize_head",
             "activations": "activations", "seed": "seed", "heldout": "heldout"}
    options = CalibrationOptions(**{names[k]: v for k, v in opts.items() if k in names})
    r = calibrate(model, opts.get("data"), options, opts.get("output"), progress=progress)
    return r.describe(), result_dict(r), Path(r.path)


def _run_bench(opts: Dict[str, Any], model: Optional[Path], progress: bool) -> Outcome:
    from .bench import format_table, run_bench, write_json, write_plot

    names = {"steps": "steps", "warmup": "warmup", "steps-slow": "steps_slow", "slow-s": "slow_s",
             "threads": "threads", "seed": "seed", "cache": "cache_dir", "arch": "arch"}
    kw = {names[k]: v for k, v in opts.items() if k in names}
    report = run_bench(",".join(opts["backend"]), model=model, **kw)
    lines = [format_table(report)]
    if "json" in opts:
        lines.append(f"wrote {write_json(report, opts['json'])}")
    if "plot" in opts:
        lines.append(f"wrote {write_plot(report, opts['plot'])}")
    return "\n".join(lines), report.to_dict(), None


def _run_evaluate(opts: Dict[str, Any], model: Path, progress: bool) -> Outcome:
    from .sim.evaluate import evaluate

    names = {"backend": "backend", "runs": "runs", "random": "random", "max-actions": "max_actions",
             "max-failures": "max_failures", "seed": "seed"}
    kw = {names[k]: v for k, v in opts.items() if k in names}
    if "scenarios" in opts:
        kw["scenarios"] = opts["scenarios"][0] if len(opts["scenarios"]) == 1 else opts["scenarios"]
    report = evaluate(str(model), progress=progress, **kw)
    header = ("scenario", "runs", "completion %", "grasp success %", "action efficiency %")
    rows = [header] + list(report.rows())
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))) for r in rows]
    if "json" in opts:
        lines.append(f"wrote {report.save_json(opts['json'])}")
    return "\n".join(lines), report.to_dict(), None
