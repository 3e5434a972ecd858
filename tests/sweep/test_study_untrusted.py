"""Studies: bounds checked at load, records read back by the one reader, outputs never
over a file the report reads, a start that fails leaves the folder as it was. No Ray run here."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Callable, Dict

import pytest

from edgeq.errors import EdgeqError

TRAIN = {"arch": "fcn-80-3l", "iterations": 8}


def _yaml(path: Path, body: Dict[str, Any]) -> Path:
    import yaml

    path.write_text(yaml.safe_dump(body, sort_keys=False), encoding="utf-8")
    return path


def _tree(folder: Path) -> Dict[str, str]:
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and not p.is_symlink():
            out[str(p.relative_to(folder))] = hashlib.sha256(p.read_bytes()).hexdigest()
        elif not p.is_dir():
            out[str(p.relative_to(folder))] = "special"
    return out


# -- load: every value bounded, trials counted before expansion ---------------------------------
LOAD_CASES = [
    (
        "grid-1000-cubed",
        {
            "grid": {
                "seed": list(range(1000)),
                "iterations": list(range(1, 1001)),
                "num_objects": list(range(1, 1001)),
            }
        },
        "more than 10,000 trials",
    ),
    ("grid-10001", {"grid": {"seed": list(range(10_001))}}, "more than 10,000 trials"),
    (
        "trials-times-grid",
        {"grid": {"seed": list(range(101))}, "trials": [{"iterations": i} for i in range(1, 101)]},
        "more than 10,000 trials",
    ),
    (
        "seed-minus-1",
        {"grid": {"seed": [0, -1]}},
        "'grid.seed' is -1 (int); expected an integer 0 .. 4,294,967,295",
    ),
    ("seed-2-32", {"trials": [{"seed": 2**32}]}, "'trials[0].seed' is 4294967296"),
    ("seed-bool", {"grid": {"seed": [True]}}, "'grid.seed' is True (bool)"),
    ("iterations-10-400", {"train": {**TRAIN, "iterations": 10**400}}, "'train.iterations' is 1000000000"),
    ("lr-inf", {"train": {**TRAIN, "lr": float("inf")}}, "'train.lr' is inf"),
    (
        "cpus-10-9",
        {"resources": {"cpus-per-trial": 10**9}},
        "'resources.cpus-per-trial' is 1000000000; expected a whole",
    ),
    ("failures-huge", {"resources": {"max-failures": 10**6}}, "'resources.max-failures' is 1000000"),
    ("eval-seed-minus-1", {"evaluate": {"seed": -1}}, "'evaluate.seed' is -1"),
    (
        "bench-steps-10-400",
        {"bench": {"backend": ["ort-fp32"], "steps": 10**400}},
        "'bench.steps' is 1000000000",
    ),
    ("nul-output", {"output": "out\x00put"}, "'output' 'out\\x00put' holds a NUL byte"),
    ("nul-name", {"name": "a\x00b"}, "'name' 'a\\x00b' holds a NUL byte"),
    (
        "nul-data",
        {"calibrate": {"data": "calib\x00data"}},
        "'calibrate.data' 'calib\\x00data' holds a NUL byte",
    ),
    ("nul-scenario", {"evaluate": {"scenarios": ["edgeq", "x\x00y"]}}, "holds a NUL byte"),
    ("long-arch", {"train": {**TRAIN, "arch": "a" * 100_000}}, "(100,000 characters)"),
]


@pytest.mark.parametrize("name, change, words", LOAD_CASES, ids=[c[0] for c in LOAD_CASES])
def test_bad_study_values_are_one_line_at_load(
    tmp_path: Path, name: str, change: Dict[str, Any], words: str
) -> None:
    from edgeq.sweep.study import load_study

    body = {"train": TRAIN, "grid": {"seed": [0]}, **change}
    path = _yaml(tmp_path / "s.yaml", body)
    before = _tree(tmp_path)
    with pytest.raises(EdgeqError) as e:
        load_study(path)
    msg = str(e.value)
    assert words in msg and "\n" not in msg and len(msg) < 400, msg
    assert _tree(tmp_path) == before


def test_ten_thousand_trials_load_and_twins_are_found_in_one_pass(tmp_path: Path) -> None:
    from edgeq.sweep.study import MAX_TRIALS, load_study

    study = load_study(
        _yaml(tmp_path / "s.yaml", {"train": TRAIN, "grid": {"seed": list(range(MAX_TRIALS))}})
    )
    assert len(study.trials) == MAX_TRIALS and len({t.name for t in study.trials}) == MAX_TRIALS
    twins = {"train": TRAIN, "grid": {"seed": [0, 1]}, "trials": [{"iterations": 8}, {"iterations": 8}]}
    with pytest.raises(EdgeqError, match="the same trial twice"):
        load_study(_yaml(tmp_path / "t.yaml", twins))


# -- the report: one reader, a note per bad trial record -----------------------------------------
def _study_dir(tmp_path: Path) -> Path:
    st = tmp_path / "ST"
    trials = [
        {"name": f"fcn-80-3l-s{s}", "group": "fcn-80-3l", "train": {"arch": "fcn-80-3l", "seed": s}}
        for s in (0, 1)
    ]
    (st / "trials").mkdir(parents=True)
    (st / "study.json").write_text(json.dumps({"format": "edgeq-study", "name": "st", "trials": trials}))
    (st / "summary.json").write_text("{}")
    overall = {m: {"mean": 0.5} for m in ("completion", "grasp_success", "efficiency")}
    for t in trials:
        rec = {
            "status": "done",
            "attempts": [{}],
            "train": t["train"],
            "stages": {
                "train": {"iterations": 8, "grasp_success": 0.25},
                "evaluate-fp32": {"sets": {"edgeq": {"overall": overall}}},
            },
        }
        (st / "trials" / t["name"] / "sweep").mkdir(parents=True)
        (st / "trials" / t["name"] / "sweep" / "trial.json").write_text(json.dumps(rec))
    return st


def _rec(st: Path) -> Path:
    return st / "trials" / "fcn-80-3l-s1" / "sweep" / "trial.json"


def _edit(change: Callable[[Dict[str, Any]], None]) -> Callable[[Path], None]:
    def apply(p: Path) -> None:
        rec = json.loads(p.read_text())
        change(rec)
        p.write_text(json.dumps(rec))

    return apply


def _fifo(p: Path) -> None:
    p.unlink()
    os.mkfifo(p)


def _sparse(p: Path) -> None:
    with open(p, "r+b") as f:
        f.truncate(200 << 20)


BAD_TRIALS: Dict[str, Callable[[Path], None]] = {
    "truncated": lambda p: p.write_text(p.read_text()[:40]),
    "empty": lambda p: p.write_text(""),
    "not-utf8": lambda p: p.write_bytes(b"\xff\xfe{}"),
    "a-list": lambda p: p.write_text("[1, 2]"),
    "deep": lambda p: p.write_text("[" * 30_000 + "]" * 30_000),
    "stages-text": _edit(lambda r: r.update(stages="abc")),
    "sets-list": _edit(lambda r: r["stages"]["evaluate-fp32"].update(sets=[1])),
    "overall-missing": _edit(lambda r: r["stages"]["evaluate-fp32"]["sets"]["edgeq"].pop("overall")),
    "mean-text": _edit(
        lambda r: r["stages"]["evaluate-fp32"]["sets"]["edgeq"]["overall"]["completion"].update(mean="x")
    ),
    "mean-huge": lambda p: p.write_text(p.read_text().replace('"mean": 0.5', '"mean": 1' + "0" * 400, 1)),
    "mean-nan": _edit(lambda r: r["stages"]["train"].update(grasp_success=float("nan"))),
    "attempts-number": _edit(lambda r: r.update(attempts=3)),
    "bench-rows-garbage": _edit(lambda r: r["stages"].update(bench={"rows": [{"entry": 1}]})),
    "status-list": _edit(lambda r: r.update(status=["done"])),
    "fifo": _fifo,
    "folder": lambda p: (p.unlink(), p.mkdir()),
    "sparse-200mb": _sparse,
}


@pytest.mark.parametrize("bad", list(BAD_TRIALS), ids=list(BAD_TRIALS))
def test_report_skips_a_bad_trial_record_with_one_note(tmp_path: Path, bad: str, run_cli: Any) -> None:
    st = _study_dir(tmp_path)
    BAD_TRIALS[bad](_rec(st))
    code, out, err = run_cli(["sweep", "report", st, "--plot", tmp_path / "r.png"])
    assert code == 0, err
    notes = [line for line in err.splitlines() if line.startswith("note: ")]
    assert len(notes) == 1 and "fcn-80-3l-s1" in notes[0] and len(notes[0]) < 420, err
    rep = json.loads((st / "report.json").read_text())
    rows = {r["name"]: r for r in rep["trials"]}
    assert rows["fcn-80-3l-s1"]["status"] == "unreadable record" and rows["fcn-80-3l-s1"]["sets"] == {}
    assert rows["fcn-80-3l-s0"]["sets"]["edgeq"]["fp32"]["completion"] == 0.5  # the good trial is reported


@pytest.mark.parametrize(
    "content, words",
    [
        (None, "is 209,715,200 bytes; accepted: at most"),
        (
            '{"name": "st", "trials": [{"name": "../../etc", "group": "g", "train": {"arch": "a"}}]}',
            "not a plain folder name",
        ),
        (
            '{"name": "st", "trials": [{"name": "a", "group": "g", "train": {"arch": "a", "seed": -1}}]}',
            "'trials[0].train.seed' is -1",
        ),
        ('{"name": "st"}', "'trials' is missing"),
        ('{"name": "st", "trials": "abc"}', "'trials' is 'abc'"),
        ("[" * 30_000 + "]" * 30_000, "nests JSON deeper than"),
    ],
)
def test_a_bad_study_json_is_one_line(tmp_path: Path, content: Any, words: str, run_cli: Any) -> None:
    st = _study_dir(tmp_path)
    if content is None:
        _sparse(st / "study.json")
    else:
        (st / "study.json").write_text(content)
    before = _tree(st)
    code, _, err = run_cli(["sweep", "report", st])
    assert code == 2 and words in err and len(err.strip().splitlines()) == 1 and err.startswith("error: "), (
        err
    )
    assert _tree(st) == before


@pytest.mark.parametrize(
    "option, target",
    [
        ("--json", "study.json"),
        ("--json", "summary.json"),
        ("--json", "trials/fcn-80-3l-s0/sweep/trial.json"),
        ("--json", "hardlink.json"),
        ("--json", "symlink.json"),
    ],
)
def test_report_outputs_never_write_over_a_file_it_reads(
    tmp_path: Path, option: str, target: str, run_cli: Any
) -> None:
    st = _study_dir(tmp_path)
    os.link(st / "study.json", st / "hardlink.json")
    os.symlink("trials/fcn-80-3l-s1/sweep/trial.json", st / "symlink.json")
    before = _tree(st)
    code, _, err = run_cli(["sweep", "report", st, option, st / target])
    assert code == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
    assert "would write over" in err
    assert _tree(st) == before
    code, _, err = run_cli(["sweep", "report", st])  # the study is intact
    assert code == 0, err


# -- a start that fails leaves the folder as it was ----------------------------------------------
def test_unreachable_address_is_one_line_and_the_study_can_be_run_again(tmp_path: Path, run_cli: Any) -> None:
    pytest.importorskip("ray.tune")
    path = _yaml(tmp_path / "s.yaml", {"train": TRAIN, "grid": {"seed": [0]}})
    for _ in range(2):  # the second run is not refused with "already holds a study"
        code, _, err = run_cli(["sweep", path, "-o", tmp_path / "out", "--address", "127.0.0.1:1"])
        assert code == 2 and "cannot reach the Ray cluster at '127.0.0.1:1' within 10 s" in err, err
        assert len(err.strip().splitlines()) == 1
        assert not (tmp_path / "out").exists()


def test_cpus_per_trial_above_the_cluster_is_refused_at_start(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("ray.tune")
    from edgeq.sweep import tuner as engine
    from edgeq.sweep.study import load_study

    (tmp_path / "out").mkdir()  # an empty folder the user made: kept, emptied again
    study = load_study(
        _yaml(
            tmp_path / "s.yaml", {"train": TRAIN, "grid": {"seed": [0]}, "resources": {"cpus-per-trial": 64}}
        ),
        tmp_path / "out",
    )
    monkeypatch.setattr(engine, "_start_ray", lambda ray, out, address, cpus: {"mode": "embedded", "cpus": 2})
    with pytest.raises(EdgeqError, match="cpus-per-trial is 64 but the Ray embedded has 2 CPUs") as e:
        engine.run_study(study, echo=lambda s: None)
    assert "\n" not in str(e.value)
    assert (tmp_path / "out").is_dir() and not any((tmp_path / "out").iterdir())
