"""Ship a trained checkpoint into the model zoo folder, with its README and training curves."""

from __future__ import annotations

import math
import platform
import shutil
from pathlib import Path
from typing import Optional

from ..errors import EdgeqError
from ..fileio import PathLike, atomic_path, atomic_write_text, file_sha256
from ..models import checkpoint
from .config import TrainConfig
from .plot import plot_run


def train_command(config: TrainConfig, run_name: str) -> str:
    """The `edgeq train` command line that reproduces ``config`` (other fields as ``--set``)."""
    cmd = (
        f"edgeq train --arch {config.arch} --iterations {config.iterations} --seed {config.seed} "
        f"--objects {config.num_objects} --threads {config.threads} --out runs/{run_name}"
    )
    default = TrainConfig(arch=config.arch)
    cli = {
        "arch",
        "iterations",
        "seed",
        "num_objects",
        "threads",
        "checkpoint_every",
        "log_every",
        "snapshot_every",
    }
    other = [
        f" --set {k}={str(v).lower() if isinstance(v, bool) else v}"
        for k, v in config.to_dict().items()
        if k not in cli and v != getattr(default, k)
    ]
    return cmd + "".join(other)


def _pct(v: Optional[float]) -> str:
    return "n/a" if v is None or math.isnan(float(v)) else f"{100 * float(v):.1f}%"


def ship(source: PathLike, run_dir: PathLike, zoo_dir: PathLike, machine: Optional[str] = None) -> Path:
    """Copy checkpoint ``source`` of training run ``run_dir`` to ``zoo_dir/<arch>.pt`` and write
    ``zoo_dir/training.png`` and a section of ``zoo_dir/README.md`` describing how it was trained."""
    run_dir, zoo_dir = Path(run_dir), Path(zoo_dir)
    ckpt = checkpoint.load(source)
    meta = ckpt.meta
    if not meta.get("trained") or "config" not in meta:
        raise EdgeqError(f"'{source}' is not an `edgeq train` checkpoint (its meta has no training config)")
    config = TrainConfig.from_dict(meta["config"])
    it = int(meta["iteration"])
    dest = zoo_dir / f"{ckpt.arch}.pt"
    with atomic_path(dest) as tmp:
        shutil.copyfile(source, tmp)
    plot_run(
        run_dir,
        zoo_dir / "training.png",
        config.success_window,
        title=(
            f"{ckpt.arch} on {config.blocks}'s blocks"
            + (f", {100 * config.packed_share:.0f}% packed scenes" if config.packed_share else "")
            + f", {'target network' if config.target_network else 'one forward (VPG)'}, seed {config.seed}: "
            f"{it} training iterations ({Path(run_dir).name})"
        ),
        last=it,
    )
    hours = float(meta.get("wall_s", 0.0)) / 3600.0
    where = machine or f"{platform.machine()} CPU, {config.threads} torch thread(s)"
    success_head = (
        f"running success at iteration {it} (previous {config.success_window} iterations, exploration on)"
    )
    success = f"grasp {_pct(meta.get('grasp_success'))}, push {_pct(meta.get('push_success'))}"
    text = f"""# edgeq model zoo: shipped weights

## `{ckpt.arch}.pt`

{ckpt.arch.upper()} trained from scratch with `edgeq train` (the paper's deep Q-learning, see
docs/training.md) in edgeq's PyBullet simulator.

| | |
|---|---|
| training command | `{train_command(config, run_dir.name)}` |
| seed | {config.seed} |
| iterations | {it} (of {config.iterations} planned; this is the checkpoint at iteration {it}) |
| wall time | {hours:.2f} h on {where} |
| {success_head} | {success} |
| sha256 | `{file_sha256(dest)}` |
| size | {dest.stat().st_size / 1e6:.1f} MB (float32 weights, BatchNorm statistics, spec, training meta) |

`training.png`: grasp and push success over the previous {config.success_window} iterations
during training, like the paper's Figure 7 (`edgeq train-plot RUN_DIR`).

Reproduce: run the command above, then `edgeq train-ship runs/{run_dir.name} --checkpoint
runs/{run_dir.name}/models/snapshot-{it:06d}.pt` (or `models/latest.pt`).
"""
    atomic_write_text(zoo_dir / "README.md", text)
    return dest
