"""`edgeq bench`, `edgeq backends`: the runtime's commands."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .guard import DIR, guard


def bench_cmd(
    backend: str = typer.Option(..., "--backend", "-b", help="Backends, comma-separated; NAME@ARCH gives one its own zoo model (e.g. vpg-loop@vpg)."),
    model: Optional[Path] = typer.Option(None, "--model", help="Checkpoint (.pt) or ONNX file to bench."),
    arch: Optional[str] = typer.Option(None, "--arch", help="Zoo model from initial weights (exported and quantized on the fly)."),
    steps: int = typer.Option(100, "--steps", help="Timed steps per backend."),
    warmup: int = typer.Option(10, "--warmup", help="Untimed steps first."),
    steps_slow: int = typer.Option(3, "--steps-slow", help="Timed steps for a backend whose first step takes > --slow-s."),
    slow_s: float = typer.Option(2.0, "--slow-s", help="Seconds for the first step beyond which a backend counts as slow."),
    threads: Optional[int] = typer.Option(None, "--threads", help="Threads per backend [default: the library's]."),
    seed: int = typer.Option(0, "--seed", help="Seed of the heightmaps and of --arch weights."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the figures as JSON."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Write a bar chart PNG (step ms, log scale, Hz)."),
    cache: Path = typer.Option(Path("export") / "bench", "--cache", help="Folder for the models made on the fly."),
) -> None:
    """Time FULL decision steps (heightmap in, action out) per backend on realistic heightmaps."""
    from ..bench import format_table, run_bench, write_json, write_plot
    from ..progress import progress_bar

    guard(inputs=[model], outputs={"--json": (json_path, ".json"), "--plot": (plot, ".png"), "--cache": (cache, DIR)},
          seed=seed, counts={"--steps": (steps, 1, 10**7), "--warmup": (warmup, 0, 10**7), "--steps-slow": (steps_slow, 1, 10**7)})
    state = {"name": None, "bar": None, "cm": None}

    def progress(name: str, done: int, total: int) -> None:
        if state["name"] != name:
            if state["cm"] is not None:
                state["cm"].__exit__(None, None, None)
            state["cm"] = progress_bar(f"{name:<10}", total)
            state["bar"], state["name"] = state["cm"].__enter__(), name
        state["bar"](1)

    try:
        report = run_bench(backend, model=model, arch=arch, steps=steps, warmup=warmup, steps_slow=steps_slow,
                           slow_s=slow_s, threads=threads, seed=seed, cache_dir=cache, progress=progress,
                           log=lambda m: typer.echo(m, err=True))
    finally:
        if state["cm"] is not None:
            state["cm"].__exit__(None, None, None)
    typer.echo(format_table(report))
    if json_path is not None:
        typer.echo(f"wrote {write_json(report, json_path)}")
    if plot is not None:
        typer.echo(f"wrote {write_plot(report, plot)}")


def backends_cmd(
    explain: bool = typer.Option(False, "--explain", help="Say why each backend can or cannot start here, and what auto picks."),
) -> None:
    """List the backends: name, whether it can start here (or the extra to install), what it runs."""
    from ..runtime.backends import explain as explain_lines
    from ..runtime.backends import install_hint, list_backends

    if explain:
        for line in explain_lines():
            typer.echo(line)
        return
    for b in list_backends():
        why = b.why_not()
        mark = "yes" if why is None else f"no ({install_hint(b)})" if not b.available() else f"no ({why})"
        typer.echo(f"{b.name:<10} {'/'.join(b.suffixes):<13} available: {mark:<36} {b.description}")


def register(app: typer.Typer) -> None:
    app.command("bench")(bench_cmd)
    app.command("backends")(backends_cmd)
