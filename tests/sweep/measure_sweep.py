"""The targets of docs/sweeps.md, measured (a benchmark, not a test: pytest does not collect it).

    python tests/sweep/measure_sweep.py [--iterations 200] [--arch fcn-80-3l] [--folder /tmp/swm]

1. scaling: the training stage of 2 trials (seeds 0 and 1) through `edgeq sweep`, one at a time
   (`max-concurrent: 1`) and both at once, wall time of each study; ratio parallel / serial.
2. overhead: one trial's training called directly (`edgeq.train.train`) against the same trial
   through `edgeq sweep` (Ray start, Tune, the worker's start, reports, checkpoints): the
   difference as a share of the direct time.
Prints the machine's CPU and load averages before and after each part.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import yaml


def cpu() -> str:
    with open("/proc/cpuinfo", encoding="utf-8") as f:
        return next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "?")


def study(folder: Path, name: str, train: dict, seeds: list, concurrent: int) -> float:
    from edgeq.sweep import load_study, run_study

    path = folder / f"{name}.yaml"
    path.write_text(
        yaml.safe_dump(
            {
                "name": name,
                "grid": {"seed": seeds},
                "train": train,
                "resources": {"max-concurrent": concurrent},
            }
        ),
        encoding="utf-8",
    )
    s = load_study(path, folder / name)
    summary = run_study(s, echo=lambda line: None, progress=False)
    assert not summary["errors"], summary["errors"]
    return summary


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--iterations", type=int, default=200)
    ap.add_argument("--arch", default="fcn-80-3l")
    ap.add_argument("--folder", type=Path, default=Path("/tmp/swm"))
    a = ap.parse_args()
    if a.folder.exists():
        shutil.rmtree(a.folder)
    a.folder.mkdir(parents=True)
    train = {
        "arch": a.arch,
        "iterations": a.iterations,
        "target_network": False,
        "replay_refresh_targets": False,
        "snapshot_every": 0,
    }
    out = {"cpu": cpu(), "usable_cores": len(os.sched_getaffinity(0)), "train": train}

    from edgeq.train import TrainConfig
    from edgeq.train import train as run_train

    out["load_before"] = os.getloadavg()
    t = time.perf_counter()
    run_train(TrainConfig(**train, seed=0), a.folder / "direct", progress=False)
    out["direct_s"] = time.perf_counter() - t
    one = study(a.folder, "one", train, [0], 1)
    out["one_trial_sweep_s"], out["one_ray_start_s"] = one["wall_s"], one["ray_start_s"]
    out["overhead_share"] = (one["wall_s"] - out["direct_s"]) / out["direct_s"]
    out["load_mid"] = os.getloadavg()
    serial = study(a.folder, "serial", train, [0, 1], 1)
    parallel = study(a.folder, "parallel", train, [0, 1], 2)
    out["serial_s"], out["parallel_s"] = serial["wall_s"], parallel["wall_s"]
    out["ratio"] = parallel["wall_s"] / serial["wall_s"]
    out["load_after"] = os.getloadavg()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
