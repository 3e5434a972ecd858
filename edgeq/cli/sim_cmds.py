"""``edgeq evaluate`` and ``edgeq sim show``: thin typer commands over edgeq.sim.evaluate / edgeq.sim.

Heavy imports (pybullet, the runtime) happen inside the commands so ``edgeq --help`` stays fast.
Bad input raises :class:`edgeq.errors.EdgeqError`; the app prints it as one line and exits 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Optional, Union

import typer

from ..errors import EdgeqError
from .common import (
    backend_option,
    json_option,
    json_outputs,
    library_options,
    output_option,
    plot_option,
    refine_option,
    report_option,
    report_outputs,
    seed_option,
)
from .guard import DIR, guard

POSITION_HELP = (
    "Where the robot goes for the chosen cell: object (edgeq's rule: a grasp at the centre "
    "of the object under it, cell centres) or vpg (VPG's primitive_position: the cell's "
    "corner, its height)."
)


def position_option(position: str) -> Dict[str, Any]:
    """The ``Runtime(...)`` keyword of ``--position``: ``{"position": rule}`` when this Runtime takes
    it, else ``{}`` for the default rule (``sim show`` applies VPG's rule itself then; others refuse)."""
    import inspect

    from ..runtime.runtime import Runtime
    from ..runtime.target import check_position_rule

    check_position_rule(position)
    if "position" in inspect.signature(Runtime.__init__).parameters:
        return {"position": position}
    return {}


def _scenario_arg(text: Optional[str]) -> Union[None, str, List[str]]:
    """A folder, a file, a name, or comma-separated names/files."""
    if text is None:
        return None
    parts = [t.strip() for t in text.split(",") if t.strip()]
    if not parts:
        raise EdgeqError(f"--scenarios '{text}' names no scenario")
    return parts[0] if len(parts) == 1 else parts


def evaluate_cmd(
    models: List[str] = typer.Argument(
        ...,
        help="Model file (.onnx with edgeq spec, .pt checkpoint, VPG .pth); "
        "with --compare two or more, the baseline first.",
    ),
    compare: bool = typer.Option(
        False,
        "--compare",
        help="Evaluate every model on the same scenarios and seeds; "
        "print the paired differences to the first (e.g. fp32.onnx int8.onnx qat.onnx).",
    ),
    backend: str = backend_option("Runtime backend, e.g. auto, torch, ort-fp32."),
    scenarios: Optional[str] = typer.Option(
        None,
        "--scenarios",
        help="Scenario folder, file, comma-separated names, or vpg (VPG's 11 test cases; default: "
        "the shipped 10).",
    ),
    runs: Optional[int] = typer.Option(None, "--runs", help="Runs per scenario (default 5)."),
    random: Optional[int] = typer.Option(
        None, "--random", help="Evaluate N random scenes instead, one run each."
    ),
    max_actions: int = typer.Option(30, "--max-actions", help="Action cap per run (a run at the cap fails)."),
    max_failures: int = typer.Option(10, "--max-failures", help="Consecutive failed actions that end a run."),
    seed: int = seed_option("Seed of the pose jitter and random scenes."),
    output: Optional[Path] = report_option(),
    json_path: Optional[Path] = json_option("the full report"),
    plot: Optional[Path] = plot_option("With --compare: the comparison chart PNG [default: beside --json]."),
    refine: str = refine_option(),
) -> None:
    """Greedy policy in the simulator: completion, grasp success and action efficiency (%)."""
    from . import preflight
    from .common import finish, json_target

    guard(
        inputs=list(models),
        outputs={**report_outputs(output, json_path), "--plot": (plot, ".png")},
        seed=seed,
    )
    if random is not None and scenarios is not None:
        raise EdgeqError("give --scenarios or --random, not both")
    if not compare and len(models) != 1:
        raise EdgeqError(
            f"give one model ({len(models)} given); to evaluate several side by side add --compare"
        )
    if plot is not None and not compare:
        raise EdgeqError("--plot draws the paired comparison; it needs --compare A B")
    preflight.library("pybullet", "edgeq evaluate (the simulator)")
    preflight.backends([backend])
    from ..sim.eval_options import EvalOptions

    options = library_options(EvalOptions, locals(), scenarios=_scenario_arg(scenarios)).check()
    if compare:
        png = plot or (
            json_target(json_path).with_suffix(".png") if json_target(json_path) is not None else None
        )
        preflight.plot(png)
        return _compare(models, options, json_path, output, png)
    text, data, _ = run_evaluate(models[0], options)
    finish(text, data, json_path, output)


def run_evaluate(model: str, options: Any) -> Any:
    """``edgeq evaluate`` on one model: (text, JSON report, None)."""
    from ..progress import enabled
    from ..sim.eval_table import evaluate_text
    from ..sim.evaluate import evaluate

    report = evaluate(str(model), options, progress=enabled())
    return evaluate_text(report, options.backend), report.to_dict(), None


def evaluate_text(report: Any, backend: str) -> str:
    """:func:`edgeq.sim.eval_table.evaluate_text` (imported when used: ``edgeq --help`` stays fast)."""
    from ..sim.eval_table import evaluate_text as text

    return text(report, backend)


def render(table: Any) -> str:
    """:func:`edgeq.sim.eval_table.render` (imported when used)."""
    from ..sim.eval_table import render as text

    return text(table)


def _compare(
    models: List[str], options: Any, json_path: Optional[Path], output: Optional[Path], png: Optional[Path]
) -> None:
    """``evaluate --compare``: the table of every model and of the paired differences."""
    from dataclasses import asdict

    from rich.table import Table

    from ..progress import enabled
    from ..sim.compare import LABELS, METRICS, compare
    from .common import finish

    kw = asdict(options)
    backend = kw.pop("backend")
    result = compare(models, backend=backend, progress=enabled(), **kw)
    cfg = result.reports[0].config
    table = Table(
        title=f"edgeq evaluate --compare ({backend}; same scenarios and seeds, "
        f"{cfg['runs']} run(s) each; std over scenarios, paired SE over runs)"
    )
    table.add_column("model")
    for m in METRICS:
        table.add_column(LABELS[m], justify="right")
    rows = result.rows()
    for i, row in enumerate(rows):
        table.add_row(*row, end_section=i == len(models) - 1)
    text = render(table) + "\n".join(
        f"{name}: {rep.pushes_text()}" for name, rep in zip(result.labels(), result.reports)
    )
    finish(text, result.to_dict(), json_path, output)
    if png is not None:
        typer.echo(f"wrote {result.save_png(png, backend=backend)}")


def show_cmd(
    model: Optional[str] = typer.Argument(
        None, help="Model: also save its push/grasp Q maps and print its action."
    ),
    output: Path = output_option("Folder for the PNGs.", ...),
    scenario: Optional[str] = typer.Option(None, "--scenario", help="Scenario name or file."),
    seed: Optional[int] = seed_option("Random scene with this seed (default 0).", None),
    num_objects: int = typer.Option(10, "--objects", help="Blocks in a random scene."),
    backend: str = backend_option("Runtime backend for MODEL."),
    json_path: Optional[Path] = json_option("the files and the chosen action"),
    refine: str = refine_option(),
    position: str = typer.Option("object", "--position", help=POSITION_HELP),
) -> None:
    """Save PNGs of a scene: camera view, heightmaps on metric axes, and with a model the push and grasp
    Q maps on one colour scale with the chosen action and the robot's target (decision.png)."""
    from . import preflight
    from .common import finish

    guard(
        inputs=[model],
        outputs={"-o": (output, DIR), **json_outputs(json_path)},
        seed=seed,
        counts={"--objects": (num_objects, 1, 100)},
    )
    if scenario is not None and seed is not None:
        raise EdgeqError("give --scenario or --seed, not both")
    from ..runtime.target import check_position_rule

    check_position_rule(position)
    preflight.library("pybullet", "edgeq sim show (the simulator)")
    preflight.library("matplotlib", "edgeq sim show (the annotated figures)")
    if model is not None:
        preflight.backends([backend])
    from ..sim import SimEnv
    from ..sim.show import save_views

    policy: Any = None
    if model is not None:
        from ..runtime.runtime import Runtime

        policy = Runtime(model, backend=backend, refine=refine, **position_option(position))
    try:
        with SimEnv(seed=0 if seed is None else seed, num_objects=num_objects) as env:
            if scenario is not None:
                env.load_scenario(scenario)
            else:
                env.reset()
            paths = save_views(env, output, policy, position=position)
    finally:
        if policy is not None:
            policy.close()
    action = paths.pop("action", None)
    lines = [f"{name}: {path}" for name, path in paths.items()]
    data: Dict[str, Any] = {"files": {k: str(v) for k, v in paths.items()}}
    if action is not None:
        lines.append(f"action: {action['text']}")
        data["action"] = action
    finish("\n".join(lines), data, json_path)


def register(app: typer.Typer) -> None:
    """Add ``evaluate`` and the ``sim`` group (``sim show``) to the edgeq app."""
    app.command("evaluate")(evaluate_cmd)
    sim_app = typer.Typer(help="The PyBullet tabletop simulator.", no_args_is_help=True, add_completion=False)
    sim_app.command("show")(show_cmd)
    app.add_typer(sim_app, name="sim")
