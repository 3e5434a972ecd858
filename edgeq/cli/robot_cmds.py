"""``edgeq ros1 MODEL``: the ROS 1 node (:mod:`edgeq.robot.ros1`) as a command.

Its settings are ROS params (``_color_topic:=/cam/color``, ``_pose_file:=camera_pose.txt``...)
and remappings, passed through as ROS takes them; the model and the backend are options here.
Ctrl-C stops the node cleanly (exit 0) and prints its figures as JSON (the last line of stderr),
and writes them to ``--json`` / ``-o`` when given.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

from .common import REFINE_RUN_HELP, REPORT_SUFFIXES, finish, json_target


def ros1_cmd(
    ctx: typer.Context,
    model: Path = typer.Argument(..., help="Model file (.onnx with its edgeq spec, .engine, or .pt)."),
    backend: str = typer.Option("auto", "--backend", "-b", help="Runtime backend (edgeq backends)."),
    refine: str = typer.Option("auto", "--refine", help=REFINE_RUN_HELP),
    threads: Optional[int] = typer.Option(
        None, "--threads", help="Backend threads [default: the backend's]."
    ),
    output: Optional[Path] = typer.Option(
        None, "-o", "--output", help="Write the figures at shutdown: .json or .txt/.md/.log."
    ),
    json_path: Optional[Path] = typer.Option(
        None, "--json", help="Write the figures at shutdown as JSON (- : on stdout)."
    ),
) -> None:
    """A ROS 1 node: colour, depth and camera info in; PoseStamped action and a JSON decision out."""
    from ..robot.ros1 import import_rospy, run
    from . import preflight
    from .guard import guard

    guard(
        inputs=[model],
        outputs={"-o": (output, REPORT_SUFFIXES), "--json": (json_target(json_path), ".json")},
    )
    import_rospy()  # one line naming `make setup-ros` before the model loads
    preflight.backends([backend])
    extra: List[str] = [a for a in ctx.args if ":=" in a]
    figures = run(model, backend, refine, threads, ["edgeq"] + extra)
    typer.echo(json.dumps(figures, default=float), err=True)
    if output is not None or json_path is not None:
        finish("", figures, json_path, output)


def register(app: typer.Typer) -> None:
    app.command("ros1", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})(ros1_cmd)
