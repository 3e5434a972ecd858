"""`edgeq sweep` on a local Ray with 2 CPUs: a 2-trial study of a tiny FCN end to end (its report
against edgeq's own evaluate of the same model), a trial worker killed with SIGKILL and retried,
the driver killed and the study resumed (finished trials kept), the study file's checks, and the
one-line error without Ray. Ray's temp and session folders live in each study folder. What a
retry continues from is tested without Ray in test_trial_resume.py."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Dict

import numpy as np
import pytest

pytest.importorskip("ray.tune")

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "edgeq" / "sim" / "scenarios"
TRAIN = {
    "arch": "fcn-80-3l",
    "iterations": 8,
    "num_objects": 2,
    "bn_init_scenes": 1,
    "target_network": False,
    "replay_refresh_targets": False,
    "checkpoint_every": 4,
    "log_every": 2,
    "snapshot_every": 0,
}


def _yaml(path: Path, body: Dict[str, Any]) -> Path:
    import yaml

    path.write_text(yaml.safe_dump(body, sort_keys=False), encoding="utf-8")
    return path


def _log(run: Path, name: str) -> np.ndarray:
    from edgeq.train import read_log

    return read_log(run, name)


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """One local Ray for this module's in-process studies (one start instead of one per study):
    `edgeq sweep` joins a Ray the process already runs ("existing") and leaves it running. The
    embedded mode (edgeq starts and stops its own Ray) runs in the fault test's driver."""
    import logging

    import ray

    from edgeq.sweep.tuner import usable_cpus

    temp = tmp_path_factory.mktemp("ray")  # short: Ray's unix sockets live below it (107-byte limit)
    ray.init(
        address="local",
        num_cpus=usable_cpus(),
        _temp_dir=str(temp),
        include_dashboard=False,
        log_to_driver=False,
        logging_level=logging.WARNING,
    )
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory, ray_cluster: Any) -> Dict[str, Any]:
    """The 2-trial study (seeds 0 and 1), run once through the CLI; what it printed."""
    from edgeq.cli.app import main

    base = tmp_path_factory.mktemp("sw")
    scen = base / "scen"
    scen.mkdir()
    for name in ("cross", "tight-row"):
        shutil.copy(SCENARIOS / f"{name}.txt", scen)
    path = _yaml(
        base / "tiny.yaml",
        {
            "name": "tiny",
            "grid": {"seed": [0, 1]},
            "train": TRAIN,
            "evaluate": {"scenarios": ["scen"], "runs": 1, "max-actions": 3},
            "calibrate": {"images": 2, "heldout": 2},
            "bench": {"backend": ["ort-fp32", "ort-int8"], "steps": 2, "warmup": 0},
        },
    )
    out = base / "st"
    t = time.perf_counter()
    import contextlib
    import io

    buf, err = io.StringIO(), io.StringIO()
    code = 0
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(err):
        try:
            main(["sweep", str(path), "-o", str(out)])
        except SystemExit as e:
            code = int(e.code or 0)
    return {
        "yaml": path,
        "out": out,
        "code": code,
        "stdout": buf.getvalue(),
        "stderr": err.getvalue(),
        "seconds": time.perf_counter() - t,
        "scen": scen,
    }


