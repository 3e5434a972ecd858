"""One trial of a study: the library's own stages, in order, in the trial's folder.

``STUDY/trials/<name>/`` is the trainer's VPG-format run folder (``edgeq train --out``); the
other stages write under its ``sweep/``:

- train: :func:`edgeq.train.train` with the run folder as its resume folder (a retried or
  resumed trial continues from ``models/resume.pt``; a run killed before its first checkpoint
  starts again);
- export: :func:`edgeq.export.export_onnx` of ``models/latest.pt`` -> ``sweep/model.onnx``;
- evaluate: :func:`edgeq.sim.evaluate.evaluate` per scenario set -> ``sweep/eval-fp32-<set>.json``;
- calibrate: :func:`edgeq.quant.ptq.calibrate` (policy states, held-out fidelity) ->
  ``sweep/model.int8.onnx``, ``sweep/calibrate.json``, then evaluate of the INT8 file ->
  ``sweep/eval-int8-<set>.json``;
- bench: :func:`edgeq.bench.run_bench` -> ``sweep/bench.json``.

``sweep/trial.json`` records each finished stage (written atomically after it), so a trial that
starts again skips what is done. :func:`tune_trial` is the Ray Tune function trainable around
:func:`run_trial`: it reports the trainer's progress and, at every trainer checkpoint, a Tune
checkpoint holding that iteration's ``models/resume.pt`` and ``models/latest.pt``.

A retry never loses iterations that either resume source holds. Tune registers a checkpoint only
when its driver has processed the report (a save round trip after the worker already wrote the
checkpoint to storage), so a worker killed in between is retried with Tune's previous checkpoint
or none, while the run folder already holds the newer state; and a run folder can lag Tune's
checkpoint when it was lost or rolled back. :func:`resume_source` picks the newer of the two; a
newer Tune checkpoint is copied into the run folder before training continues. Each attempt in
``trial.json`` names both iterations and the source used.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Dict, Optional

from ..errors import EdgeqError
from ..fileio import atomic_write_text

Report = Callable[[Dict[str, Any], Optional[int]], None]  # (metrics, checkpoint iteration or None)
#: What the trainer writes in its run folder (removed when a run died before its first checkpoint).
RUN_PARTS = ("data", "transitions", "models", "info", "config.json", "progress.log", "training.png")
TRIAL_FILE = "trial.json"
#: The Tune checkpoint's marker file, beside copies of :data:`STATE_FILES`.
MARKER = "edgeq-checkpoint.json"
#: The trainer's state a Tune checkpoint carries (under ``models/`` in the run folder).
STATE_FILES = ("resume.pt", "latest.pt")


def trial_dir(study_dir: Path, name: str) -> Path:
    return Path(study_dir) / "trials" / name


def read_trial(folder: Path) -> Dict[str, Any]:
    path = Path(folder) / "sweep" / TRIAL_FILE
    if not path.is_file():
        return {}
    return json.loads(path.read_text(encoding="utf-8"))


class _Record:
    """``sweep/trial.json``: the trial's config, attempts and finished stages."""

    def __init__(self, folder: Path, spec: Dict[str, Any]) -> None:
        self.path = folder / "sweep" / TRIAL_FILE
        self.data = read_trial(folder) or {
            "format": "edgeq-sweep-trial",
            "version": 1,
            "name": spec["name"],
            "group": spec.get("group"),
            "train": spec["train"],
            "varies": spec.get("varies", {}),
            "status": "running",
            "attempts": [],
            "stages": {},
        }

    def done(self, stage: str) -> bool:
        return stage in self.data["stages"]

    def save(self) -> None:
        atomic_write_text(self.path, json.dumps(self.data, indent=2, default=str) + "\n")

    def stage(self, name: str, result: Dict[str, Any]) -> None:
        self.data["stages"][name] = result
        self.save()


