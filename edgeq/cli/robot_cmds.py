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

from .common import (
    backend_option,
    finish,
    json_option,
    model_argument,
    refine_option,
    report_option,
    report_outputs,
    threads_option,
)


def ros1_cmd(
    ctx: typer.Context,
    model: Path = model_argument(),
    backend: str = backend_option(),
    refine: str = refine_option(),
    threads: Optional[int] = threads_option(),
    output: Optional[Path] = report_option("the figures at shutdown"),
    json_path: Optional[Path] = json_option("the figures at shutdown"),
) -> None:
    """A ROS 1 node: colour, depth and camera info in; PoseStamped action and a JSON decision out."""
    from ..robot.ros1 import import_rospy, run
    from . import preflight
    from .guard import guard

    guard(inputs=[model], outputs=report_outputs(output, json_path))
    import_rospy()  # one line naming `make setup-ros` before the model loads
    preflight.backends([backend])
    extra: List[str] = [a for a in ctx.args if ":=" in a]
    figures = run(model, backend, refine, threads, ["edgeq"] + extra)
    typer.echo(json.dumps(figures, default=float), err=True)
    if output is not None or json_path is not None:
        finish("", figures, json_path, output)


def register(app: typer.Typer) -> None:
    app.command("ros1", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})(ros1_cmd)
