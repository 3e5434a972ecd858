"""`edgeq bench`, `edgeq backends`: the runtime's commands."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Dict, Optional, Tuple

import typer

from .common import (
    backend_option,
    json_option,
    library_options,
    plot_option,
    report_option,
    report_outputs,
    seed_option,
    threads_option,
)
from .guard import DIR, guard


def bench_cmd(
    model: Optional[Path] = typer.Argument(None, help="Checkpoint (.pt) or ONNX file to bench (or --arch)."),
    arch: Optional[str] = typer.Option(
        None,
        "--arch",
        help="Zoo model from initial weights, instead of MODEL (exported, and with --quantize "
        "quantized, on the fly).",
    ),
    backend: str = backend_option(
        "Backends, comma-separated (auto: the default Runtime here, the fastest backend that starts "
        "and, on an INT8 file with a twin, its faster exact path); NAME:KEY=VALUE sets a backend "
        "option (ort-int8:spin=1, openvino:pin=1), NAME@MODEL gives one its own model (vpg-loop@vpg, "
        "ort-int8@m.int8.onnx)."
    ),
    refine_rows: Optional[str] = typer.Option(
        None,
        "--refine-rows",
        help="Also time each refined INT8 entry this way, beside its default (refined) row: a list of "
        "auto|cells|adaptive|twin|0|K (default 0,twin: plain INT8 and the fp32 twin alone, so the "
        "cheapest exact path is in the same interleaved run; none: no extra rows); one entry's own "
        "mode: NAME:refine=K.",
    ),
    quantize: bool = typer.Option(
        False,
        "--quantize",
        help="Allow an INT8 copy of an fp32 model for INT8-only backends (64 synthetic tabletops); without "
        "it they need an INT8 file.",
    ),
    steps: int = typer.Option(100, "--steps", help="Timed steps per backend (in interleaved rounds)."),
    per_round: int = typer.Option(
        5, "--per-round", help="Steps per backend per round (rounds = steps / per-round)."
    ),
    warmup: int = typer.Option(10, "--warmup", help="Untimed steps first."),
    steps_slow: int = typer.Option(
        3,
        "--steps-slow",
        help="Timed steps for a backend whose first step takes > --slow-s (marked in the table and JSON).",
    ),
    slow_s: float = typer.Option(
        2.0, "--slow-s", help="Seconds for the first step beyond which a backend counts as slow."
    ),
    threads: Optional[int] = threads_option("Threads per backend [default: the cores this process may use]."),
    load: int = typer.Option(
        0,
        "--load",
        help="CPU-bound competitor processes, run in every other phase of each round: slowdown and "
        "p99/p50 under load.",
    ),
    peers: bool = typer.Option(
        False,
        "--peers",
        help="Add torch fp32 / torch bf16 / ORT fp32 / VPG loop / edgeq INT8 and the int8 peak, with the "
        "headline ratios (implies --quantize).",
    ),
    compare: Optional[Tuple[Path, Path]] = typer.Option(
        None, "--compare", help="Two bench JSON files, OLD NEW: print their ratio table (new/old) and exit."
    ),
    soak: Optional[int] = typer.Option(
        None, "--soak", help="Soak: this many steps of MODEL on --backend (one), RSS and latency drift."
    ),
    seed: int = seed_option("Seed of the heightmaps and of --arch weights."),
    output: Optional[Path] = report_option(as_json=" (the figures)", as_text=" (the table)"),
    json_path: Optional[Path] = json_option("the figures"),
    plot: Optional[Path] = plot_option(
        "Write a bar chart PNG (step ms, p99, Hz, loaded medians; model, backends, steps, machine, load)."
    ),
    cache: Path = typer.Option(
        Path("export") / "bench", "--cache", help="Folder for the models made on the fly."
    ),
) -> None:
    """Time FULL decision steps (heightmap in, action out) per backend, interleaved, with the load
    recorded."""
    from ..bench import format_table, run_bench, write_plot
    from ..errors import EdgeqError
    from . import preflight
    from .common import finish, json_target

    compare = tuple(p for p in compare if p is not None) if compare else None  # type: ignore[assignment]
    guard(
        inputs=[model] + list(compare or []),
        outputs={**report_outputs(output, json_path), "--plot": (plot, ".png"), "--cache": (cache, DIR)},
        seed=seed,
        counts={
            "--steps": (steps, 1, 10**7),
            "--warmup": (warmup, 0, 10**7),
            "--steps-slow": (steps_slow, 1, 10**7),
            "--load": (load, 0, 64),
            "--soak": (soak, 1, 10**9),
            "--per-round": (per_round, 1, 10**7),
        },
    )
    if compare:
        from ..bench.render import format_compare

        typer.echo(format_compare(compare[0], compare[1]))
        return
    preflight.plot(plot)
    if soak is not None:
        _soak(
            model,
            backend,
            soak,
            threads,
            seed,
            json_target(json_path) or (output if output and output.suffix == ".json" else None),
        )
        return
    if (model is None) == (arch is None):
        raise EdgeqError("give exactly one of MODEL (a .onnx, .pt or .engine file) or --arch NAME")
    if peers:
        from ..bench.peers import peer_backends

        backend = peer_backends("" if backend == "auto" else backend)
        quantize = True
    from ..bench.run import BenchOptions

    rows = (refine_rows,) if refine_rows is not None else None
    options = library_options(BenchOptions, locals(), refine_rows=rows).check()
    backend = check_bench(backend, options, log=lambda m: typer.echo(m, err=True))
    progress, close = bench_progress()
    try:
        report = run_bench(backend, options, progress=progress, log=lambda m: typer.echo(m, err=True))
        if peers:
            from ..bench.peak import int8_peak
            from ..bench.peers import headline

            typer.echo("int8 peak: OpenVINO int8 convolutions", err=True)
            peak = int8_peak(threads=threads)
            report.extra["int8_peak"] = peak
            report.extra["headline"] = headline(report, peak)
    finally:
        close()
    finish(format_table(report), report.to_dict(), json_path, output)
    if plot is not None:
        typer.echo(f"wrote {write_plot(report, plot)}")


def check_bench(backend: str, options: Any, log: Any) -> str:
    """:func:`edgeq.bench.checks.check_bench` with the command line's check that each backend can
    start here (:func:`edgeq.cli.preflight.backends`)."""
    from ..bench.checks import check_bench as check
    from . import preflight

    return check(backend, options, log, can_start=preflight.backends)


def bench_progress() -> Tuple[Callable[[str, int, int], None], Callable[[], None]]:
    """A progress callback that shows one bar per phase name, and its closer."""
    from ..bench.run import phase_progress

    return phase_progress()


def _soak(
    model: Optional[Path],
    backend: Optional[str],
    steps: int,
    threads: Optional[int],
    seed: int,
    json_path: Optional[Path],
) -> None:
    import json

    from ..bench.soak import SoakOptions, format_soak, soak
    from ..errors import EdgeqError
    from ..fileio import atomic_write_text

    if model is None:
        raise EdgeqError("--soak needs MODEL (an .onnx or .pt the runtime loads)")
    if backend is not None and "," in backend:
        raise EdgeqError(f"--soak runs one backend, got '{backend}'")
    from . import preflight

    preflight.backends([backend or "auto"])
    progress, close = bench_progress()
    try:
        window, warmup = min(1000, max(100, steps // 10)), min(500, steps // 10)
        options = SoakOptions(steps, backend or "auto", threads, window=window, warmup=warmup, seed=seed)
        report = soak(model, options, progress)
    finally:
        close()
    typer.echo(format_soak(report))
    if json_path is not None:
        atomic_write_text(json_path, json.dumps(report, indent=2) + "\n")
        typer.echo(f"wrote {json_path}")


def backends_cmd(
    explain: bool = typer.Option(
        False, "--explain", help="Say why each backend can or cannot start here, and what auto picks."
    ),
    output: Optional[Path] = report_option("the list"),
    json_path: Optional[Path] = json_option("the backends"),
) -> None:
    """List the backends: name, whether it can start here (or the extra to install), what it runs."""
    from ..runtime.backends import BACKENDS, install_hint
    from ..runtime.backends import explain as explain_lines
    from .common import finish

    guard(outputs=report_outputs(output, json_path))
    lines, rows = [], []
    for b in BACKENDS:
        why = b.why_not()
        mark = "yes" if why is None else f"no ({install_hint(b)})" if not b.available() else f"no ({why})"
        lines.append(f"{b.name:<10} {'/'.join(b.suffixes):<13} available: {mark:<36} {b.description}")
        rows.append(
            {
                "name": b.name,
                "can_start": why is None,
                "why_not": why,
                "install": install_hint(b),
                "files": list(b.suffixes),
                "precisions": list(b.precisions),
                "float_layers": b.float_precision(),
                "description": b.description,
            }
        )
    data: Dict[str, Any] = {"backends": rows}
    if explain:
        lines = explain_lines()
        data["explain"] = lines
    finish("\n".join(lines), data, json_path, output)


def register(app: typer.Typer) -> None:
    app.command("bench")(bench_cmd)
    app.command("backends")(backends_cmd)