def _resume_iteration(run_dir: Path) -> Optional[int]:
    """Iterations held by the run's resume state, or None when it has none."""
    path = run_dir / "models" / "resume.pt"
    if not path.is_file():
        return None
    import torch

    return int(torch.load(path, map_location="cpu", weights_only=True)["iteration"])


def _clear_run(run_dir: Path) -> None:
    for part in RUN_PARTS:
        p = run_dir / part
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def run_trial(
    spec: Dict[str, Any],
    stages: Dict[str, Dict[str, Any]],
    study_dir: Path,
    report: Optional[Report] = None,
    attempt: Optional[Dict[str, Any]] = None,
) -> Dict[str, Any]:
    """Run (or finish) trial ``spec`` of the study in ``study_dir``; returns its record.
    ``attempt``: what the engine knows about this start (e.g. the Tune checkpoint it restored)."""
    from ..train import TrainConfig

    report = report or (lambda metrics, ckpt: None)
    folder = trial_dir(study_dir, spec["name"])
    record = _Record(folder, spec)
    config = TrainConfig.from_dict(spec["train"])
    if record.data.get("status") == "done":  # finished before the driver died, unknown to Tune's saved state
        report({"stage": "done", "done": True}, None)
        return record.data
    record.data["attempts"].append(
        {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": time.time(),
            "resumed_from": _resume_iteration(folder),
            **(attempt or {}),
        }
    )
    record.data["status"] = "running"
    record.save()
    out = folder / "sweep"

    if not record.done("train"):
        _train(config, folder, record, report)
    latest = folder / "models" / "latest.pt"
    fp32 = out / "model.onnx"
    if not record.done("export"):
        report({"stage": "export"}, None)
        from ..export import export_onnx

        t = time.perf_counter()
        r = export_onnx(latest, fp32)
        record.stage(
            "export",
            {
                "path": str(fp32.relative_to(folder)),
                "seconds": time.perf_counter() - t,
                "parity_max_abs": getattr(r.parity, "max_abs", None),
            },
        )
    ev = stages.get("evaluate")
    if ev is not None and not record.done("evaluate-fp32"):
        backend = ev.get("backend", "ort-fp32")
        model = latest if backend == "torch" else fp32
        record.stage("evaluate-fp32", _evaluate(model, backend, ev, out, "fp32", report))
    cal = stages.get("calibrate")
    int8 = out / "model.int8.onnx"
    if cal is not None and not record.done("calibrate"):
        record.stage("calibrate", _calibrate(fp32, int8, cal, out, report))
    if cal is not None and ev is not None and not record.done("evaluate-int8"):
        record.stage(
            "evaluate-int8", _evaluate(int8, ev.get("int8-backend", "ort-int8"), ev, out, "int8", report)
        )
    b = stages.get("bench")
    if b is not None and not record.done("bench"):
        record.stage("bench", _bench(fp32, int8 if cal is not None else None, b, out, report))
    record.data["status"] = "done"
    record.data["finished"] = time.time()
    record.save()
    report({"stage": "done", "done": True}, None)
    return record.data


def _train(config: Any, folder: Path, record: _Record, report: Report) -> None:
    from ..models import checkpoint
    from ..train import train

    start = _resume_iteration(folder)
    resume = start is not None
    if not resume and (folder / "config.json").exists():
        _clear_run(folder)  # died before its first checkpoint: nothing to continue
    if resume and start >= config.iterations:
        pass  # trained to the end; only the record was missing
    else:
        t0, first = time.perf_counter(), (start or 0)
        every = config.log_every

        def on_iteration(done: int, grasp: float, push: float) -> None:
            at_checkpoint = done % config.checkpoint_every == 0 or done == config.iterations
            if not at_checkpoint and done % every:
                return
            rate = (time.perf_counter() - t0) / max(done - first, 1)
            report(
                {
                    "stage": "train",
                    "iteration": done,
                    "iterations": config.iterations,
                    "grasp_success": _nan_none(grasp),
                    "push_success": _nan_none(push),
                    "s_per_iteration": rate,
                    "eta_s": rate * (config.iterations - done),
                },
                done if at_checkpoint else None,
            )

        train(config, folder, resume=resume, progress=False, on_iteration=on_iteration)
    meta = checkpoint.load(folder / "models" / "latest.pt").meta
    record.stage(
        "train",
        {
            "iterations": meta.get("iteration"),
            "grasp_success": _nan_none(meta.get("grasp_success")),
            "push_success": _nan_none(meta.get("push_success")),
            "wall_s": meta.get("wall_s"),
            "success_window": meta.get("success_window"),
        },
    )


