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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

from .errors import EdgeqError, MissingDependency
from .fileio import PathLike, atomic_write_text

STAGES = ("export", "calibrate", "bench", "evaluate")
#: The options a recipe may give each stage: the command's own options (``edgeq <stage> --help``),
#: whose kinds and defaults :func:`schema` reads from the command's definition in ``edgeq.cli``, so
#: a recipe and the command line take the same names, types and defaults.
STAGE_OPTIONS: Dict[str, Tuple[str, ...]] = {
    "export": ("model", "output", "opset", "exporter"),
    "calibrate": ("model", "images", "data", "method", "per-channel", "quantize-head", "target", "activations", "seed",
                  "heldout", "min-top1", "max-regret-p99", "refine", "refine-coverage", "weights-7bit", "output"),
    "bench": ("model", "arch", "backend", "quantize", "steps", "per-round", "warmup", "steps-slow", "slow-s", "threads",
              "load", "seed", "json", "plot", "cache", "refine-rows"),
    "evaluate": ("model", "backend", "scenarios", "runs", "random", "max-actions", "max-failures", "seed", "refine", "json"),
}
#: Options whose recipe kind is not their command-line type: lists, and files read rather than written.
KIND_OVERRIDES: Dict[str, Dict[str, str]] = {
    "calibrate": {"model": "input", "data": "input", "refine": "refine"},
    "bench": {"model": "input", "backend": "list", "refine-rows": "list"},
    "evaluate": {"model": "input", "scenarios": "list", "refine": "refine"},
    "export": {"model": "input"},
}


def _command(stage: str) -> Callable[..., Any]:
    from .cli import export_cmds, runtime_cmds, sim_cmds  # the command definitions (typer; no torch)

    return {"export": export_cmds.export_cmd, "calibrate": export_cmds.calibrate_cmd,
            "bench": runtime_cmds.bench_cmd, "evaluate": sim_cmds.evaluate_cmd}[stage]


def command_options(stage: str) -> Dict[str, Tuple[str, str, Any]]:
    """``recipe key -> (python parameter, kind, CLI default)`` of a stage, read from its command."""
    import inspect
    import typing

    cmd = _command(stage)
    hints = typing.get_type_hints(cmd)
    out: Dict[str, Tuple[str, str, Any]] = {}
    for name, param in inspect.signature(cmd).parameters.items():
        info = param.default
        decls = [d for d in (getattr(info, "param_decls", None) or ()) if d.startswith("--")]
        key = decls[0].split("/")[0][2:] if decls else name.replace("_", "-")
        if name in ("models", "checkpoint", "a"):
            key = "model"
        if key not in STAGE_OPTIONS[stage]:
            continue
        hint = hints.get(name)
        base = [t for t in typing.get_args(hint) if t is not type(None)] or [hint]
        t = base[0]
        kind = {bool: "bool", int: "int", float: "float", str: "str", Path: "path"}.get(t, "list" if typing.get_origin(t) is list else "str")
        kind = KIND_OVERRIDES.get(stage, {}).get(key, kind)
        out[key] = (name, kind, getattr(info, "default", None))
    return out


def schema() -> Dict[str, Dict[str, str]]:
    """Accepted keys and their kinds per stage (derived from the commands, in their order)."""
    out: Dict[str, Dict[str, str]] = {}
    for stage in STAGES:
        opts = command_options(stage)
        out[stage] = {k: opts[k][1] for k in STAGE_OPTIONS[stage] if k in opts}
    return out


def cli_defaults(stage: str) -> Dict[str, Any]:
    """The command line's default of every option a stage takes (e.g. calibrate's data: None = sim)."""
    return {k: d for k, (_, _, d) in command_options(stage).items() if k != "model"}


class _LazySchema(dict):  # type: ignore[type-arg]
    """:data:`SCHEMA`: computed from the commands on first use (importing edgeq.cli only then)."""

    def _fill(self) -> None:
        if not dict.__len__(self):
            self.update(schema())

    def __getitem__(self, key: str) -> Dict[str, str]:
        self._fill()
        return dict.__getitem__(self, key)

    def __iter__(self) -> Any:
        self._fill()
        return dict.__iter__(self)

    def __len__(self) -> int:
        self._fill()
        return dict.__len__(self)

    def items(self) -> Any:
        self._fill()
        return dict.items(self)


