"""The ``edgeq`` command: each sub-command parses, calls one library function, prints.

User errors (:class:`edgeq.errors.EdgeqError`) print one line ``error: ...`` on stderr and exit
with status 2, never a traceback. Command groups live in their own modules and register here.
"""

from __future__ import annotations

import importlib
import sys
from typing import List, Optional, Tuple

import typer

from ..errors import EdgeqError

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
)

# Modules that define `register(app)`; each owns its commands.
COMMAND_MODULES = [
    "edgeq.cli.zoo_cmds",
    "edgeq.cli.export_cmds",
    "edgeq.cli.runtime_cmds",
    "edgeq.cli.sim_cmds",
    "edgeq.cli.train_cmds",
    "edgeq.cli.jetson_cmds",
]

for _mod in COMMAND_MODULES:
    try:
        importlib.import_module(_mod).register(app)
    except ModuleNotFoundError as e:  # a command group not written yet / optional
        if e.name != _mod:
            raise


def main(argv: Optional[List[str]] = None) -> None:
    """Console entry point: run the app, turning EdgeqError into one line and exit 2."""
    from . import guard  # SIGTERM/Ctrl-C handling and the run's scratch folder

    guard.begin()
    try:
        rv = app(args=argv, standalone_mode=False)
    except EdgeqError as e:
        print(f"error: {e}", file=sys.stderr)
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
    if isinstance(rv, int) and rv:
        sys.exit(rv)