def _nan_none(v: Any) -> Optional[float]:
    return None if v is None or v != v else float(v)


def _scenarios(name: str) -> Any:
    return None if name == "edgeq" else name  # None: edgeq's 10; "vpg": VPG's test cases; else a folder


def _evaluate(
    model: Path, backend: str, opts: Dict[str, Any], out: Path, precision: str, report: Report
) -> Dict[str, Any]:
    from ..sim.eval_options import EvalOptions
    from ..sim.evaluate import evaluate

    names = {"runs": "runs", "max-actions": "max_actions", "max-failures": "max_failures", "seed": "seed"}
    kw = {names[k]: v for k, v in opts.items() if k in names}
    result: Dict[str, Any] = {"model": str(model.name), "backend": backend, "sets": {}}
    for scen in opts["scenarios"]:
        label = scen if scen in ("edgeq", "vpg") else Path(scen).name
        report({"stage": f"evaluate {precision} {label}"}, None)
        t = time.perf_counter()
        options = EvalOptions(backend=backend, scenarios=_scenarios(scen), **kw)
        rep = evaluate(str(model), options, progress=False)
        path = rep.save_json(out / f"eval-{precision}-{label}.json")
        overall = {k: {"mean": v.mean, "std": v.std, "n": v.n} for k, v in rep.overall().items()}
        result["sets"][label] = {
            "json": path.name,
            "overall": overall,
            "pushes": rep.pushes(),
            "runs": sum(len(s.runs) for s in rep.scenarios),
            "seconds": time.perf_counter() - t,
        }
    return result


def _calibrate(fp32: Path, int8: Path, opts: Dict[str, Any], out: Path, report: Report) -> Dict[str, Any]:
    from ..quant.ptq import CalibrationOptions, calibrate, result_dict
    from .study import calibration_kwargs

    report({"stage": "calibrate"}, None)
    r = calibrate(
        fp32, opts.get("data"), CalibrationOptions(**calibration_kwargs(opts)), int8, progress=False
    )
    d = result_dict(r)
    atomic_write_text(out / "calibrate.json", json.dumps(d, indent=2) + "\n")
    fid = d.get("fidelity")
    keep = ("images", "top1", "top1_ci", "near", "same_primitive", "regret_mean", "regret_p99", "source")
    return {
        "path": int8.name,
        "seconds": r.seconds,
        "fidelity": {k: fid[k] for k in keep if k in fid} if fid else None,
    }


def _bench(
    fp32: Path, int8: Optional[Path], opts: Dict[str, Any], out: Path, report: Report
) -> Dict[str, Any]:
    from ..bench import run_bench, write_json
    from ..bench.options import BenchOptions

    report({"stage": "bench"}, None)
    entries = []
    for b in opts["backend"]:
        head, at, src = b.partition("@")
        if src == "int8" or (not at and head.strip().lower() in ("ort-int8", "trt-int8")):
            if int8 is None:
                raise EdgeqError(
                    f"bench backend '{b}' needs the INT8 file; add a calibrate stage to the study"
                )
            entries.append(f"{head}@{int8}")
        else:
            entries.append(f"{head}@{fp32}" if not at or src == "fp32" else b)
    names = {"steps": "steps", "warmup": "warmup", "steps-slow": "steps_slow", "seed": "seed"}
    kw = {names[k]: v for k, v in opts.items() if k in names}
    # refine_rows=(): each file's own row only, no extra refine rows
    rep = run_bench(entries, BenchOptions(model=fp32, refine_rows=(), **kw))
    write_json(rep, out / "bench.json")
    return {
        "json": "bench.json",
        "rows": [
            {
                "entry": r.entry,
                "backend": r.backend,
                "precision": r.precision,
                "median_ms": r.median_ms,
                "p99_ms": r.p99_ms,
            }
            for r in rep.rows
        ],
        "machine": {k: rep.machine.get(k) for k in ("cpu", "load_start", "load_end")},
    }


