"""What every edgeq command shares: ``--version``, ``-h``, ``--progress/--no-progress``, the old
spellings of renamed options, and the writing of a command's report (``-o`` / ``--json``).

The vocabulary (README, "Commands"): the model is the first positional argument; ``-o/--output``
is the command's output (a model, a folder, or for a command that only measures, its report:
``.json`` as JSON, ``.txt`` / ``.md`` / ``.log`` as the printed text); ``--json PATH`` writes what
the command measured or made as JSON (``--json -``: on stdout, instead of the table); ``--plot
PATH`` every picture; ``--images N`` every count of heightmaps; ``--progress/--no-progress``,
``--version`` and ``-h/--help`` on every command.

:func:`with_common` adds the shared options to every command of the app; :func:`rewrite` turns
an old spelling (:data:`DEPRECATED`) into the new one with a one-line note on stderr, for one more
release. An option that several commands take is declared once here (:func:`backend_option`,
:func:`json_option`, :func:`report_option`...), with the output guard's entries it needs
(:func:`report_outputs`); :func:`library_options` hands a command's options to the library's
options dataclass by name. Torch-free, Python 3.8 syntax (the robot commands import it).
"""

from __future__ import annotations

import functools
import inspect
import json
import sys
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import typer

#: The release from which an old spelling is refused.
REMOVED_IN = "edgeq 0.2"
#: command -> {old option: new option, or None when its value becomes the positional model}.
DEPRECATED: Dict[str, Dict[str, Optional[str]]] = {
    "bench": {"--model": None},
    "sim show": {"--out": "-o/--output", "--model": None},
    "train": {"--out": "-o/--output"},
    "train-ship": {"--to": "-o/--output"},
    "evaluate": {"--png": "--plot"},
    "build-engine": {"--calib-images": "--images", "--calib-data": "--data"},
    "qat": {"--states": "--images"},
    "data synth": {"-n": "--images"},
}
#: Suffixes of ``-o`` on a command whose output is its report.
REPORT_SUFFIXES = (".json", ".txt", ".md", ".log")
Echo = Callable[[str], None]


def version() -> str:
    try:
        from importlib.metadata import version as dist_version

        return dist_version("edgeq")
    except Exception:  # not installed as a distribution (a source tree on sys.path)
        from ..version import __version__

        return __version__


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"edgeq {version()}")
        raise typer.Exit(0)


def with_common(func: Callable[..., Any]) -> Callable[..., Any]:
    """``func`` (a typer command) with ``--version`` and, unless it has its own, ``--progress/--no-progress``
    (which sets :func:`edgeq.progress.set_enabled` for the whole run)."""
    from .. import progress as progress_mod

    sig = inspect.signature(func)
    own = "progress" in sig.parameters
    extra = [
        inspect.Parameter(
            "edgeq_version",
            inspect.Parameter.KEYWORD_ONLY,
            annotation=bool,
            default=typer.Option(
                False,
                "--version",
                is_eager=True,
                callback=_print_version,
                help="Print edgeq's version and exit.",
            ),
        )
    ]
    if not own:
        extra.append(
            inspect.Parameter(
                "progress",
                inspect.Parameter.KEYWORD_ONLY,
                annotation=bool,
                default=typer.Option(
                    True,
                    "--progress/--no-progress",
                    help="Progress on stderr: a bar in a terminal, plain lines in a log.",
                ),
            )
        )

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        kwargs.pop("edgeq_version", None)
        shown = kwargs["progress"] if own else kwargs.pop("progress", True)
        progress_mod.set_enabled(bool(shown))
        return func(*args, **kwargs)

    params = [
        p.replace(kind=inspect.Parameter.KEYWORD_ONLY)
        if p.kind == inspect.Parameter.POSITIONAL_OR_KEYWORD
        else p
        for p in sig.parameters.values()
    ]
    wrapper.__signature__ = sig.replace(parameters=params + extra)  # type: ignore[attr-defined]
    hints = dict(getattr(func, "__annotations__", {}))
    hints.update({p.name: bool for p in extra})
    wrapper.__annotations__ = hints
    wrapper.edgeq_common = True  # type: ignore[attr-defined]
    return wrapper


def command_path(group: Any, argv: Sequence[str]) -> Tuple[List[str], int]:
    """(names, index): the (sub)command ``argv`` names and where its own arguments start."""
    names: List[str] = []
    cmd = group
    for i, tok in enumerate(argv):
        sub = getattr(cmd, "commands", {}).get(tok)
        if sub is None:
            return names, i
        names.append(tok)
        cmd = sub
    return names, len(argv)


