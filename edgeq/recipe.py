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
#: Each stage's keys are the fields of its options object (:func:`options_class`), with their kinds
#: and defaults, so a recipe, the command line and the library take the same names, types and
#: defaults. Export has none: its keys are :func:`edgeq.export.export_onnx`'s three keywords.
#: Keys around the fields: the model a stage reads first, then what the stage takes beside its
#: options object (calibrate's data, bench's backends), and last the files the recipe writes.
KEYS_BEFORE: Dict[str, Dict[str, str]] = {
    "export": {"model": "input", "output": "path", "opset": "int", "exporter": "str"},
    "calibrate": {"model": "input", "data": "data"},
    "bench": {"model": "input", "backend": "list"},
    "evaluate": {"model": "input"},
}
KEYS_AFTER: Dict[str, Dict[str, str]] = {
    "calibrate": {"output": "path"},
    "bench": {"json": "path", "plot": "path"},
    "evaluate": {"json": "path"},
}
#: ``--data`` values that name no file: policy states rolled out in the simulator, synthetic
#: tabletops (``edgeq calibrate --data``; ``edgeq.data.calibration.calibration_source``)
DATA_WORDS = ("sim", "synth")
#: Fields a recipe spells as the command line does, where that is not the field's name.
KEY_NAMES: Dict[str, Dict[str, str]] = {"calibrate": {"reduce_range": "weights-7bit"}}
#: Fields that are not recipe keys: bench's model is the stage's model key.
NOT_KEYS: Dict[str, Tuple[str, ...]] = {"bench": ("model",)}


def options_class(stage: str) -> Any:
    """The options dataclass of ``stage`` (None for export), imported when first asked for."""
    if stage == "calibrate":
        from .quant.ptq import CalibrationOptions  # lazy: onnx, onnxruntime

        return CalibrationOptions
    if stage == "bench":
        from .bench.options import BenchOptions

        return BenchOptions
    if stage == "evaluate":
        from .sim.eval_options import EvalOptions

        return EvalOptions
    return None


def _kind(hint: Any) -> str:
    """A field's recipe kind from its type: Optional[X] is X's; a tuple of strings (or a union
    holding one) is a list; str-or-int is a refine value; a Path is a file written."""
    import typing

    args = [t for t in typing.get_args(hint) if t is not type(None)]
    if typing.get_origin(hint) is typing.Union:
        if any(typing.get_origin(t) in (tuple, list) for t in args):
            return "list"
        if str in args and int in args:
            return "refine"
        hint = args[0]
    if typing.get_origin(hint) in (tuple, list):
        return "list"
    if isinstance(hint, type) and issubclass(hint, Path):
        return "path"
    return {bool: "bool", int: "int", float: "float", str: "str"}.get(hint, "str")


def stage_fields(stage: str) -> Dict[str, Tuple[str, str, Any]]:
    """``recipe key -> (field name, kind, default)`` of the fields of ``stage``'s options class."""
    import dataclasses
    import typing

    cls = options_class(stage)
    if cls is None:
        return {}
    hints = typing.get_type_hints(cls)
    out: Dict[str, Tuple[str, str, Any]] = {}
    for f in dataclasses.fields(cls):
        if f.name in NOT_KEYS.get(stage, ()):
            continue
        key = KEY_NAMES.get(stage, {}).get(f.name, f.name.replace("_", "-"))
        factory: Any = f.default_factory
        default = f.default if f.default is not dataclasses.MISSING else factory()
        out[key] = (f.name, _kind(hints[f.name]), default)
    return out


def stage_schema(stage: str) -> Dict[str, str]:
    """Accepted keys of ``stage`` and their kinds, in order: the model, the stage's other inputs,
    its options' fields, the files it writes."""
    return {
        **KEYS_BEFORE[stage],
        **{k: kind for k, (_, kind, _) in stage_fields(stage).items()},
        **KEYS_AFTER.get(stage, {}),
    }


def schema() -> Dict[str, Dict[str, str]]:
    """Accepted keys and their kinds per stage (derived from the options classes)."""
    return {stage: stage_schema(stage) for stage in STAGES}


def stage_options(stage: str, opts: Dict[str, Any], **extra: Any) -> Any:
    """The options object of ``stage`` from a stage's checked keys (lists as tuples; ``extra``:
    fields the recipe sets itself, e.g. bench's model), unchecked."""
    fields = stage_fields(stage)
    kw = {
        name: (tuple(opts[k]) if kind == "list" and isinstance(opts[k], list) else opts[k])
        for k, (name, kind, _) in fields.items()
        if k in opts
    }
    return options_class(stage)(**kw, **extra)