# -- Ray Tune ------------------------------------------------------------------------------
def write_tune_checkpoint(folder: Path, run_dir: Path, name: str, iteration: int) -> None:
    """Fill ``folder`` (an empty temp folder) as the Tune checkpoint of ``run_dir`` after
    ``iteration`` iterations: the marker and copies of the trainer's state files."""
    for part in STATE_FILES:
        shutil.copyfile(run_dir / "models" / part, folder / part)
    payload = {"trial": name, "iteration": iteration, "state": list(STATE_FILES)}
    (folder / MARKER).write_text(json.dumps(payload) + "\n", encoding="utf-8")


def tune_checkpoint_iteration(folder: Path) -> Optional[int]:
    """The iteration a Tune checkpoint folder holds, or None when it holds no complete state
    (a marker of an older edgeq without the state files, or an unreadable one)."""
    try:
        marker = json.loads((folder / MARKER).read_text(encoding="utf-8"))
        iteration = int(marker["iteration"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not all((folder / part).is_file() for part in STATE_FILES):
        return None
    return iteration


def resume_source(run_dir: Path, tune_folder: Optional[Path]) -> Dict[str, Any]:
    """Choose where a starting trial continues from: the newer of the run folder's
    ``models/resume.pt`` and the Tune checkpoint in ``tune_folder``. A newer Tune checkpoint is
    copied into the run folder (each file atomically). Returns what the attempt records:
    ``tune_checkpoint`` and ``folder_checkpoint`` (iterations or None) and ``resume_source``
    (``"tune"``, ``"folder"``, or None when neither holds a checkpoint)."""
    tune_it = tune_checkpoint_iteration(tune_folder) if tune_folder is not None else None
    folder_it = _resume_iteration(run_dir)
    source: Optional[str] = None
    if tune_it is not None and (folder_it is None or tune_it > folder_it):
        from ..fileio import atomic_path

        (run_dir / "models").mkdir(parents=True, exist_ok=True)
        for part in STATE_FILES:
            with atomic_path(run_dir / "models" / part) as tmp:
                shutil.copyfile(tune_folder / part, tmp)
        source = "tune"
    elif folder_it is not None:
        source = "folder"
    return {"tune_checkpoint": tune_it, "folder_checkpoint": folder_it, "resume_source": source}


def tune_trial(config: Dict[str, Any]) -> None:
    """The Ray Tune function trainable: one trial, reporting to Tune (see the module docstring)."""
    from ray import tune

    study_dir = Path(config["study_dir"])
    name = config["trial"]["name"]
    run_dir = trial_dir(study_dir, name)
    restored = tune.get_checkpoint()
    if restored is None:
        attempt = resume_source(run_dir, None)
    else:
        with restored.as_directory() as d:
            attempt = resume_source(run_dir, Path(d))

    def report(metrics: Dict[str, Any], ckpt_iteration: Optional[int]) -> None:
        metrics = {"trial": name, "pid": os.getpid(), **metrics}
        if ckpt_iteration is None:
            tune.report(metrics)
            return
        with tempfile.TemporaryDirectory(prefix="edgeq-tune-ckpt-") as d:
            write_tune_checkpoint(Path(d), run_dir, name, ckpt_iteration)
            tune.report(metrics, checkpoint=tune.Checkpoint.from_directory(d))

    run_trial(config["trial"], config["stages"], study_dir, report, attempt)