def rewrite(command: str, args: Sequence[str], warn: Echo) -> List[str]:
    """``args`` of ``command`` with old spellings replaced; one ``warn`` line per old spelling."""
    table = DEPRECATED.get(command, {})
    out: List[str] = []
    told = set()
    for i, tok in enumerate(args):
        if tok == "--":
            out.extend(args[i:])
            break
        name, eq, value = tok.partition("=")
        if name not in table:
            out.append(tok)
            continue
        new = table[name]
        if name not in told:
            told.add(name)
            how = (
                f"give the model as the first argument: edgeq {command} MODEL"
                if new is None
                else f"use {new}"
            )
            warn(
                f"note: {name} of 'edgeq {command}' is deprecated; {how} ({name} is accepted "
                f"until {REMOVED_IN})"
            )
        if new is None:
            if eq:
                out.append(value)
            continue
        flag = new.split("/")[-1]
        out.append(f"{flag}={value}" if eq else flag)
    return out


#: command -> {library parameter: the command's parameter that sets it}, where the two names differ.
PARAM_ALIASES: Dict[str, Dict[str, str]] = {
    "bench": {"backends": "backend"},
    "build-engine": {"batch_opt": "refine", "dla_core": "dla"},
    "qat": {"data_dir": "data"},
    "train": {"run_dir": "out"},
}
# A parameter's name as a word of a message: not part of a longer name, a path or a quoted value.
_BEFORE = r"(?<![\w./\\'\"-])"
_AFTER = r"(?![\w=/\\'\"-]|\.\w)"


def subcommand(group: Any, names: Sequence[str]) -> Any:
    """The (sub)command object that ``names`` (from :func:`command_path`) reach in ``group``."""
    cmd = group
    for name in names:
        cmd = getattr(cmd, "commands", {}).get(name, cmd)
    return cmd


def cli_message(error: BaseException, command: Any, name: str = "") -> str:
    """``error``'s message as the command line says it: each library parameter it names
    (:attr:`edgeq.errors.EdgeqError.params`) as the flag of ``command`` (a click command, called
    ``name``) that sets it: ``images=0`` -> ``--images 0``, ``heldout`` -> ``--heldout``,
    ``sim=True`` -> ``--sim``, ``progress=False`` -> ``--no-progress``; a positional argument as
    its value (``model=CKPT.pt`` -> ``CKPT.pt``) or its name (``MODEL``). A parameter the command
    has no flag for stays as the library names it. Every word of the message that is the name of
    a listed parameter is taken for it (outside paths and quoted values): the library words its
    message so."""
    text = str(error)
    params = getattr(error, "params", ())
    if not params:
        return text
    aliases = PARAM_ALIASES.get(name, {})
    by_name = {p.name: p for p in getattr(command, "params", [])}
    for param in params:
        option = by_name.get(aliases.get(param, param))
        if option is not None:
            text = _as_flag(text, param, option)
    return text


def _as_flag(text: str, param: str, option: Any) -> str:
    import re

    word = _BEFORE + re.escape(param)
    if getattr(option, "param_type_name", "") != "option":  # a positional argument
        text = re.sub(word + "=", "", text)
        return re.sub(word + _AFTER, option.metavar or option.name.upper(), text)
    flag = max([o for o in option.opts if o.startswith("--")] or option.opts, key=len)
    if getattr(option, "is_flag", False):
        text = re.sub(word + r"=True\b", flag, text)
        if option.secondary_opts:
            text = re.sub(word + r"=False\b", option.secondary_opts[0], text)
    text = re.sub(word + "=", flag + " ", text)
    return re.sub(word + _AFTER, flag, text)


def json_target(path: Optional[Path]) -> Optional[Path]:
    """The file ``--json`` writes, for the output guard: None for none or ``-`` (stdout)."""
    return None if path is None or str(path) == "-" else path