class _LazySchema(dict):  # type: ignore[type-arg]
    """:data:`SCHEMA`: computed from the options classes on first use (importing them only then)."""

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
    "int": "an integer",
    "float": "a number",
    "bool": "true or false",
    "str": "a string",
    "list": "a string or a list of strings",
    "path": "a file path",
    "input": "the path of an existing file",
    "data": f"{', '.join(DATA_WORDS)}, a policy-state .npz file or a heightmap folder (VPG log, .npz folder)",
    "stage": "a mapping of options (or nothing, for the defaults)",
    "refine": "auto, cells, adaptive, twin, off or a number of rotations",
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
    top = {
        k: check_value(path, k, raw[k], kind, base)
        for k, kind in TOP_LEVEL.items()
        if k in raw and kind != "stage"
    }
    stages: Dict[str, Dict[str, Any]] = {}
    for name in STAGES:
        if name not in raw:
            continue
        body = raw[name] if raw[name] is not None else {}
        if not isinstance(body, dict):
            raise EdgeqError(f"{path}: '{name}' is {body!r}; expected {KIND_TEXT['stage']}")
        body = {str(k).replace("_", "-"): v for k, v in body.items()}
        check_keys(path, name + ".", body, SCHEMA[name])
        stages[name] = {
            k: check_value(path, f"{name}.{k}", v, SCHEMA[name][k], base) for k, v in body.items()
        }
    if not stages:
        raise EdgeqError(f"{path}: the recipe has no stage; give one or more of {', '.join(STAGES)}")
    ev = stages.get("evaluate", {})
    if "scenarios" in ev and "random" in ev:
        raise EdgeqError(f"{path}: give 'evaluate.scenarios' or 'evaluate.random', not both")
    if "scenarios" in ev:  # names of shipped scenarios stay names; files are found beside the recipe
        ev["scenarios"] = [os.path.normpath(base / s) if (base / s).exists() else s for s in ev["scenarios"]]
    for name, opts in stages.items():  # every value checked before any stage runs
        _check_options(path, name, opts)
    summary = top.get("summary") or path.with_name(path.stem + ".summary.json")
    recipe = Recipe(path, top.get("model"), Path(summary), stages)
    _check_flow(recipe)
    return recipe


def _check_options(path: Path, stage: str, opts: Dict[str, Any]) -> None:
    """The stage's options object built from its keys and checked (its own one-line errors, named
    by the recipe and the stage); a model file stands in for the one the stage will get."""
    if options_class(stage) is None:
        return
    extra = {"model": Path("model.onnx")} if stage == "bench" and "arch" not in opts else {}
    try:
        stage_options(stage, opts, **extra).check()
    except EdgeqError as e:
        raise EdgeqError(f"{path}: '{stage}': {e}") from None


def read_mapping(path: Path, kind: str, keys: Any) -> Dict[str, Any]:
    """A YAML file that must be a mapping of ``keys`` (a recipe, a study): read bounded
    (:func:`read_yaml`), its top-level keys checked; one EdgeqError naming the file otherwise."""
    if not path.is_file():
        raise EdgeqError(
            f"{kind} '{path}' does not exist" if not path.exists() else f"{kind} '{path}' is not a file"
        )
    raw = read_yaml(path)
    if not isinstance(raw, dict):
        raise EdgeqError(
            f"{path}: a {kind} is a YAML mapping with keys {', '.join(keys)}; got {type(raw).__name__}"
        )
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
        raise EdgeqError(
            f"{path}: YAML nested too deeply to read; accepted: at most {_yaml_limits()[0]} levels"
        ) from None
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
        children = (
            [c for pair in node.value for c in pair]
            if isinstance(node, yaml.MappingNode)
            else list(node.value)
        )
        if done:
            on_path.discard(key)
            count[key] = 1 + sum(count[id(c)] for c in children)
            depth[key] = 1 + max((depth[id(c)] for c in children), default=0)
            if depth[key] > max_depth:
                raise EdgeqError(
                    f"{path}: the YAML nests {depth[key]} levels deep; accepted: at most {max_depth}"
                )
            if count[key] > max_nodes:
                raise EdgeqError(
                    f"{path}: the YAML expands to more than {max_nodes:,} values (aliases included); "
                    f"accepted: at most {max_nodes:,}"
                )
            continue
        if key in count:
            continue
        if key in on_path:  # a recursive alias (a node inside itself)
            raise EdgeqError(
                f"{path}: the YAML refers to a value inside itself (a recursive alias); not accepted"
            )
        if isinstance(node, yaml.MappingNode):
            _check_unique_keys(path, node)
        on_path.add(key)
        stack.append((node, True))
        if len(on_path) > max_depth + 1:
            raise EdgeqError(
                f"{path}: the YAML nests more than {max_depth} levels deep; accepted: at most {max_depth}"
            )
        stack.extend((c, False) for c in children if id(c) not in count)


