"""The ``edgeq`` command: each sub-command parses, calls one library function, prints.

User errors (:class:`edgeq.errors.EdgeqError`) print one line ``error: ...`` on stderr and exit
with status 2, never a traceback. Command groups live in their own modules and register here.

Every command module imports only typer and light edgeq modules at the top and its library in the
command's body, so all commands register on any install. On a runtime-only install (the robot:
numpy, OpenCV, ONNX Runtime, no torch) a toolchain command that reaches for torch, onnx, pybullet
or matplotlib fails in its body; :func:`main` turns that ``ModuleNotFoundError`` into one line
naming the extra that installs the library (``MODULE_EXTRAS``), exit 2.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from typing import Dict, List, Optional, Tuple

import typer

from ..errors import EdgeqError, MissingDependency

# typer >= 0.2x vendors click (its errors subclass typer.TyperException); older typer uses click.
_USAGE_ERRORS: Tuple[type, ...] = (typer.TyperException,) if hasattr(typer, "TyperException") else ()
_ABORT: Tuple[type, ...] = (typer.Abort,)
try:
    import click

    _USAGE_ERRORS += (click.exceptions.ClickException,)
    _ABORT += (click.exceptions.Abort,)
except ImportError:
    pass

app = typer.Typer(
    name="edgeq",
    help="Deploy push-and-grasp Q-network policies on edge computers.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
    context_settings={"help_option_names": ["-h", "--help"]},
)

# Modules that define `register(app)`; each owns its commands.
COMMAND_MODULES = [
    "edgeq.cli.zoo_cmds",
    "edgeq.cli.export_cmds",
    "edgeq.cli.runtime_cmds",
    "edgeq.cli.sim_cmds",
    "edgeq.cli.train_cmds",
    "edgeq.cli.distill_cmds",
    "edgeq.cli.jetson_cmds",
    "edgeq.cli.loop_cmds",
    "edgeq.cli.robot_cmds",
    "edgeq.cli.recipe_cmds",
    "edgeq.cli.sweep_cmds",
]

# Optional libraries that command bodies import -> the extra of edgeq that installs each (checked
# against pyproject.toml by tests/test_robot_install.py). Backends name their own libraries.
MODULE_EXTRAS: Dict[str, str] = {
    "torch": "tools",
    "onnx": "tools",
    "onnxscript": "tools",
    "matplotlib": "tools",
    "pybullet": "sim",
    "openvino": "openvino",
    "tensorrt": "tensorrt",
}

for _mod in COMMAND_MODULES:
    try:
        importlib.import_module(_mod).register(app)
    except ModuleNotFoundError as e:  # a command group not written yet / optional
        if e.name != _mod:
            raise


def _version_option(value: bool) -> None:
    from .common import version

    if value:
        typer.echo(f"edgeq {version()}")
        raise typer.Exit(0)


@app.callback()
def _root(
    _version: bool = typer.Option(
        False, "--version", is_eager=True, callback=_version_option, help="Print edgeq's version and exit."
    ),
) -> None:
    """Deploy push-and-grasp Q-network policies on edge computers."""


def _share_options(group: typer.Typer) -> None:
    """Every command gets ``--version`` and ``--progress/--no-progress`` (edgeq.cli.common)."""
    from .common import with_common

    for info in group.registered_commands:
        if info.callback is not None and not getattr(info.callback, "edgeq_common", False):
            info.callback = with_common(info.callback)
    for sub in group.registered_groups:
        if sub.typer_instance is not None:
            _share_options(sub.typer_instance)


def _is_installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def _command_name(argv: List[str]) -> str:
    """``export`` or ``data synth``: the (sub)command that ``argv`` names, for messages."""
    cmd, names = typer.main.get_command(app), []
    for tok in argv:
        sub = getattr(cmd, "commands", {}).get(tok)
        if sub is None:
            break
        cmd = sub
        names.append(tok)
    return " ".join(names) or "this command"


def missing_extra(error: ModuleNotFoundError, argv: List[str]) -> Optional[MissingDependency]:
    """The one-line error for an optional library a command lacks, or None (a real bug)."""
    top = (error.name or "").partition(".")[0]
    extra = MODULE_EXTRAS.get(top)
    if extra is None or _is_installed(top):
        return None
    return MissingDependency(top, extra, f"edgeq {_command_name(argv)}")


def main(argv: Optional[List[str]] = None) -> None:
    """Console entry point: run the app, turning EdgeqError and a missing optional library into one
    line and exit 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    from .. import progress
    from . import (
        common,  # old spellings of renamed options
        guard,  # SIGTERM/Ctrl-C handling and the run's scratch folder
    )

    progress.set_enabled(True)
    _share_options(app)
    command = typer.main.get_command(app)
    names, start = common.command_path(command, argv)
    argv = argv[:start] + common.rewrite(
        " ".join(names), argv[start:], lambda line: print(line, file=sys.stderr)
    )
    guard.begin()
    try:
        rv = command.main(args=argv, prog_name="edgeq", standalone_mode=False)
    except EdgeqError as e:  # the library's parameters it names, as this command's flags
        message = common.cli_message(e, common.subcommand(command, names), " ".join(names))
        print(f"error: {message}", file=sys.stderr)
        sys.exit(2)
    except ModuleNotFoundError as e:  # a toolchain command on a runtime-only install
        missing = missing_extra(e, argv)
        if missing is None:
            raise
        print(f"error: {missing}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt as e:  # Ctrl-C or SIGTERM: one line saying what was kept, 130 / 143
        guard.interrupted(e)
    except (OSError, MemoryError) as e:
        guard.os_failure(e)
    except SystemExit:
        raise
    except _ABORT:
        sys.exit(130)
    except _USAGE_ERRORS as e:  # bad option / argument: typer's (vendored) click errors
        fmt = getattr(e, "format_message", None)
        print(f"error: {fmt() if callable(fmt) else e}", file=sys.stderr)
        sys.exit(2)
    finally:
        guard.end()
        progress.set_enabled(True)  # --no-progress holds for this run only (main may run again in-process)
    if isinstance(rv, int) and rv:
        sys.exit(rv)