def jsonable(obj: Any) -> Any:
    """``obj`` as plain JSON values (paths and other objects as their text; NaN as null)."""
    import math

    def fix(x: Any) -> Any:
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {str(k): fix(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [fix(v) for v in x]
        return x

    return fix(json.loads(json.dumps(obj, default=str)))


def finish(
    text: str,
    data: Dict[str, Any],
    json_path: Optional[Path] = None,
    report: Optional[Path] = None,
    echo: Optional[Echo] = None,
) -> None:
    """Print ``text`` (or with ``--json -`` the JSON instead), then write ``--json`` and a report ``-o``."""
    from ..fileio import atomic_write_text

    say = echo or typer.echo
    body = json.dumps(jsonable(data), indent=2) + "\n"
    if json_path is not None and str(json_path) == "-":
        sys.stdout.write(body)
        sys.stdout.flush()
    elif text:
        say(text)
    wrote: List[str] = []
    if json_target(json_path) is not None:
        atomic_write_text(json_path, body)
        wrote.append(str(json_path))
    if report is not None:
        atomic_write_text(
            report, body if Path(report).suffix.lower() == ".json" else text.rstrip("\n") + "\n"
        )
        wrote.append(str(report))
    if wrote:
        line = f"wrote {', '.join(wrote)}"
        if json_path is not None and str(json_path) == "-":
            typer.echo(line, err=True)
        else:
            say(line)


#: ``--refine`` of every command that runs a model (one text: the modes of edgeq.runtime.refine).
REFINE_RUN_HELP = (
    "How an INT8 file with a float twin decides: auto (the file's default: cell re-scoring where it "
    "has a cells graph, else whole rotations; with --backend auto also the fastest exact path here: "
    "refined INT8, the fp32 twin alone or the policy's draft beside it), cells, adaptive (whole "
    "rotations within the file's bound), twin (the fp32 twin alone), draft (the policy's draft file "
    "<policy>.draft.onnx proposes, its float cells decide), 0 (plain INT8), or k (the k best rotations)."
)


# The options that several commands take, each declared once (the vocabulary above). A command
# passes its own help text where what the option means there differs.


def model_argument(text: str = "Model file (.onnx with its edgeq spec, .engine, or .pt).") -> Any:
    """The positional ``MODEL`` that a command runs."""
    return typer.Argument(..., help=text)


def run_dir_argument(text: str = "Training run folder.") -> Any:
    """The positional ``RUN_DIR`` of the ``train-*`` commands."""
    return typer.Argument(..., help=text)


def backend_option(text: str = "Runtime backend (edgeq backends).") -> Any:
    """``-b/--backend``: the backend that runs the model (``auto``: the default Runtime's)."""
    return typer.Option("auto", "--backend", "-b", help=text)


def refine_option() -> Any:
    """``--refine`` of a command that runs a model: :data:`REFINE_RUN_HELP`."""
    return typer.Option("auto", "--refine", help=REFINE_RUN_HELP)


def threads_option(text: str = "Backend threads [default: the backend's].") -> Any:
    """``--threads`` (None: the default of what runs)."""
    return typer.Option(None, "--threads", help=text)


def seed_option(text: str, default: Optional[int] = 0) -> Any:
    """``--seed``: what it seeds is the command's ``text``."""
    return typer.Option(default, "--seed", help=text)


def output_option(text: str, default: Any = None) -> Any:
    """``-o/--output``: the command's output (a model, a folder, a picture)."""
    return typer.Option(default, "-o", "--output", help=text)


def report_option(what: str = "the report", as_json: str = "", as_text: str = "") -> Any:
    """``-o/--output`` of a command that only measures: its report, ``.json`` (what ``as_json``
    says it holds) or ``.txt/.md/.log`` (``as_text``)."""
    return output_option(f"Write {what}: .json{as_json} or .txt/.md/.log{as_text}.")


def json_option(what: str = "what was made", text: str = "") -> Any:
    """``--json PATH`` (``-``: on stdout): ``what`` the command measured or made, or its own ``text``."""
    return typer.Option(None, "--json", help=text or f"Write {what} as JSON (- : on stdout).")


def plot_option(text: str) -> Any:
    """``--plot PATH``: the command's picture (PNG)."""
    return typer.Option(None, "--plot", help=text)


def progress_option(text: str = "Show a progress bar.") -> Any:
    """``--progress/--no-progress`` of a command that says what its progress shows."""
    return typer.Option(True, "--progress/--no-progress", help=text)


def library_options(cls: Callable[..., Any], given: Dict[str, Any], **changed: Any) -> Any:
    """The library's options ``cls`` (a dataclass) from a command's options ``given`` by name (its
    ``locals()``): every field the command has an option of the same name for, then ``changed``
    (the values the command turns into another type or takes from another option)."""
    import dataclasses

    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    return cls(**{**{k: v for k, v in given.items() if k in names}, **changed})


def json_outputs(json_path: Optional[Path]) -> Dict[str, Tuple[Any, Any]]:
    """The output guard's entry of :func:`json_option` (:func:`edgeq.cli.guard.guard`)."""
    return {"--json": (json_target(json_path), ".json")}


def report_outputs(output: Optional[Path], json_path: Optional[Path]) -> Dict[str, Tuple[Any, Any]]:
    """The output guard's entries of :func:`report_option` and :func:`json_option`."""
    return {"-o": (output, REPORT_SUFFIXES), **json_outputs(json_path)}