def _check_unique_keys(path: Path, node: Any) -> None:
    """A mapping that gives one key twice is refused (YAML's loader keeps the last without a word,
    so the value a reader sees first is silently not the one used)."""
    import yaml

    seen: Dict[str, int] = {}
    for k, _ in node.value:
        if not isinstance(k, yaml.ScalarNode) or k.tag == "tag:yaml.org,2002:merge":
            continue
        line = k.start_mark.line + 1
        if k.value in seen:
            from .runtime.bounds import quote

            raise EdgeqError(
                f"{path}: key {quote(k.value)} is given twice in one mapping (lines {seen[k.value]} and "
                f"{line}); give each key once"
            )
        seen[k.value] = line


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
        raise EdgeqError(
            f"{path}: '{key}' {quote(text)} holds a NUL byte; expected a plain "
            f"{'path' if is_path else 'string'}"
        )
    if is_path:
        try:
            os.fsencode(text).decode("utf-8")
        except (UnicodeError, ValueError):
            raise EdgeqError(
                f"{path}: '{key}' {quote(text)} is not a UTF-8 file name; rename the file"
            ) from None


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
        "data": isinstance(value, str) and value.strip() != "",
        "refine": (isinstance(value, str) and value.strip() != "")
        or (isinstance(value, int) and not isinstance(value, bool)),
    }[kind]
    if not ok:
        from .runtime.bounds import quote

        raise EdgeqError(
            f"{path}: '{key}' is {quote(value)} ({type(value).__name__}); expected {KIND_TEXT[kind]}"
        )
    for text in [value] if isinstance(value, str) else value if isinstance(value, list) else []:
        _check_text(path, key, text, kind in ("path", "input", "data") or kind == "list")
    if kind == "data" and value.strip() in DATA_WORDS:  # a source that names no file, as --data
        return value.strip()
    if kind in ("path", "input", "data"):
        return Path(os.path.normpath(base / Path(value).expanduser()))
    if kind == "list":
        return [value] if isinstance(value, str) else list(value)
    if kind == "refine":
        from .runtime.refine import parse_request

        parse_request(value)  # the word or a count; the model's K bounds the count when the mode is resolved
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
        if isinstance(opts.get("data"), Path):  # a file or a folder (the words name none)
            data = opts["data"]
            _exists(recipe, f"{name}.data", data, made, folder=not (data.suffix == ".npz" and data.is_file()))
            reads.append((f"{name}.data", data))
        if "model" in opts:
            _exists(recipe, f"{name}.model", opts["model"], made)
            reads.append((f"{name}.model", opts["model"]))
        elif not (name == "bench" and "arch" in opts) and recipe.model is None and not made:
            raise EdgeqError(
                f"{recipe.path}: '{name}' has no model; give '{name}.model' or a top-level 'model'"
            )
        if name in ("export", "calibrate"):
            made.append(_artifact_path(recipe, name))
    _check_outputs(recipe, reads, made)


#: what each written key must be: its artifact's suffix, or a folder
OUTPUT_KINDS = {
    "summary": ".json",
    "export.output": ".onnx",
    "calibrate.output": ".onnx",
    "bench.json": ".json",
    "bench.plot": ".png",
    "bench.cache": "folder",
    "evaluate.json": ".json",
}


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
            if name == "calibrate":  # and beside it: the twin copy, cells graph, kept ranges
                from .quant.run import calibrate_outputs

                model = _stage_model(recipe, name, _previous_artifacts(recipe, name))
                outputs.update(calibrate_outputs(model, outputs[key][0], opts.get("refine", "auto"), key))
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
        raise EdgeqError(
            f"{recipe.path}: '{key}' names '{p}', which does not exist (paths are relative to the recipe)"
        )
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
    from .quant.ptq import default_output as int8_output  # lazy: onnx, onnxruntime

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
        raise EdgeqError(
            f"{recipe.path}: '{stage}' has no model; give '{stage}.model' or a top-level 'model'"
        )
    return recipe.model


