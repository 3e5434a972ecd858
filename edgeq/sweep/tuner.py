"""Running a study on Ray Tune: one Tune trial per study trial, in one study folder.

- Embedded (no ``address``): ``ray.init(address="local", num_cpus=...)`` starts a local Ray with
  the machine's usable cores (``os.sched_getaffinity``) unless ``cpus`` says otherwise; its temp
  and session folders live in the study folder (``STUDY/.ray``, or a short folder under the
  system temp folder when that path is too long for Ray's unix sockets). ``address``
  (``auto``, ``ray://HOST:10001``) joins an existing cluster instead.
- Each trial asks for ``resources.cpus-per-trial`` CPUs (default 1), so Ray runs
  ``cpus // cpus-per-trial`` trials at a time (``resources.max-concurrent`` caps it).
- ``FailureConfig(max_failures=resources.max-failures)``: a trial whose worker dies is started
  again from the newer of its last Tune checkpoint and the trainer's resume folder
  (:mod:`edgeq.sweep.trial`: Tune may not have registered the newest one yet).
- ``resume=True``: ``Tuner.restore`` of ``STUDY/tune``: finished trials are kept, unfinished and
  errored ones continue from their checkpoints. Without it a folder that already holds a study
  (or anything else) is refused: a study never overwrites another.

Tune's own console output is off; :class:`~edgeq.sweep.trial_lines.TrialProgress` prints one line
per trial. At the end the report (table, JSON, PNG) is written into the study folder.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

from ..errors import EdgeqError, MissingDependency
from ..fileio import atomic_write_text
from .study import Study

Echo = Callable[[str], None]
STUDY_FILE = "study.json"
TUNE_NAME = "tune"
#: Longest Ray temp folder: Ray puts unix sockets ~60 characters below it (limit 107).
MAX_RAY_TEMP = 44
#: Longest wait for a cluster address (``--address HOST:PORT``) to answer.
CONNECT_TIMEOUT_S = 10.0


def import_ray() -> Any:
    """``ray`` and ``ray.tune``, or one line naming the extra that installs them."""
    try:
        import ray
        import ray.tune  # noqa: F401
    except ImportError:
        raise MissingDependency("ray[tune]", "sweep", "edgeq sweep") from None
    return ray


def usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def ray_temp_dir(study_dir: Path) -> Tuple[Path, bool]:
    """``(STUDY/.ray, True)``, or ``(/tmp/edgeq-ray-<hash>, False)`` when that path is too long
    for Ray's sockets (the latter is removed when the study ends)."""
    own = study_dir.resolve() / ".ray"
    if len(str(own)) <= MAX_RAY_TEMP:
        return own, True
    tag = hashlib.sha256(str(own).encode()).hexdigest()[:10]
    root = Path("/tmp") if Path("/tmp").is_dir() else Path(tempfile.gettempdir())
    return root / f"edgeq-ray-{tag}", False


def prepare_folder(study: Study, resume: bool) -> Path:
    """Create the study folder (refusing one that holds anything) or check the one to resume."""
    out = study.output
    saved = out / STUDY_FILE
    if resume:
        if not saved.is_file():
            raise EdgeqError(
                f"'{out}' holds no study to resume (no {STUDY_FILE}); run without --resume to start it"
            )
        from ..runtime.records import obj, read_record, text
        from .report import MAX_STUDY_BYTES

        digest = read_record(saved, obj({"digest": text(64)}), f"'{saved}'", MAX_STUDY_BYTES)["digest"]
        if digest != study.digest():
            raise EdgeqError(
                f"cannot resume '{out}': {study.path.name} now gives other trials or stage options than "
                f"the study in that folder; restore the file or start a new study with -o"
            )
        if not (out / TUNE_NAME).is_dir():
            raise EdgeqError(
                f"'{out}' has no Ray Tune state ({TUNE_NAME}/); the study stopped before it started"
            )
        return out
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        what = "a study" if saved.exists() else "other files"
        raise EdgeqError(
            f"'{out}' already holds {what}; pass --resume to continue it or choose another folder with -o"
        )
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(
        saved,
        json.dumps({**study.to_dict(), "digest": study.digest(), "created": time.time()}, indent=2) + "\n",
    )
    atomic_write_text(out / "study.yaml", study.path.read_text(encoding="utf-8"))
    return out


