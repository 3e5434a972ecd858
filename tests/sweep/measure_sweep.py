"""The targets of docs/sweeps.md, measured (a benchmark, not a test: pytest does not collect it).

    python tests/sweep/measure_sweep.py overhead [--iterations 200] [--pairs 2] [--folder DIR]
    python tests/sweep/measure_sweep.py scaling [--iterations 200] [--folder DIR]

overhead: one trial (fcn-80-3l, VPG scheme, 1 torch thread) done directly and through `edgeq sweep`,
in interleaved pairs (direct, sweep, direct, sweep ...), each in a fresh process, so both pay a
cold start. The same work on both sides: training, then the ONNX export every sweep trial does
(`edgeq.export.export_onnx` of `models/latest.pt`, its parity check included); no other stage.

- direct: a process that times ``train(config, folder)`` + ``export_onnx`` (``call_s``);
  ``process_s`` is the whole process (interpreter start, imports).
- sweep: ``python -m edgeq sweep ONE.yaml -o DIR --no-progress``; ``wall_s`` is the study's wall
  time from ``summary.json`` (Ray start, Tune, the trial's worker and its imports, reports,
  checkpoints, Ray shutdown), ``ray_start_s`` / ``ray_stop_s`` its parts paid once per study;
  ``process_s`` the whole command (imports, study checks, the report).

Shares of the direct ``call_s`` of the same pair: ``study`` = (sweep wall_s - call_s), all that a
one-trial study adds; ``per_trial`` = that less Ray's start and shutdown (paid once per study, not
per trial); ``command`` = the two whole processes. The load averages before each run and the CPU
are printed with the figures; medians and the range over the pairs.

scaling: the training stage of 2 trials (seeds 0 and 1) through `edgeq sweep`, one at a time
(``max-concurrent: 1``) and both at once; ratio of the wall times, parallel / serial.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List

import yaml

TRAIN = {"arch": "fcn-80-3l", "target_network": False, "replay_refresh_targets": False, "snapshot_every": 0}


def cpu() -> Dict[str, Any]:
    info: Dict[str, Any] = {}
    with open("/proc/cpuinfo", encoding="utf-8") as f:
        for line in f:
            key, _, value = line.partition(":")
            key = key.strip()
            if key in ("model name", "cpu family", "model") and key not in info:
                info[key] = value.strip()
            if key == "flags":
                flags = value.split()
                info["avx2"], info["avx512f"] = "avx2" in flags, "avx512f" in flags
                break
    info["usable_cores"] = len(os.sched_getaffinity(0))
    return info


def load() -> List[float]:
    return [round(x, 2) for x in os.getloadavg()]


def direct_child(folder: Path, train: Dict[str, Any]) -> None:
    """The direct run, in this (fresh) process: train, then export; prints its times."""
    from edgeq.export import export_onnx
    from edgeq.models import checkpoint
    from edgeq.train import TrainConfig
    from edgeq.train import train as run_train

    config = TrainConfig(**train)
    t = time.perf_counter()
    run_train(config, folder, progress=False)
    t_train = time.perf_counter() - t
    export_onnx(folder / "models" / "latest.pt", folder / "model.onnx")
    call = time.perf_counter() - t
    meta = checkpoint.load(folder / "models" / "latest.pt").meta
    print(
        json.dumps({"call_s": call, "train_s": t_train, "export_s": call - t_train, "loop_s": meta["wall_s"]})
    )


def run_direct(folder: Path, train: Dict[str, Any]) -> Dict[str, Any]:
    before = load()
    t = time.perf_counter()
    out = subprocess.run(
        [sys.executable, __file__, "_direct", str(folder), json.dumps(train)],
        check=True,
        capture_output=True,
        text=True,
    )
    row = {"load_before": before, "process_s": time.perf_counter() - t}
    row.update(json.loads(out.stdout.strip().splitlines()[-1]))
    return row


def study_file(folder: Path, name: str, train: Dict[str, Any], seeds: list, concurrent: int) -> Path:
    path = folder / f"{name}.yaml"
    body = {
        "name": name,
        "grid": {"seed": seeds},
        "train": train,
        "resources": {"max-concurrent": concurrent},
    }
    path.write_text(yaml.safe_dump(body), encoding="utf-8")
    return path


def run_sweep(folder: Path, path: Path) -> Dict[str, Any]:
    before = load()
    t = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "edgeq", "sweep", str(path), "-o", str(folder), "--no-progress"],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    row: Dict[str, Any] = {"load_before": before, "process_s": time.perf_counter() - t}
    summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    assert not summary["errors"], summary["errors"]
    row.update({k: summary[k] for k in ("wall_s", "ray_start_s", "ray_stop_s")})
    trials = {}
    for name in summary["trials"]:
        rec = json.loads((folder / "trials" / name / "sweep" / "trial.json").read_text(encoding="utf-8"))
        (attempt,) = rec["attempts"]
        trials[name] = {
            "trial_s": rec["finished"] - attempt["started"],  # the worker's run_trial, after its imports
            "loop_s": rec["stages"]["train"]["wall_s"],
            "export_s": rec["stages"]["export"]["seconds"],
        }
    row["trials"] = trials
    return row


def spread(values: List[float]) -> Dict[str, float]:
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def overhead(a: argparse.Namespace, out: Dict[str, Any]) -> None:
    train = {**TRAIN, "iterations": a.iterations, "threads": 1, "seed": 0}
    path = study_file(a.folder, "one", {k: v for k, v in train.items() if k != "seed"}, [0], 1)
    pairs = []
    for i in range(a.pairs):
        d = run_direct(a.folder / f"direct-{i}", train)
        print(f"pair {i}: direct {d['call_s']:.1f} s (load {d['load_before']})", file=sys.stderr, flush=True)
        s = run_sweep(a.folder / f"sweep-{i}", path)
        print(f"pair {i}: sweep {s['wall_s']:.1f} s (load {s['load_before']})", file=sys.stderr, flush=True)
        (trial,) = s["trials"].values()
        per_trial = s["wall_s"] - s["ray_start_s"] - s["ray_stop_s"]
        pairs.append(
            {
                "direct": d,
                "sweep": s,
                "study_share": (s["wall_s"] - d["call_s"]) / d["call_s"],
                "per_trial_share": (per_trial - d["call_s"]) / d["call_s"],
                "command_share": (s["process_s"] - d["process_s"]) / d["process_s"],
                # the sweep's wall less Ray's start and stop less the trial's own run: Tune, the worker's
                # start and imports; and the trial's own run against the direct call (same work)
                "tune_and_worker_s": per_trial - trial["trial_s"],
                "trial_minus_direct_s": trial["trial_s"] - d["call_s"],
                "loop_ratio": trial["loop_s"] / d["loop_s"],
            }
        )
    out["pairs"] = pairs
    keys = ("study_share", "per_trial_share", "command_share", "tune_and_worker_s", "trial_minus_direct_s")
    out["summary"] = {k: spread([p[k] for p in pairs]) for k in (*keys, "loop_ratio")}
    for side, k in (
        ("direct", "call_s"),
        ("direct", "process_s"),
        ("sweep", "wall_s"),
        ("sweep", "process_s"),
    ):
        out["summary"][f"{side}_{k}"] = spread([p[side][k] for p in pairs])
    for k in ("ray_start_s", "ray_stop_s"):
        out["summary"][k] = spread([p["sweep"][k] for p in pairs])


def scaling(a: argparse.Namespace, out: Dict[str, Any]) -> None:
    train = {**TRAIN, "iterations": a.iterations, "threads": 1}
    serial = run_sweep(a.folder / "serial", study_file(a.folder, "serial", train, [0, 1], 1))
    parallel = run_sweep(a.folder / "parallel", study_file(a.folder, "parallel", train, [0, 1], 2))
    out.update(serial=serial, parallel=parallel, ratio=parallel["wall_s"] / serial["wall_s"])


def main() -> None:
    if sys.argv[1:2] == ["_direct"]:
        return direct_child(Path(sys.argv[2]), json.loads(sys.argv[3]))
    ap = argparse.ArgumentParser()
    ap.add_argument("part", choices=("overhead", "scaling"))
    ap.add_argument("--iterations", type=int, default=200)
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--folder", type=Path, default=Path(tempfile.gettempdir()) / "edgeq-measure-sweep")
    a = ap.parse_args()
    if a.folder.exists():
        shutil.rmtree(a.folder)
    a.folder.mkdir(parents=True)
    out: Dict[str, Any] = {"part": a.part, "iterations": a.iterations, "cpu": cpu(), "load_start": load()}
    (overhead if a.part == "overhead" else scaling)(a, out)
    out["load_end"] = load()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