#: Accepted keys and their kinds: int, float, bool, str, list (a string or a list of strings),
#: path (written), input (read: must exist unless an earlier stage makes it).
SCHEMA: Dict[str, Dict[str, str]] = _LazySchema()
TOP_LEVEL = {"model": "input", "summary": "path", **{s: "stage" for s in STAGES}}
KIND_TEXT = {
    "int": "an integer", "float": "a number", "bool": "true or false", "str": "a string",
    "list": "a string or a list of strings", "path": "a file path", "input": "the path of an existing file",
    "stage": "a mapping of options (or nothing, for the defaults)",
    "refine": "auto, adaptive, off or a number of rotations",
}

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
    raw = read_mapping(path, "recipe", TOP_LEVEL)
    base = path.parent
    top = {k: check_value(path, k, raw[k], kind, base) for k, kind in TOP_LEVEL.items() if k in raw and kind != "stage"}
    stages: Dict[str, Dict[str, Any]] = {}
    for name in STAGES:
        if name not in raw:
            continue
        body = raw[name] if raw[name] is not None else {}
        if not isinstance(body, dict):
            raise EdgeqError(f"{path}: '{name}' is {body!r}; expected {KIND_TEXT['stage']}")
        body = {str(k).replace("_", "-"): v for k, v in body.items()}
        check_keys(path, name + ".", body, SCHEMA[name])
        stages[name] = {k: check_value(path, f"{name}.{k}", v, SCHEMA[name][k], base) for k, v in body.items()}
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


def read_mapping(path: Path, kind: str, keys: Any) -> Dict[str, Any]:
    """A YAML file that must be a mapping of ``keys`` (a recipe, a study): read bounded
    (:func:`read_yaml`), its top-level keys checked; one EdgeqError naming the file otherwise."""
    if not path.is_file():
        raise EdgeqError(f"{kind} '{path}' does not exist" if not path.exists() else f"{kind} '{path}' is not a file")
    raw = read_yaml(path)
    if not isinstance(raw, dict):
        raise EdgeqError(f"{path}: a {kind} is a YAML mapping with keys {', '.join(keys)}; got {type(raw).__name__}")
    raw = {str(k): v for k, v in raw.items()}
    check_keys(path, "", raw, keys)
    return raw


def read_yaml(path: Path) -> Any:
    """The recipe's YAML (``yaml.safe_load`` semantics), bounded before anything is built: at most
    MAX_YAML_BYTES of UTF-8 text, MAX_YAML_DEPTH levels of nesting and MAX_YAML_NODES nodes once
    aliases are expanded (a few hundred bytes of nested aliases would otherwise expand to
    gigabytes); each limit is one line naming the file."""
    try:
        import yaml
    except ImportError:
        raise MissingDependency("pyyaml", "tools", "recipes") from None
    from .runtime.bounds import MAX_YAML_BYTES, read_bounded

    data = read_bounded(path, f"recipe '{path}'", MAX_YAML_BYTES)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise EdgeqError(f"{path}: not a text file; expected a YAML recipe") from None
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_yaml_size(path, node)
        return loader.construct_document(node)
    except RecursionError:
        raise EdgeqError(f"{path}: YAML nested too deeply to read; accepted: at most "
                         f"{_yaml_limits()[0]} levels") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        raise EdgeqError(f"{path}: not valid YAML{where}: {getattr(e, 'problem', None) or e}") from None
    finally:
        loader.dispose()


def _yaml_limits() -> Tuple[int, int]:
    from .runtime.bounds import MAX_YAML_DEPTH, MAX_YAML_NODES

    return MAX_YAML_DEPTH, MAX_YAML_NODES