def _undo_folder(out: Path, fresh: bool) -> None:
    """Remove what :func:`prepare_folder` and a failed Ray start made in ``out`` (the folder too
    when this run created it), so the same command can be run again."""
    for name in (STUDY_FILE, "study.yaml"):
        with contextlib.suppress(OSError):
            (out / name).unlink()
    temp, inside = ray_temp_dir(out)
    shutil.rmtree(temp, ignore_errors=True)
    if fresh:
        with contextlib.suppress(OSError):
            out.rmdir()  # only when empty


def check_address(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """A ``HOST:PORT`` / ``ray://HOST:PORT`` cluster address answers a TCP connect within
    ``timeout_s`` (Ray itself retries an unreachable address for minutes); ``auto`` and other
    forms are left to Ray."""
    import socket

    rest = address[len("ray://") :] if address.startswith("ray://") else address
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isascii() or not port.isdigit() or len(port) > 5 or not host:
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise EdgeqError(
            f"cannot reach the Ray cluster at '{address[:80]}' within {timeout_s:g} s: "
            f"{e.strerror or e or 'timed out'}; check the address, or run without --address"
        ) from None


def _start_ray(ray: Any, study_dir: Path, address: Optional[str], cpus: Optional[int]) -> Dict[str, Any]:
    common = {
        "log_to_driver": False,
        "logging_level": logging.WARNING,
        "include_dashboard": False,
        "runtime_env": {"env_vars": {"RAY_AIR_NEW_OUTPUT": "0"}},
    }
    if address:
        if cpus is not None:
            raise EdgeqError("--cpus applies to the embedded Ray; a cluster (--address) brings its own CPUs")
        check_address(address)
        try:
            ctx = ray.init(address=address, **common)
        except Exception as e:  # noqa: BLE001 - Ray raises ConnectionError, RuntimeError, ValueError ...
            from ..errors import first_line

            raise EdgeqError(f"cannot reach the Ray cluster at '{address}': {first_line(e)}") from None
        return {
            "mode": "cluster",
            "address": address,
            "cpus": int(ray.cluster_resources().get("CPU", 0)),
            "dashboard": getattr(ctx, "dashboard_url", None),
        }
    n = usable_cpus() if cpus is None else cpus
    if n < 1:
        raise EdgeqError(f"--cpus {cpus} must be >= 1")
    temp, inside = ray_temp_dir(study_dir)
    temp.mkdir(parents=True, exist_ok=True)
    ray.init(address="local", num_cpus=n, _temp_dir=str(temp), **common)
    return {"mode": "embedded", "cpus": n, "temp_dir": str(temp), "temp_in_study": inside}


def run_study(
    study: Study,
    resume: bool = False,
    address: Optional[str] = None,
    cpus: Optional[int] = None,
    echo: Echo = print,
    progress: bool = True,
    tty: Optional[bool] = None,
) -> Dict[str, Any]:
    """Run (or with ``resume`` continue) ``study`` on Ray Tune; returns the study summary
    (also written to ``STUDY/summary.json``) and writes the report."""
    ray = import_ray()
    from ray import tune
    from ray.tune.logger import JsonLoggerCallback

    from .report import write_report
    from .trial import read_trial, trial_dir, tune_trial
    from .trial_lines import TrialProgress

    fresh = not resume and not study.output.exists()
    out = prepare_folder(study, resume)
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # Tune's console tables are off (verbose=0) either way
    os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")  # no tensorboard / csv: result.json only
    os.environ.setdefault(
        "TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0"
    )  # snapshots are small here
    # An embedded Ray's trial workers run at this process's priority, as `edgeq train` would: Ray's
    # default lowers them by 15 (nice 15), so any other job on the machine slowed the trials.
    os.environ.setdefault("RAY_worker_niceness", "0")
    finished = {t.name for t in study.trials if read_trial(trial_dir(out, t.name)).get("status") == "done"}
    owned = not ray.is_initialized()
    t_start = time.perf_counter()
    res = study.resources
    per = res["cpus-per-trial"]
    try:  # a start that fails leaves the folder as it was: a rerun (not a resume) must be possible
        engine = (
            _start_ray(ray, out, address, cpus)
            if owned
            else {"mode": "existing", "cpus": int(ray.cluster_resources().get("CPU", 0))}
        )
        if per > engine["cpus"]:
            raise EdgeqError(
                f"resources.cpus-per-trial is {per} but the Ray {engine['mode']} has {engine['cpus']} CPUs: "
                f"no trial could ever start; lower cpus-per-trial or give more CPUs"
            )
    except BaseException:
        if owned and ray.is_initialized():
            ray.shutdown()
        if not resume:
            _undo_folder(out, fresh)
        raise
    t_ray = time.perf_counter() - t_start
    slots = max(engine["cpus"] // per, 1)
    if res.get("max-concurrent"):
        slots = min(slots, res["max-concurrent"])
    echo(
        f"study {study.name}: {len(study.trials)} trials in {out}; Ray {ray.__version__} {engine['mode']} "
        f"({engine['cpus']} CPUs, {per} per trial: {slots} at a time, "
        f"up to {res['max-failures']} retries each)"
        + (f"; {len(finished)} finished trials kept" if resume else "")
    )
    reporter = TrialProgress(study, echo, enabled=progress, tty=tty, skip=finished if resume else set())
    trainable = tune.with_resources(tune_trial, {"cpu": per})
    try:
        if resume:
            tuner = tune.Tuner.restore(
                str((out / TUNE_NAME).resolve()), trainable, resume_unfinished=True, resume_errored=True
            )
            _add_callback(tuner, reporter)
        else:
            specs = [
                {"name": t.name, "group": t.group, "train": t.train, "varies": t.varies} for t in study.trials
            ]
            stages = json.loads(json.dumps(study.to_dict()["stages"]))
            tuner = tune.Tuner(
                trainable,
                param_space={
                    "study_dir": str(out.resolve()),
                    "stages": stages,
                    "trial": tune.grid_search(specs),
                },
                tune_config=tune.TuneConfig(
                    max_concurrent_trials=slots,
                    reuse_actors=False,
                    trial_name_creator=trial_label,
                    trial_dirname_creator=trial_label,
                ),
                run_config=tune.RunConfig(
                    name=TUNE_NAME,
                    storage_path=str(out.resolve()),
                    verbose=0,
                    callbacks=[reporter, JsonLoggerCallback()],
                    failure_config=tune.FailureConfig(max_failures=res["max-failures"]),
                    checkpoint_config=tune.CheckpointConfig(num_to_keep=1),
                ),
            )
        with reporter:
            grid = tuner.fit()
    finally:
        t_fit_end = time.perf_counter()
        if owned:
            ray.shutdown()
            if engine.get("temp_in_study") is False:
                shutil.rmtree(engine["temp_dir"], ignore_errors=True)
    t_end = time.perf_counter()
    wall, t_stop = t_end - t_start, t_end - t_fit_end  # t_stop: Ray's shutdown (~0 when Ray was not ours)
    errors: List[str] = []
    for r in grid:
        if r.error is not None:
            name = (r.config or {}).get("trial", {}).get("name", "?")
            errors.append(f"{name}: {_error_line(r.error)}")
    summary = {
        "study": study.name,
        "folder": str(out),
        "engine": engine,
        "ray_version": ray.__version__,
        "ray_start_s": round(t_ray, 3),
        "ray_stop_s": round(t_stop, 3),
        "wall_s": round(wall, 3),
        "resumed": resume,
        "kept_finished": sorted(finished) if resume else [],
        "errors": errors,
        "trials": {
            t.name: read_trial(trial_dir(out, t.name)).get("status", "not started") for t in study.trials
        },
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    report = write_report(out)
    echo(
        f"{sum(s == 'done' for s in summary['trials'].values())} of {len(study.trials)} trials done "
        f"in {wall:.0f} s; "
        f"wrote {report['table']}, {report['json']}" + (f", {report['plot']}" if report.get("plot") else "")
    )
    for e in errors:
        echo(f"trial failed: {e}")
    return summary


def trial_label(trial: Any) -> str:
    """Tune's name and folder of a trial (``STUDY/tune/<name>``): the study trial's name."""
    return str(trial.config["trial"]["name"])


def _add_callback(tuner: Any, callback: Any) -> None:
    """Tuner.restore keeps the saved RunConfig; the progress callback is this process's own."""
    inner = getattr(tuner, "_local_tuner", None)  # None with a ray:// client: the tuner runs on the cluster
    run_config = inner.get_run_config() if inner is not None else None
    if run_config is None:
        return
    run_config.callbacks = [
        c for c in (run_config.callbacks or []) if type(c).__name__ != type(callback).__name__
    ]
    run_config.callbacks.append(callback)


def _error_line(error: BaseException) -> str:
    from ..errors import first_line

    text = str(error)
    for line in reversed(text.splitlines()):  # Tune wraps the trial's exception; its last line names it
        if line.strip() and not line.startswith(" "):
            return line.strip()[:200]
    return first_line(error)
