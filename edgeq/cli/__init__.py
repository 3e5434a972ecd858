"""The ``edgeq`` command line: thin typer commands over the library.

:func:`main` is the console script. It imports the typer app only when called, so that a robot
install missing the CLI's own libraries (typer, rich: core dependencies, but the Jetson recipe
installs with ``--no-deps``) gets one line naming them instead of a traceback.

``ROBOT_MODULES``: the modules that the robot-side commands (``--help``, ``backends``, ``bench``,
``compare``, ``build-engine``, ``loop``) import, their lazy imports included. They need no torch,
onnx or other toolchain library and must run on a Jetson's Python 3.8: ``tests/test_py38.py``
checks them with vermin and ``tests/test_robot_install.py`` runs the commands on a runtime-only
install (which also checks that this list covers every edgeq module they load).
"""

from __future__ import annotations

import importlib.util
import sys
from typing import Any, List, Optional

# The libraries of the command line itself (typer and what it pulls in).
CLI_LIBRARIES = ("typer", "click", "rich", "shellingham", "markdown_it", "mdurl", "pygments")

_ROBOT_MODULES = (
    "edgeq.cli.app",  # imports every command module (all of them load for `edgeq --help`)
    "edgeq.cli.runtime_cmds",  # bench, backends
    "edgeq.cli.export_cmds",  # compare
    "edgeq.cli.jetson_cmds",  # build-engine
    "edgeq.cli.loop_cmds",  # loop
    "edgeq.cli.common",  # every command: --version, --progress, old spellings, -o / --json reports
    "edgeq.cli.preflight",  # every command: what it needs, checked before its first unit of work
    "edgeq.progress",
    "edgeq.bench",  # bench: prepare, run, report (the plot's matplotlib only on --plot)
    "edgeq.bench.options",  # bench: the checked options
    "edgeq.bench.checks",  # bench: what it needs, before work
    "edgeq.bench.estimate",  # bench: its duration, said before it starts
    "edgeq.bench.verdict",  # bench: what to deploy here
    "edgeq.data",  # heightmap sources: synthetic tabletops, VPG logs, .npz folders
    "edgeq.sim",  # the block shapes and rasterizer of synthetic tabletops (pybullet only for a world)
    "edgeq.quant.fidelity",  # compare
    "edgeq.quant.reference_cache",  # compare: the fp32 reference of a state set, cached
    "edgeq.data.policy_states",  # compare --data sim / a policy-state .npz (the rollouts need edgeq[sim])
    "edgeq.data.checks",  # compare: heightmaps checked like Runtime.step checks them, before any work
    "edgeq.engine",  # build-engine (tensorrt itself is imported at build time, in edgeq.runtime.trt.build)
)


def __getattr__(name: str) -> Any:  # PEP 562: found on demand, only the tests ask
    if name == "ROBOT_MODULES":
        return tuple(m for m in _ROBOT_MODULES if importlib.util.find_spec(m) is not None)
    raise AttributeError(f"module 'edgeq.cli' has no attribute {name!r}")


def main(argv: Optional[List[str]] = None) -> None:
    """Console entry point: the typer app (see :func:`edgeq.cli.app.main`)."""
    try:
        from .app import main as app_main
    except ModuleNotFoundError as e:
        top = (e.name or "").partition(".")[0]
        if top not in CLI_LIBRARIES:
            raise
        print(
            f"error: the edgeq command needs {top}, which is not installed; "
            "install it with: pip install 'typer>=0.12' 'rich>=13'",
            file=sys.stderr,
        )
        sys.exit(2)
    app_main(argv)