def _check_yaml_size(path: Path, root: Any) -> None:
    """Depth and expanded node count of a composed YAML node graph, computed without expanding it
    (an alias is the same node object: each node is counted once, times the paths reaching it)."""
    import yaml

    max_depth, max_nodes = _yaml_limits()
    count: Dict[int, int] = {}
    depth: Dict[int, int] = {}
    stack: List[Tuple[Any, bool]] = [(root, False)]
    on_path: set = set()
    while stack:
        node, done = stack.pop()
        key = id(node)
        if isinstance(node, yaml.ScalarNode):
            count[key], depth[key] = 1, 0
            continue
        children = [c for pair in node.value for c in pair] if isinstance(node, yaml.MappingNode) else list(node.value)
        if done:
            on_path.discard(key)
            count[key] = 1 + sum(count[id(c)] for c in children)
            depth[key] = 1 + max((depth[id(c)] for c in children), default=0)
            if depth[key] > max_depth:
                raise EdgeqError(f"{path}: the YAML nests {depth[key]} levels deep; accepted: at most {max_depth}")
            if count[key] > max_nodes:
                raise EdgeqError(f"{path}: the YAML expands to more than {max_nodes:,} values (aliases included); "
                                 f"accepted: at most {max_nodes:,}")
            continue
        if key in count:
            continue
        if key in on_path:  # a recursive alias (a node inside itself)
            raise EdgeqError(f"{path}: the YAML refers to a value inside itself (a recursive alias); not accepted")
        on_path.add(key)
        stack.append((node, True))
        if len(on_path) > max_depth + 1:
            raise EdgeqError(f"{path}: the YAML nests more than {max_depth} levels deep; accepted: at most {max_depth}")
        stack.extend((c, False) for c in children if id(c) not in count)


def check_keys(path: Path, prefix: str, body: Dict[Any, Any], valid: Dict[str, str]) -> None:
    for key in body:
        if key not in valid:
            close = difflib.get_close_matches(str(key), list(valid), n=1, cutoff=0.6)
            hint = f"; did you mean '{prefix}{close[0]}'?" if close else ""
            raise EdgeqError(f"{path}: unknown key '{prefix}{key}'{hint} valid: {', '.join(valid)}")


def _check_text(path: Path, key: str, text: str, is_path: bool) -> None:
    """A string from a recipe or study: no NUL byte (no OS call takes one), and a path must be
    encodable as a file name (a lone surrogate is not)."""
    from .runtime.bounds import quote

    if "\x00" in text:
        raise EdgeqError(f"{path}: '{key}' {quote(text)} holds a NUL byte; expected a plain "
                         f"{'path' if is_path else 'string'}")
    if is_path:
        try:
            os.fsencode(text).decode("utf-8")
        except (UnicodeError, ValueError):
            raise EdgeqError(f"{path}: '{key}' {quote(text)} is not a UTF-8 file name; rename the file") from None


def check_value(path: Path, key: str, value: Any, kind: str, base: Path) -> Any:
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
        "refine": (isinstance(value, str) and value.strip() != "") or (isinstance(value, int) and not isinstance(value, bool)),
    }[kind]
    if not ok:
        from .runtime.bounds import quote

        raise EdgeqError(f"{path}: '{key}' is {quote(value)} ({type(value).__name__}); expected {KIND_TEXT[kind]}")
    for text in ([value] if isinstance(value, str) else value if isinstance(value, list) else []):
        _check_text(path, key, text, kind in ("path", "input") or kind == "list")
    if kind in ("path", "input"):
        return Path(os.path.normpath(base / Path(value).expanduser()))
    if kind == "list":
        return [value] if isinstance(value, str) else list(value)
    if kind == "refine":
        from .runtime.refine import parse_request

        parse_request(value, 64)  # the word or a count; the model's K bounds it again at run time
        return str(value)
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
        if name in ("export", "calibrate"):
            made.append(_artifact_path(recipe, name))
    _check_outputs(recipe, reads, made)


#: what each written key must be: its artifact's suffix, or a folder
OUTPUT_KINDS = {"summary": ".json", "export.output": ".onnx", "calibrate.output": ".onnx", "bench.json": ".json",
                "bench.plot": ".png", "bench.cache": "folder", "evaluate.json": ".json"}


