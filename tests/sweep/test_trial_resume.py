"""What a retried sweep trial continues from, without a Ray cluster: ``tune_trial`` runs in this
process with ``ray.tune.get_checkpoint`` / ``ray.tune.report`` replaced, so each fault happens at
a chosen report, not at a moment.

The promise (edgeq.sweep.trial): a retry loses no iteration that either resume source holds, the
run folder's ``models/resume.pt`` or the Tune checkpoint Ray hands it. Tune registers a
checkpoint only after its driver processes the report, so a worker killed in that window is
retried with Tune's previous checkpoint while the folder holds the newer one (a race a slow
machine hits); the other way round, a folder that lost its newest state is refilled
from Tune's copy. The reference for "lost nothing": a retry from either source continues from
iteration 4 with the same state, so both retries write the same logs, bit for bit, and their
first 4 rows equal the killed attempt's."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import pytest

pytest.importorskip("ray.tune")

TRAIN = {
    "arch": "fcn-80-3l",
    "iterations": 6,
    "num_objects": 2,
    "bn_init_scenes": 1,
    "target_network": False,
    "replay_refresh_targets": False,
    "checkpoint_every": 2,
    "log_every": 1,
    "snapshot_every": 0,
    "seed": 0,
}
NAME = "t0"
LOGS = ("executed-action", "reward-value", "predicted-value", "label-value", "is-exploit")


class _Killed(BaseException):
    """The worker's death at a chosen report (BaseException: nothing in the trial catches it)."""


def _config(study: Path) -> Dict[str, Any]:
    return {
        "study_dir": str(study),
        "stages": {},
        "trial": {"name": NAME, "group": None, "train": TRAIN, "varies": {}},
    }


def _run(
    monkeypatch: pytest.MonkeyPatch,
    study: Path,
    restored: Optional[Path],
    kill_at: Optional[int],
    saved: Path,
) -> List[Tuple[int, Optional[int]]]:
    """tune_trial(study) with Tune handing it ``restored`` (a checkpoint folder or None); each
    reported checkpoint is copied to ``saved/<iteration>``; with ``kill_at`` the worker dies as it
    reports that iteration. Returns the (iteration, checkpoint iteration) of each report."""
    from ray import tune

    from edgeq.sweep.trial import tune_trial

    reports: List[Tuple[int, Optional[int]]] = []

    def report(metrics: Dict[str, Any], checkpoint: Any = None) -> None:
        it = metrics.get("iteration")
        if it is not None and it == kill_at:
            raise _Killed()
        ck = None
        if checkpoint is not None:
            with checkpoint.as_directory() as d:
                ck = int(it)
                shutil.copytree(d, saved / str(ck))
        if it is not None:
            reports.append((int(it), ck))

    monkeypatch.setattr(
        tune,
        "get_checkpoint",
        lambda: None if restored is None else tune.Checkpoint.from_directory(str(restored)),
    )
    monkeypatch.setattr(tune, "report", report)
    if kill_at is None:
        tune_trial(_config(study))
    else:
        with pytest.raises(_Killed):
            tune_trial(_config(study))
    return reports


def _logs(study: Path) -> Dict[str, np.ndarray]:
    from edgeq.train import read_log

    return {name: read_log(study / "trials" / NAME, name) for name in LOGS}


def _attempts(study: Path) -> List[Dict[str, Any]]:
    from edgeq.sweep.trial import read_trial

    return read_trial(study / "trials" / NAME)["attempts"]


@pytest.mark.slow  # 9 training iterations and 2 exports
def test_a_retry_continues_from_the_newer_of_the_run_folder_and_tunes_checkpoint(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from edgeq.sweep.trial import STATE_FILES, read_trial

    first, saved = tmp_path / "first", tmp_path / "saved"
    saved.mkdir()
    reports = _run(monkeypatch, first, None, kill_at=5, saved=saved)  # dies after its checkpoint at 4
    assert reports == [(1, None), (2, 2), (3, None), (4, 4)]
    for k in (2, 4):  # each Tune checkpoint: the marker and the trainer's state of that iteration
        assert sorted(p.name for p in (saved / str(k)).iterdir()) == sorted(
            ["edgeq-checkpoint.json", *STATE_FILES]
        )
    killed = _logs(first)
    assert all(len(v) == 5 for v in killed.values())  # iteration 5 logged, not checkpointed: a retry cuts it

    # (a) Tune registered only the checkpoint at 2; the run folder holds 4: continue from the folder.
    lag = tmp_path / "tune-lags"
    shutil.copytree(first, lag)
    assert _run(monkeypatch, lag, saved / "2", None, saved=tmp_path / "a")[0] == (5, None)
    a = _attempts(lag)[-1]
    assert (a["tune_checkpoint"], a["folder_checkpoint"], a["resume_source"], a["resumed_from"]) == (
        2,
        4,
        "folder",
        4,
    )

    # (b) the run folder lost its newest state (rolled back to 2); Tune holds 4: continue from Tune's copy.
    behind = tmp_path / "folder-lags"
    shutil.copytree(first, behind)
    for part in STATE_FILES:
        shutil.copyfile(saved / "2" / part, behind / "trials" / NAME / "models" / part)
    assert _run(monkeypatch, behind, saved / "4", None, saved=tmp_path / "b")[0] == (5, None)
    b = _attempts(behind)[-1]
    assert (b["tune_checkpoint"], b["folder_checkpoint"], b["resume_source"], b["resumed_from"]) == (
        4,
        2,
        "tune",
        4,
    )

    # No iteration lost either way: the same continuation from the same iteration-4 state.
    got_a, got_b = _logs(lag), _logs(behind)
    for name in LOGS:
        assert len(got_a[name]) == 6 and np.array_equal(got_a[name], got_b[name]), name
        assert np.array_equal(got_a[name][:4], killed[name][:4]), name
    for study in (lag, behind):
        record = read_trial(study / "trials" / NAME)
        assert record["status"] == "done" and record["stages"]["train"]["iterations"] == 6


def test_a_first_start_and_a_retry_with_no_checkpoint_anywhere_start_from_scratch(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Killed before its first checkpoint, with a Tune checkpoint of an older edgeq (a marker
    without the state files): nothing to continue, the run starts again and the record says so."""
    saved = tmp_path / "saved"
    saved.mkdir()
    _run(monkeypatch, tmp_path / "s", None, kill_at=1, saved=saved)
    assert _attempts(tmp_path / "s")[0]["resume_source"] is None
    old = tmp_path / "old-marker"
    old.mkdir()
    (old / "edgeq-checkpoint.json").write_text(
        '{"trial": "t0", "iteration": 4, "resume_state": "models/resume.pt"}\n'
    )
    reports = _run(monkeypatch, tmp_path / "s", old, kill_at=3, saved=saved)
    assert reports == [(1, None), (2, 2)]  # from iteration 0 again
    a = _attempts(tmp_path / "s")[-1]
    assert (a["tune_checkpoint"], a["folder_checkpoint"], a["resume_source"], a["resumed_from"]) == (
        None,
        None,
        None,
        None,
    )
