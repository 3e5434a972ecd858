"""``edgeq evaluate`` and ``edgeq sim show``: thin typer commands over edgeq.sim.evaluate / edgeq.sim.

Heavy imports (pybullet, the runtime) happen inside the commands so ``edgeq --help`` stays fast.
Bad input raises :class:`edgeq.errors.EdgeqError`; the app prints it as one line and exits 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Optional, Union

import typer

from ..errors import EdgeqError
from .guard import DIR, guard


def _scenario_arg(text: Optional[str]) -> Union[None, str, List[str]]:
    """A folder, a file, a name, or comma-separated names/files."""
    if text is None:
        return None
    parts = [t.strip() for t in text.split(",") if t.strip()]
    if not parts:
        raise EdgeqError(f"--scenarios '{text}' names no scenario")
    return parts[0] if len(parts) == 1 else parts


def evaluate_cmd(
    models: List[str] = typer.Argument(..., help="Model file (.onnx with edgeq spec, .pt checkpoint, VPG .pth); "
                                        "with --compare two or more, the baseline first."),
    compare: bool = typer.Option(False, "--compare", help="Evaluate every model on the same scenarios and seeds; "
                                 "print the paired differences to the first (e.g. fp32.onnx int8.onnx qat.onnx)."),
    png_path: Optional[Path] = typer.Option(None, "--png", help="With --compare: the comparison chart (default beside --json)."),
    backend: str = typer.Option("auto", "--backend", "-b", help="Runtime backend, e.g. auto, torch, ort-fp32."),
    scenarios: Optional[str] = typer.Option(
        None, "--scenarios", help="Scenario folder, file, comma-separated names, or vpg (VPG's 11 test cases; default: the shipped 10)."
    ),
    runs: Optional[int] = typer.Option(None, "--runs", help="Runs per scenario (default 5)."),
    random: Optional[int] = typer.Option(None, "--random", help="Evaluate N random scenes instead, one run each."),
    max_actions: int = typer.Option(30, "--max-actions", help="Action cap per run (a run at the cap fails)."),
    max_failures: int = typer.Option(10, "--max-failures", help="Consecutive failed actions that end a run."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the full report as JSON here."),
    seed: int = typer.Option(0, "--seed", help="Seed of the pose jitter and random scenes."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Greedy policy in the simulator: completion, grasp success and action efficiency (%)."""
    from rich.console import Console
    from rich.table import Table

    from ..sim.evaluate import evaluate

    guard(inputs=list(models), outputs={"--json": (json_path, ".json"), "--png": (png_path, ".png")}, seed=seed)
    if random is not None and scenarios is not None:
        raise EdgeqError("give --scenarios or --random, not both")
    options = dict(scenarios=_scenario_arg(scenarios), runs=runs, random=random, max_actions=max_actions,
                   max_failures=max_failures, seed=seed, progress=progress)
    if compare:
        return _compare(models, backend, options, json_path, png_path)
    if len(models) != 1:
        raise EdgeqError(f"give one model ({len(models)} given); to evaluate several side by side add --compare")
    report = evaluate(models[0], backend=backend, **options)
    table = Table(title=f"edgeq evaluate {report.model} ({backend})")
    for col in ("scenario", "runs", "completion %", "grasp success %", "action efficiency %"):
        table.add_column(col, justify="left" if col == "scenario" else "right")
    rows = report.rows()
    for i, row in enumerate(rows):
        table.add_row(*row, end_section=i == len(rows) - 2)
    console = Console()
    console.print(table)
    t = report.timing()
    fmt = {k: ("-" if v is None else f"{v:.1f}") for k, v in t.items()}
    console.print(
        f"median ms per step: heightmap {fmt['heightmap_ms']}, policy {fmt['policy_ms']}, "
        f"sim {fmt['sim_ms']} (push {fmt['push_ms']}, grasp {fmt['grasp_ms']}); "
        f"{int(t['steps'] or 0)} steps; runs end at {report.config['max_actions']} actions or "
        f"{report.config['max_failures']} consecutive failures"
    )
    console.print(report.pushes_text())
    if json_path is not None:
        console.print(f"wrote {report.save_json(json_path)}")


def _compare(models: List[str], backend: str, options: Dict[str, Any], json_path: Optional[Path],
             png_path: Optional[Path]) -> None:
    """``evaluate --compare``: the table of every model and of the paired differences."""
    from rich.console import Console
    from rich.table import Table

    from ..sim.compare import LABELS, METRICS, compare

    result = compare(models, backend=backend, **options)
    cfg = result.reports[0].config
    table = Table(title=f"edgeq evaluate --compare ({backend}; same scenarios and seeds, "
                        f"{cfg['runs']} run(s) each; std over scenarios, paired SE over runs)")
    table.add_column("model")
    for m in METRICS:
        table.add_column(LABELS[m], justify="right")
    rows = result.rows()
    for i, row in enumerate(rows):
        table.add_row(*row, end_section=i == len(models) - 1)
    console = Console()
    console.print(table)
    for name, rep in zip(result.labels(), result.reports):
        console.print(f"{name}: {rep.pushes_text()}")
    if json_path is not None:
        console.print(f"wrote {result.save_json(json_path)}")
    png = png_path or (json_path.with_suffix(".png") if json_path is not None else None)
    if png is not None:
        console.print(f"wrote {result.save_png(png)}")


def show_cmd(
    out: Path = typer.Option(..., "--out", "-o", help="Folder for the PNGs."),
    scenario: Optional[str] = typer.Option(None, "--scenario", help="Scenario name or file."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Random scene with this seed (default 0)."),
    num_objects: int = typer.Option(10, "--objects", help="Blocks in a random scene."),
    model: Optional[str] = typer.Option(None, "--model", help="Also save its push/grasp Q maps and action."),
    backend: str = typer.Option("auto", "--backend", "-b", help="Runtime backend for --model."),
) -> None:
    """Save PNGs of a scene: camera view, colour and depth heightmaps, Q maps with --model."""
    from ..sim import SimEnv
    from ..sim.show import save_views

    guard(inputs=[model], outputs={"--out": (out, DIR)}, seed=seed, counts={"--objects": (num_objects, 1, 100)})
    if scenario is not None and seed is not None:
        raise EdgeqError("give --scenario or --seed, not both")
    policy: Any = None
    if model is not None:
        from ..runtime.runtime import Runtime

        policy = Runtime(model, backend=backend)
    with SimEnv(seed=0 if seed is None else seed, num_objects=num_objects) as env:
        if scenario is not None:
            env.load_scenario(scenario)
        else:
            env.reset()
        paths = save_views(env, out, policy)
    for name, path in paths.items():
        typer.echo(f"{name}: {path}")


def register(app: typer.Typer) -> None:
    """Add ``evaluate`` and the ``sim`` group (``sim show``) to the edgeq app."""
    app.command("evaluate")(evaluate_cmd)
    sim_app = typer.Typer(help="The PyBullet tabletop simulator.", no_args_is_help=True, add_completion=False)
    sim_app.command("show")(show_cmd)
    app.add_typer(sim_app, name="sim")