@pytest.mark.slow  # the 2-trial study under Ray (module fixture)
def test_study_runs_end_to_end_and_its_rows_equal_edgeqs_evaluate(study: Dict[str, Any]) -> None:
    import ray

    from edgeq.sim.evaluate import EvalOptions, evaluate

    assert study["code"] == 0, study["stdout"] + study["stderr"]
    assert ray.is_initialized()  # a Ray the study did not start is left running
    out = study["out"]
    assert not (out / ".ray").exists()  # nor given a temp folder in the study
    lines = study["stdout"].splitlines()
    cpus = ray.cluster_resources()["CPU"]
    assert f"Ray {ray.__version__} existing ({cpus:.0f} CPUs, 1 per trial:" in lines[0], lines[0]
    assert any(line.startswith("[fcn-80-3l-s0] train it ") and "ETA" in line for line in lines), (
        lines
    )  # plain progress
    assert any(line == "[fcn-80-3l-s1] finished" for line in lines), lines
    report = json.loads((out / "report.json").read_text())
    rows = {r["name"]: r for r in report["trials"]}
    assert sorted(rows) == ["fcn-80-3l-s0", "fcn-80-3l-s1"]
    for name, row in rows.items():
        run = out / "trials" / name
        assert row["status"] == "done" and row["train"]["iterations"] == 8
        assert len(_log(run, "executed-action")) == 8  # the trainer's own VPG-format run folder
        for precision, model, backend in (
            ("fp32", "model.onnx", "ort-fp32"),
            ("int8", "model.int8.onnx", "ort-int8"),
        ):
            options = EvalOptions(backend=backend, scenarios=study["scen"], runs=1, max_actions=3)
            ref = evaluate(str(run / "sweep" / model), options, progress=False).overall()
            got = row["sets"]["scen"][precision]
            for metric in ("completion", "grasp_success", "efficiency"):
                assert got[metric] == ref[metric].mean, (name, precision, metric)
        cal = json.loads((run / "sweep" / "calibrate.json").read_text())
        assert row["fidelity"]["top1"] == cal["fidelity"]["top1"]
        bench = json.loads((run / "sweep" / "bench.json").read_text())  # the study's options, taken whole
        sweep = run.resolve() / "sweep"  # the trial's paths are absolute
        assert bench["settings"]["backends"] == [
            f"ort-fp32@{sweep / 'model.onnx'}",
            f"ort-int8@{sweep / 'model.int8.onnx'}",
        ]
        assert (bench["settings"]["steps"], bench["settings"]["warmup"]) == (2, 0)
        assert bench["settings"]["refine_rows"] == []  # no extra refine rows: one row per backend
        bench_rows = _trial(out, name)["stages"]["bench"]["rows"]
        assert [(r["backend"], r["precision"]) for r in bench_rows] == [
            ("ort-fp32", "fp32"),
            ("ort-int8", "int8-qdq"),
        ]
    (config,) = report["configs"]  # one configuration, two seeds: mean over seeds
    fp = config["sets"]["scen"]["fp32"]["completion"]
    assert fp["n"] == 2 and fp["mean"] == pytest.approx(
        np.mean([rows[n]["sets"]["scen"]["fp32"]["completion"] for n in rows])
    )
    table = (out / "report.md").read_text()
    assert "| fcn-80-3l | 2 | scen | fp32 |" in table and "| fcn-80-3l-s1 | done | 1 | 8 |" in table
    assert (out / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow  # the 2-trial study under Ray (module fixture)
def test_report_command_and_a_second_study_never_overwrites(
    study: Dict[str, Any], run_cli: Any, tmp_path: Path
) -> None:
    out = study["out"]
    code, stdout, err = run_cli(
        [
            "sweep",
            "report",
            out,
            "-o",
            tmp_path / "t.md",
            "--json",
            tmp_path / "t.json",
            "--plot",
            tmp_path / "t.png",
        ]
    )
    assert code == 0, err
    assert (
        json.loads((tmp_path / "t.json").read_text())["trials"]
        == json.loads((out / "report.json").read_text())["trials"]
    )
    assert "| fcn-80-3l-s0 | done |" in stdout and (tmp_path / "t.png").is_file()
    before = (out / "study.json").read_bytes()
    code, _, err = run_cli(["sweep", study["yaml"], "-o", out])
    assert code == 2 and "already holds a study; pass --resume" in err and len(err.strip().splitlines()) == 1
    assert (out / "study.json").read_bytes() == before


#: Bound on each wait for an event of the fault test below (a trial's progress under Ray): generous
#: for a machine 3x slower than a 2-core Zen 3 under load 4; the waits end at the event, not at it.
EVENT_BOUND_S = 600.0


def _wait(cond: Any, what: str, driver: subprocess.Popen[bytes], log: Path) -> None:
    """Poll ``cond`` until true; fail at once if the driver exited, or after EVENT_BOUND_S."""
    end = time.monotonic() + EVENT_BOUND_S
    while not cond():
        if driver.poll() is not None:
            raise AssertionError(
                f"the driver exited ({driver.returncode}) before {what}:\n{log.read_text()[-3000:]}"
            )
        if time.monotonic() > end:
            raise AssertionError(f"no {what} within {EVENT_BOUND_S:.0f} s:\n{log.read_text()[-3000:]}")
        time.sleep(0.05)


def _trial(out: Path, name: str) -> Dict[str, Any]:
    from edgeq.sweep.trial import read_trial

    try:
        return read_trial(out / "trials" / name)
    except ValueError:  # mid-rename on some file systems: try again
        return {}


def _stopped(pid: int) -> bool:
    """Whether process ``pid`` is stopped (SIGSTOP), from /proc/PID/stat."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] == "T"


@pytest.mark.slow  # a 2-trial study killed twice and resumed
def test_killed_worker_is_retried_and_a_killed_driver_resumes(
    study: Dict[str, Any], run_cli: Any, tmp_path_factory: pytest.TempPathFactory
) -> None:
    """Trial s0's worker kills itself (SIGKILL) right after its report of the checkpoint at
    iteration 4 returns, when Tune has registered that checkpoint (tests/sweep/fault_driver.py):
    Ray retries it, handing it that checkpoint. The retry stops itself (SIGSTOP) after its first
    report; once s1 is done the test kills that worker, the driver and its embedded Ray with SIGKILL;
    `--resume` keeps the finished s1 and continues s0 from its iteration-4 state. s0's logs up to
    there equal the uninterrupted s0 of the study above (same seed and config). Every fault
    happens at a report, so the outcome does not depend on the machine's speed."""
    tmp_path = tmp_path_factory.mktemp("f")  # short: Ray's sockets live in STUDY/.ray (107-byte limit)
    path = _yaml(
        tmp_path / "fault.yaml",
        {
            "trials": [{"seed": 0, "iterations": 8}, {"seed": 1, "iterations": 2}],
            "train": {k: v for k, v in TRAIN.items() if k != "iterations"},
            "resources": {"max-failures": 3},
        },
    )
    out = tmp_path / "st"
    a, b = "fcn-80-3l-iterations-8-s0", "fcn-80-3l-iterations-2-s1"
    log_path = tmp_path / "driver.log"
    log = open(log_path, "w")
    driver = subprocess.Popen(
        [
            sys.executable,
            str(Path(__file__).with_name("fault_driver.py")),
            a,
            "sweep",
            str(path),
            "-o",
            str(out),
            "--no-progress",
        ],
        cwd=str(tmp_path),
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        _wait(
            lambda: (
                _trial(out, b).get("status") == "done"
                and len(_trial(out, a).get("attempts", [])) == 2
                and _stopped(_trial(out, a)["attempts"][1]["pid"])
            ),
            "s1 done and s0's retry stopped",
            driver,
            log_path,
        )
        assert _trial(out, a).get("status") != "done"
        # First the stopped retry, as a machine that dies takes it along: Ray's workers have process
        # groups of their own, and one left stopped when its raylet dies is continued by the kernel
        # (SIGCONT to an orphaned process group) and trains on until it notices (to iteration 8 here).
        os.kill(_trial(out, a)["attempts"][1]["pid"], signal.SIGKILL)
        os.killpg(driver.pid, signal.SIGKILL)  # the driver and the Ray it started
        driver.wait(EVENT_BOUND_S)
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
            driver.wait(EVENT_BOUND_S)
        log.close()
    from edgeq.sweep.tuner import usable_cpus

    head = [line for line in log_path.read_text().splitlines() if line.startswith("study ")]
    assert head and f" embedded ({usable_cpus()} CPUs, 1 per trial:" in head[0], head
    assert (out / ".ray").is_dir()  # an embedded Ray's temp and session folders stay in the study folder
    end = time.monotonic() + EVENT_BOUND_S
    with pytest.raises(ProcessLookupError):  # nothing of that Ray is left running (its processes are reaped)
        while time.monotonic() < end:
            os.killpg(driver.pid, 0)
            time.sleep(0.1)
    first, retried = _trial(out, a)["attempts"]
    assert first["resume_source"] is None  # a first start
    # Ray's retry, handed the checkpoint Tune registered; the run folder holds the same iteration
    assert (
        retried["tune_checkpoint"],
        retried["folder_checkpoint"],
        retried["resume_source"],
        retried["resumed_from"],
    ) == (4, 4, "folder", 4)

    code, stdout, err = run_cli(["sweep", path, "-o", out, "--resume", "--no-progress"])
    assert code == 0, stdout + err
    assert "1 finished trials kept" in stdout
    ta, tb = _trial(out, a), _trial(out, b)
    assert len(tb["attempts"]) == 1 and tb["status"] == "done"  # the finished trial did not run again
    assert ta["status"] == "done" and len(ta["attempts"]) == 3 and ta["stages"]["train"]["iterations"] == 8
    third = ta["attempts"][2]
    assert third["resumed_from"] == 4 and third["tune_checkpoint"] in (
        None,
        4,
    )  # Tune's saved state may predate it
    ref, got = study["out"] / "trials" / "fcn-80-3l-s0", out / "trials" / a
    for name in ("executed-action", "reward-value", "predicted-value", "label-value", "is-exploit"):
        assert np.array_equal(_log(got, name)[:4], _log(ref, name)[:4]), name
    assert len(_log(got, "executed-action")) == 8


def test_study_file_errors_are_one_line(run_cli: Any, tmp_path: Path) -> None:
    good = {"grid": {"seed": [0]}, "train": TRAIN}
    cases = [
        ({**good, "evalute": {}}, "unknown key 'evalute'; did you mean 'evaluate'?"),
        ({**good, "grid": {"seed": ["a"]}}, "'grid.seed' is 'a' (str); expected an integer"),
        ({**good, "grid": {"sed": [0]}}, "unknown TrainConfig field 'grid.sed'; did you mean 'seed'?"),
        ({**good, "evaluate": {"scenarios": ["nowhere"]}}, "'evaluate.scenarios' names 'nowhere'"),
        ({**good, "calibrate": {"data": "missing-dir"}}, "which does not exist"),
        ({**good, "evaluate": {"runs": "two"}}, "'evaluate.runs' is 'two' (str); expected an integer"),
        ({**good, "train": {**TRAIN, "iterations": 0}}, "iterations 0 (valid: >= 1)"),
        ({**good, "resources": {"cpus-per-trial": 0}}, "'resources.cpus-per-trial' is 0"),
    ]
    for body, message in cases:
        code, _, err = run_cli(["sweep", _yaml(tmp_path / "s.yaml", body), "-o", tmp_path / "out"])
        assert code == 2 and message in err, (body, err)
        assert len(err.strip().splitlines()) == 1 and err.startswith("error: "), err
    code, _, err = run_cli(["sweep", tmp_path / "none.yaml"])
    assert code == 2 and "does not exist" in err
    (tmp_path / "bad.yaml").write_text("grid: [\n")
    code, _, err = run_cli(["sweep", tmp_path / "bad.yaml"])
    assert code == 2 and "not valid YAML" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_without_ray_the_command_says_so_in_one_line(
    run_cli: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = _yaml(tmp_path / "s.yaml", {"grid": {"seed": [0]}, "train": TRAIN})
    for mod in [m for m in sys.modules if m == "ray" or m.startswith("ray.")]:
        monkeypatch.delitem(sys.modules, mod)
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as where it is not installed
    code, _, err = run_cli(["sweep", path, "-o", tmp_path / "out"])
    assert code == 2, err
    assert err.strip() == (
        "error: ray[tune] is not installed (needed for edgeq sweep); "
        "install it with: pip install 'edgeq[sweep]'"
    )
    assert not (tmp_path / "out").exists()