def _check_outputs(recipe: Recipe, reads: List[Tuple[str, Path]], made: List[Path]) -> None:
    """The commands' output guard (:func:`edgeq.outputs.check_outputs`) on the whole recipe, before
    its first stage: every file it will write (the summary, each stage's named outputs and the
    models export and calibrate make, also where they default) is none of the files it reads
    (through links too), no two are one file, each has its suffix and a writable folder."""
    from .outputs import check_outputs

    outputs: Dict[str, Tuple[Optional[Path], str]] = {"summary": (recipe.summary, OUTPUT_KINDS["summary"])}
    artifacts = iter(made)
    for name, opts in recipe.stages.items():
        if name in ("export", "calibrate"):
            key = f"{name}.output"
            outputs[key] = (next(artifacts), OUTPUT_KINDS[key])
        for k, v in opts.items():
            key = f"{name}.{k}"
            if SCHEMA[name][k] == "path" and key not in outputs:
                outputs[key] = (v, OUTPUT_KINDS.get(key, ".json"))
    # a read that an earlier stage makes is that stage's output, checked as such
    inputs = [(f"the recipe's {what}", src) for what, src in reads if not any(src == m for m in made)]
    check_outputs(inputs, {f"'{k}'": v for k, v in outputs.items()}, prefix=f"{recipe.path}: ")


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


def _kwargs(stage: str, opts: Dict[str, Any]) -> Dict[str, Any]:
    """A stage's options as the keyword arguments of its command's ``run_*`` function."""
    names = command_options(stage)
    return {names[k][0]: v for k, v in opts.items() if k in names and k != "model"}


def _run_export(opts: Dict[str, Any], model: Path, progress: bool) -> Outcome:
    from .cli.export_cmds import run_export

    kw = _kwargs("export", opts)
    return run_export(model, **{k: v for k, v in kw.items() if k in ("output", "opset", "exporter")})


def _run_calibrate(opts: Dict[str, Any], model: Path, progress: bool) -> Outcome:
    from .cli.export_cmds import check_calibrate, run_calibrate

    kw = {**{k: v for k, v in _kwargs("calibrate", cli_defaults_kw("calibrate")).items()}, **_kwargs("calibrate", opts)}
    kw["data"] = check_calibrate(model, None if kw.get("data") is None else str(kw["data"]), kw["images"], kw["heldout"])
    text, result, artifact, _failed = run_calibrate(model, **kw)
    return text, result, artifact


def _run_bench(opts: Dict[str, Any], model: Optional[Path], progress: bool) -> Outcome:
    from .bench import format_table, run_bench, write_json, write_plot
    from .cli.runtime_cmds import bench_progress, check_bench

    kw = {**_kwargs("bench", cli_defaults_kw("bench")), **_kwargs("bench", opts)}
    backend = kw.pop("backend")
    backend = ",".join(backend) if isinstance(backend, list) else str(backend)
    json_path, plot, cache = kw.pop("json_path", None), kw.pop("plot", None), kw.pop("cache")
    from .bench.run import BenchOptions

    rows = kw.pop("refine_rows", None)
    options = BenchOptions(model=None if kw.get("arch") else model, cache=cache,
                           refine_rows=tuple(rows) if rows is not None else None, **kw).check()
    backend = check_bench(backend, options, log=_note)
    bar, close = bench_progress() if progress else (None, lambda: None)
    try:
        report = run_bench(backend, options, progress=bar)
    finally:
        close()
    lines = [format_table(report)]
    if json_path is not None:
        lines.append(f"wrote {write_json(report, json_path)}")
    if plot is not None:
        lines.append(f"wrote {write_plot(report, plot)}")
    return "\n".join(lines), report.to_dict(), None


def _run_evaluate(opts: Dict[str, Any], model: Path, progress: bool) -> Outcome:
    from .cli.sim_cmds import run_evaluate
    from .sim.eval_options import EvalOptions

    kw = {**_kwargs("evaluate", cli_defaults_kw("evaluate")), **_kwargs("evaluate", opts)}
    json_path = kw.pop("json_path", None)
    scen = kw.pop("scenarios", None)
    scen = scen[0] if isinstance(scen, list) and len(scen) == 1 else tuple(scen) if isinstance(scen, list) else scen
    text, result, _ = run_evaluate(str(model), EvalOptions(scenarios=scen, **kw).check())
    if json_path is not None:
        atomic_write_text(json_path, json.dumps(_jsonable(result), indent=2) + "\n")
        text += f"\nwrote {json_path}"
    return text, result, None


def cli_defaults_kw(stage: str) -> Dict[str, Any]:
    """:func:`cli_defaults` without the outputs (a recipe writes only the files it names)."""
    return {k: v for k, v in cli_defaults(stage).items() if command_options(stage)[k][1] not in ("path",)
            or k == "cache"}


def _note(line: str) -> None:
    import sys

    print(line, file=sys.stderr, flush=True)
