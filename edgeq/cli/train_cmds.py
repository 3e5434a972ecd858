"""`edgeq train`, `edgeq train-plot` and `edgeq train-ship`."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Optional

import typer

from .common import (
    finish,
    json_option,
    json_outputs,
    output_option,
    progress_option,
    report_option,
    report_outputs,
    run_dir_argument,
    seed_option,
    threads_option,
)
from .guard import DIR, guard


def train_cmd(
    arch: Optional[str] = typer.Option(
        None, "--arch", help="Zoo model to train (default fcn-160-4l; see `edgeq models`)."
    ),
    iterations: Optional[int] = typer.Option(
        None, "--iterations", help="Total actions to execute (default 2500)."
    ),
    seed: Optional[int] = seed_option("Seed of weights, exploration, replay and scenes (default 0).", None),
    out: Optional[Path] = output_option("Run folder (default runs/<arch>-s<seed>)."),
    resume: bool = typer.Option(
        False, "--resume", help="Continue the run in --out from its last checkpoint."
    ),
    objects: Optional[int] = typer.Option(None, "--objects", help="Blocks per scene (default 10)."),
    threads: Optional[int] = threads_option("torch CPU threads (default 1)."),
    checkpoint_every: Optional[int] = typer.Option(
        None, "--checkpoint-every", help="Iterations between checkpoints (default 50)."
    ),
    progress: bool = progress_option(),
    settings: Optional[List[str]] = typer.Option(
        None,
        "--set",
        help="Any TrainConfig field as FIELD=VALUE (repeatable), e.g. --set target_network=false.",
    ),
    json_path: Optional[Path] = json_option("the run's summary"),
) -> None:
    """Train a Q-network in the simulator (the paper's deep Q-learning); writes a VPG-format run folder."""
    from ..train import TrainConfig, load_run_config, train
    from . import preflight

    guard(outputs={"-o": (out, DIR), **json_outputs(json_path)}, seed=seed)
    preflight.library("torch", "edgeq train")
    preflight.library("pybullet", "edgeq train (the simulator)")
    given = {
        "arch": arch,
        "iterations": iterations,
        "seed": seed,
        "num_objects": objects,
        "threads": threads,
        "checkpoint_every": checkpoint_every,
    }
    given = {k: v for k, v in given.items() if v is not None}
    given.update(_parse_settings(settings or []))
    if resume:
        if out is None:
            from ..errors import EdgeqError

            raise EdgeqError("--resume needs -o/--output RUN_DIR, the run folder to continue")
        config = load_run_config(out).replace(**given)
    else:
        config = TrainConfig(**given)
    run_dir = out or Path("runs") / f"{config.arch}-s{config.seed}"
    preflight.space(
        run_dir,
        (config.iterations // max(1, config.checkpoint_every) + 2) * 6 * 2**20
        + config.iterations * 60 * 2**10,
        f"a {config.iterations}-iteration run (heightmaps, checkpoints)",
    )
    r = train(config, run_dir, resume=resume, progress=progress)
    finish(
        f"trained {r.new_iterations} iterations ({r.iterations} in total) in {r.wall_s:.0f} s, "
        f"{r.ms_per_iteration:.0f} ms/iteration; last {config.success_window}: grasp "
        f"{_pct(r.grasp_success)}, push {_pct(r.push_success)}\ncheckpoint: {r.checkpoint}",
        {
            "run": str(run_dir),
            "checkpoint": str(r.checkpoint),
            "iterations": r.iterations,
            "new_iterations": r.new_iterations,
            "wall_s": r.wall_s,
            "ms_per_iteration": r.ms_per_iteration,
            "grasp_success": r.grasp_success,
            "push_success": r.push_success,
        },
        json_path,
    )


def _parse_settings(items: List[str]) -> Dict[str, Any]:
    """``FIELD=VALUE`` strings as TrainConfig values, typed by the field's default."""
    from dataclasses import fields

    from ..errors import EdgeqError
    from ..train import TrainConfig

    types = {f.name: type(f.default) for f in fields(TrainConfig)}
    out: Dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or name not in types:
            raise EdgeqError(
                f"--set '{item}': expected FIELD=VALUE with FIELD one of {', '.join(sorted(types))}"
            )
        kind = types[name]
        if kind is bool:
            if text.strip().lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise EdgeqError(f"--set '{item}': {name} takes true or false")
            out[name] = text.strip().lower() in ("true", "1", "yes")
            continue
        try:
            out[name] = kind(text)
        except ValueError:
            raise EdgeqError(f"--set '{item}': {name} takes a {kind.__name__}, got {text!r}") from None
    return out


def train_plot_cmd(
    run_dir: Path = run_dir_argument("Training run folder (edgeq or VPG log layout)."),
    output: Optional[Path] = output_option("PNG to write (default RUN_DIR/training.png)."),
    window: int = typer.Option(200, "--window", help="Iterations per success-rate window (paper: 200)."),
    json_path: Optional[Path] = json_option(),
) -> None:
    """Plot grasp and push success over training iterations (the paper's Figure 7) as a PNG."""
    from ..train.plot import plot_run
    from . import preflight

    guard(
        inputs=[run_dir],
        outputs={
            "-o": (output or run_dir / "training.png", ".png"),
            **json_outputs(json_path),
        },
    )
    preflight.library("matplotlib", "edgeq train-plot")
    path = plot_run(run_dir, output or run_dir / "training.png", window)
    finish(f"wrote {path}", {"output": str(path), "window": window}, json_path)


def train_ship_cmd(
    run_dir: Path = run_dir_argument(),
    checkpoint: Optional[Path] = typer.Option(
        None, "--checkpoint", help="Checkpoint to ship (default RUN_DIR/models/latest.pt)."
    ),
    zoo: Path = output_option(
        "Zoo folder to write <arch>.pt, README.md, training.png into.", Path("edgeq/zoo")
    ),
    machine: Optional[str] = typer.Option(
        None, "--machine", help="Where it trained, for the README (default: CPU arch)."
    ),
    json_path: Optional[Path] = json_option(),
) -> None:
    """Ship a trained checkpoint into the zoo folder with its README (command, seed, wall time) and curves."""
    from ..train.ship import ship
    from . import preflight

    guard(
        inputs=[checkpoint or run_dir / "models" / "latest.pt"],
        outputs={"-o": (zoo, DIR), **json_outputs(json_path)},
    )
    preflight.library("matplotlib", "edgeq train-ship (its training.png)")
    dest = ship(checkpoint or run_dir / "models" / "latest.pt", run_dir, zoo, machine)
    files = [dest, dest.parent / "README.md", dest.parent / "training.png"]
    finish(f"wrote {', '.join(map(str, files))}", {"files": [str(f) for f in files]}, json_path)


def _pct(v: float) -> str:
    return "-" if v != v else f"{100 * v:.1f}%"  # NaN: no such action in the window


def train_pushes_cmd(
    run_dir: Path = run_dir_argument(),
    start: int = typer.Option(0, "--from", help="First iteration counted."),
    end: Optional[int] = typer.Option(None, "--to", help="Iteration to stop before (default: all)."),
    output: Optional[Path] = report_option(),
    json_path: Optional[Path] = json_option("the figures"),
) -> None:
    """Do pushes pay off? Scene-change rate of pushes, greedy push share, grasp success after a push."""
    from dataclasses import asdict, is_dataclass

    from ..train.pushes import push_payoff

    guard(inputs=[run_dir], outputs=report_outputs(output, json_path))
    r = push_payoff(run_dir, start, end)
    finish(r.text(), asdict(r) if is_dataclass(r) else dict(vars(r)), json_path, output)


def register(app: typer.Typer) -> None:
    app.command("train")(train_cmd)
    app.command("train-pushes")(train_pushes_cmd)
    app.command("train-plot")(train_plot_cmd)
    app.command("train-ship")(train_ship_cmd)