# -- running ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class StageChecks:
    """What a stage checks before its first unit of work beyond its library call's own checks.

    ``edgeq run`` lends the command line's checks (:mod:`edgeq.cli.preflight`), so a recipe's stage
    stops where its command would; a library caller gets the library's defaults."""

    #: ``(model, data, options) -> data``: calibrate's data source (None: the library default, sim)
    calibrate_data: Callable[[Path, Optional[str], Any], str] = lambda model, data, options: data or "sim"
    #: ``(backend names) -> None``: every bench backend can start here (None: no check before the run)
    bench_backends: Optional[Callable[[List[str]], None]] = None


def run_recipe(
    path: PathLike, echo: Echo = print, progress: bool = True, checks: Optional[StageChecks] = None
) -> Dict[str, Any]:
    """Run the recipe at ``path``: its stages in order, each printed through ``echo``; returns
    the summary written (atomically) to the recipe's ``summary`` file."""
    recipe = load_recipe(path)
    checks = checks or StageChecks()
    made: List[Path] = []
    results: List[StageResult] = []
    runners = {
        "export": _run_export,
        "calibrate": _run_calibrate,
        "bench": _run_bench,
        "evaluate": _run_evaluate,
    }
    for name, opts in recipe.stages.items():
        model = (
            None
            if name == "bench" and "arch" in opts and "model" not in opts
            else _stage_model(recipe, name, made)
        )
        echo(f"== {name}" + (f" {model}" if model is not None else f" --arch {opts['arch']}"))
        start = time.perf_counter()
        text, result, artifact = runners[name](opts, model, progress, checks)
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


def _run_export(opts: Dict[str, Any], model: Path, progress: bool, checks: StageChecks) -> Outcome:
    from .export import export_onnx
    from .export.onnx_export import result_dict

    r = export_onnx(model, **{k: v for k, v in opts.items() if k in ("output", "opset", "exporter")})
    return r.describe(), result_dict(r), Path(r.path)


def _run_calibrate(opts: Dict[str, Any], model: Path, progress: bool, checks: StageChecks) -> Outcome:
    from .progress import enabled
    from .quant.run import run_calibrate

    options = stage_options("calibrate", opts)
    data = checks.calibrate_data(model, None if opts.get("data") is None else str(opts["data"]), options)
    text, result, artifact, _failed = run_calibrate(
        model, data, options, opts.get("output"), progress=progress and enabled()
    )
    return text, result, artifact


def _run_bench(opts: Dict[str, Any], model: Optional[Path], progress: bool, checks: StageChecks) -> Outcome:
    from .bench import format_table, run_bench, write_json, write_plot
    from .bench.checks import check_bench
    from .bench.run import phase_progress

    options = stage_options("bench", opts, model=None if opts.get("arch") else model).check()
    backend = ",".join(opts["backend"]) if "backend" in opts else "auto"
    backend = check_bench(backend, options, log=_note, can_start=checks.bench_backends)
    bar, close = phase_progress() if progress else (None, lambda: None)
    try:
        report = run_bench(backend, options, progress=bar)
    finally:
        close()
    lines = [format_table(report)]
    if opts.get("json") is not None:
        lines.append(f"wrote {write_json(report, opts['json'])}")
    if opts.get("plot") is not None:
        lines.append(f"wrote {write_plot(report, opts['plot'])}")
    return "\n".join(lines), report.to_dict(), None


def _run_evaluate(opts: Dict[str, Any], model: Path, progress: bool, checks: StageChecks) -> Outcome:
    from .progress import enabled
    from .sim.eval_table import evaluate_text
    from .sim.evaluate import evaluate

    scen = opts.get("scenarios")
    options = stage_options(
        "evaluate",
        {k: v for k, v in opts.items() if k != "scenarios"},
        scenarios=scen[0] if scen is not None and len(scen) == 1 else scen,
    )
    report = evaluate(str(model), options, progress=progress and enabled())
    text, result = evaluate_text(report, options.backend), report.to_dict()
    if opts.get("json") is not None:
        atomic_write_text(opts["json"], json.dumps(_jsonable(result), indent=2) + "\n")
        text += f"\nwrote {opts['json']}"
    return text, result, None


def _note(line: str) -> None:
    import sys

    print(line, file=sys.stderr, flush=True)
