"""`edgeq bench`, `edgeq backends`: the runtime's commands."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Dict, Optional, Tuple

import typer

from .guard import DIR, guard


def bench_cmd(
    backend: Optional[str] = typer.Option(None, "--backend", "-b", help="Backends, comma-separated; NAME:KEY=VALUE sets a backend option (ort-int8:spin=1, openvino:pin=1), NAME@ARCH gives one its own zoo model (vpg-loop@vpg)."),
    model: Optional[Path] = typer.Option(None, "--model", help="Checkpoint (.pt) or ONNX file to bench."),
    arch: Optional[str] = typer.Option(None, "--arch", help="Zoo model from initial weights (exported and quantized on the fly)."),
    steps: int = typer.Option(100, "--steps", help="Timed steps per backend (in interleaved rounds)."),
    per_round: int = typer.Option(5, "--per-round", help="Steps per backend per round (rounds = steps / per-round)."),
    warmup: int = typer.Option(10, "--warmup", help="Untimed steps first."),
    steps_slow: int = typer.Option(3, "--steps-slow", help="Timed steps for a backend whose first step takes > --slow-s."),
    slow_s: float = typer.Option(2.0, "--slow-s", help="Seconds for the first step beyond which a backend counts as slow."),
    threads: Optional[int] = typer.Option(None, "--threads", help="Threads per backend [default: the cores this process may use]."),
    load: int = typer.Option(0, "--load", help="CPU-bound competitor processes, run in every other phase of each round: slowdown and p99/p50 under load."),
    peers: bool = typer.Option(False, "--peers", help="Add torch fp32 / torch bf16 / ORT fp32 / VPG loop / edgeq INT8 and the int8 peak, with the headline ratios."),
    compare: Optional[Tuple[Path, Path]] = typer.Option(None, "--compare", help="Two bench JSON files, OLD NEW: print their ratio table (new/old) and exit."),
    soak: Optional[int] = typer.Option(None, "--soak", help="Soak: this many steps of --model on --backend (one), RSS and latency drift."),
    seed: int = typer.Option(0, "--seed", help="Seed of the heightmaps and of --arch weights."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the figures as JSON."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Write a bar chart PNG (step ms, log scale, Hz, load)."),
    cache: Path = typer.Option(Path("export") / "bench", "--cache", help="Folder for the models made on the fly."),
) -> None:
    """Time FULL decision steps (heightmap in, action out) per backend, interleaved, with the load recorded."""
    from ..bench import format_table, run_bench, write_json, write_plot
    from ..errors import EdgeqError

    compare = tuple(p for p in compare if p is not None) if compare else None  # type: ignore[assignment]
    guard(inputs=[model] + list(compare or []),
          outputs={"--json": (json_path, ".json"), "--plot": (plot, ".png"), "--cache": (cache, DIR)},
          seed=seed, counts={"--steps": (steps, 1, 10**7), "--warmup": (warmup, 0, 10**7), "--steps-slow": (steps_slow, 1, 10**7),
                             "--load": (load, 0, 64), "--soak": (soak, 1, 10**9), "--per-round": (per_round, 1, 10**7)})
    if compare:
        from ..bench.report import format_compare

        typer.echo(format_compare(compare[0], compare[1]))
        return
    if soak is not None:
        _soak(model, backend, soak, threads, seed, json_path)
        return
    if peers:
        from ..bench.peers import peer_backends

        backend = peer_backends(backend or "")
    if not backend:
        raise EdgeqError("give --backend NAMES (e.g. ort-int8,openvino), --peers, --soak N or --compare OLD NEW")
    progress, close = _progress()
    try:
        report = run_bench(backend, model=model, arch=arch, steps=steps, warmup=warmup, steps_slow=steps_slow,
                           slow_s=slow_s, threads=threads, seed=seed, cache_dir=cache, progress=progress,
                           log=lambda m: typer.echo(m, err=True), per_round=per_round, load=load)
        if peers:
            from ..bench.peak import int8_peak
            from ..bench.peers import headline

            typer.echo("int8 peak: OpenVINO int8 convolutions", err=True)
            peak = int8_peak(threads=threads)
            report.extra["int8_peak"] = peak
            report.extra["headline"] = headline(report, peak)
    finally:
        close()
    typer.echo(format_table(report))
    if json_path is not None:
        typer.echo(f"wrote {write_json(report, json_path)}")
    if plot is not None:
        typer.echo(f"wrote {write_plot(report, plot)}")


def _progress() -> Tuple[Callable[[str, int, int], None], Callable[[], None]]:
    """A progress callback that shows one bar per phase name, and its closer."""
    from ..progress import progress_bar

    state: Dict[str, Any] = {"name": None, "bar": None, "cm": None, "done": 0}

    def progress(name: str, done: int, total: int) -> None:
        if state["name"] != name:
            close()
            state["cm"] = progress_bar(f"{name:<14}", total)
            state["bar"], state["name"], state["done"] = state["cm"].__enter__(), name, 0
        state["bar"](done - state["done"])  # callers may report every n-th step
        state["done"] = done

    def close() -> None:
        if state["cm"] is not None:
            state["cm"].__exit__(None, None, None)
            state["cm"] = None

    return progress, close


def _soak(model: Optional[Path], backend: Optional[str], steps: int, threads: Optional[int], seed: int,
          json_path: Optional[Path]) -> None:
    import json

    from ..bench.soak import format_soak, soak
    from ..errors import EdgeqError
    from ..fileio import atomic_write_text

    if model is None:
        raise EdgeqError("--soak needs --model FILE (an .onnx or .pt the runtime loads)")
    if backend is not None and "," in backend:
        raise EdgeqError(f"--soak runs one backend, got '{backend}'")
    progress, close = _progress()
    try:
        report = soak(model, steps, backend or "auto", threads, window=min(1000, max(100, steps // 10)),
                      warmup=min(500, steps // 10), seed=seed, progress=progress)
    finally:
        close()
    typer.echo(format_soak(report))
    if json_path is not None:
        atomic_write_text(json_path, json.dumps(report, indent=2) + "\n")
        typer.echo(f"wrote {json_path}")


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
