"""The study's table and picture: the paper's Table 2 per configuration, training curves of all trials.

Read from the study folder only (``study.json`` and each trial's ``sweep/trial.json`` and run
logs), so ``edgeq sweep report`` needs no Ray. Per trial: the overall completion, grasp success
and action efficiency (percent, :meth:`edgeq.sim.evaluate.EvalReport.overall`) of each scenario
set for the fp32 model and its INT8 file, the INT8 file's policy-state fidelity, the training's
final running success. Per configuration (the trials that differ only by seed): the mean and the
standard error of the mean over seeds (``std(ddof=1) / sqrt(n)``; none for one seed).

Every record is read by the one reader (:func:`edgeq.runtime.records.read_record`: regular files
only, a size bound, nesting bounded, a schema): ``study.json`` (at most :data:`MAX_STUDY_BYTES`;
a bad one is one line naming the key), each ``trial.json`` (at most :data:`MAX_TRIAL_BYTES`; a
partial or garbage one is one ``note:`` line naming the trial and the key, and that trial is
left out of the figures). :func:`report_inputs` lists every file a report reads, for the output
guard (no report is written over the study's own records).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

from ..errors import EdgeqError, first_line
from ..fileio import PathLike, atomic_write_text, open_regular, save_figure
from ..runtime.records import array, integer, json_value, mapping, nullable, number, obj, read_record, text
from .trial import TRIAL_FILE, trial_dir

METRICS = ("completion", "grasp_success", "efficiency")
HEAD = {"completion": "completion %", "grasp_success": "grasp success %", "efficiency": "efficiency %"}
STUDY_FILE = "study.json"
#: Bounds of the records read back: a study.json holds each trial's TrainConfig (~1 KB; at
#: edgeq.sweep.study.MAX_TRIALS trials ~10 MB); a trial.json holds its stages' summaries (~10 KB).
MAX_STUDY_BYTES = 32 << 20
MAX_TRIAL_BYTES = 4 << 20
MAX_LOG_BYTES = 256 << 20  # a training run's transitions log read for the curves
_FIN = number(-1e12, 1e12)
_NAME = text(200, nonempty=True)
TRIAL_SPEC = obj(
    {
        "name": _NAME,
        "group": text(4000),
        "train": obj({"arch": _NAME, "seed": integer(0, 2**32 - 1)}, optional=("seed",)),
    }
)
STUDY_RECORD = obj({"name": text(200), "trials": array(TRIAL_SPEC, max_len=1 << 20, min_len=1)})
_EVAL = obj(
    {"sets": mapping(obj({"overall": obj({m: obj({"mean": nullable(_FIN)}) for m in METRICS})}), 100)}
)
TRIAL_RECORD = obj(
    {
        "status": text(64),
        "attempts": array(json_value(10_000), 100_000),
        "train": json_value(10_000),
        "stages": obj(
            {
                "train": nullable(
                    obj(
                        {"grasp_success": nullable(_FIN), "iterations": nullable(integer(0, 10**12))},
                        optional=("grasp_success", "iterations"),
                    )
                ),
                "evaluate-fp32": nullable(_EVAL),
                "evaluate-int8": nullable(_EVAL),
                "calibrate": nullable(
                    obj(
                        {
                            "fidelity": nullable(
                                obj(
                                    {"top1": nullable(_FIN), "regret_p99": nullable(_FIN)},
                                    optional=("top1", "regret_p99"),
                                )
                            )
                        },
                        optional=("fidelity",),
                    )
                ),
                "bench": nullable(
                    obj({"rows": array(obj({"entry": text(1000), "median_ms": nullable(_FIN)}), 10_000)})
                ),
            },
            optional=("train", "evaluate-fp32", "evaluate-int8", "calibrate", "bench"),
        ),
    },
    optional=("status", "attempts", "train", "stages"),
)


def mean_se(values: List[Optional[float]]) -> Dict[str, Any]:
    vals = [float(v) for v in values if v is not None]
    if not vals:
        return {"mean": None, "se": None, "n": 0}
    m = sum(vals) / len(vals)
    se = math.sqrt(sum((v - m) ** 2 for v in vals) / (len(vals) - 1) / len(vals)) if len(vals) > 1 else None
    return {"mean": m, "se": se, "n": len(vals)}


def _ms_text(d: Dict[str, Any], scale: float = 1.0, of: Optional[int] = None) -> str:
    """``mean ± se``; ``(n=K)`` when only K of the ``of`` seeds have the figure (e.g. no grasp)."""
    if d["mean"] is None:
        return "-"
    text = f"{scale * d['mean']:.1f}" + (f" ± {scale * d['se']:.1f}" if d["se"] is not None else "")
    return text + (f" (n={d['n']})" if of is not None and d["n"] < of else "")


def load_study_dir(study_dir: PathLike) -> Dict[str, Any]:
    """``study.json`` of ``study_dir``, checked (:data:`STUDY_RECORD`; trial names plain and unique)."""
    study_dir = Path(study_dir)
    path = study_dir / STUDY_FILE
    if not path.exists():
        raise EdgeqError(
            f"'{study_dir}' is not a study folder (no {STUDY_FILE}); give the folder `edgeq sweep` wrote"
        )
    study = read_record(path, STUDY_RECORD, f"'{path}'", MAX_STUDY_BYTES)
    seen = set()
    for i, t in enumerate(study["trials"]):
        name = t["name"]
        if name in (".", "..") or "/" in name or "\\" in name or "\x00" in name:
            raise EdgeqError(f"'{path}': 'trials[{i}].name' {name[:80]!r} is not a plain folder name")
        if name in seen:
            raise EdgeqError(f"'{path}': 'trials[{i}].name' {name[:80]!r} is given twice")
        seen.add(name)
    return study


def read_trial_record(study_dir: Path, name: str) -> Dict[str, Any]:
    """A trial's ``sweep/trial.json`` checked by :data:`TRIAL_RECORD` ({} when it has none yet)."""
    path = trial_dir(study_dir, name) / "sweep" / TRIAL_FILE
    if not os.path.lexists(path):
        return {}
    return read_record(path, TRIAL_RECORD, f"trial {name}: '{path}'", MAX_TRIAL_BYTES)


def report_inputs(study_dir: PathLike) -> List[Tuple[str, Path]]:
    """Every file ``edgeq sweep report`` reads, and the study's own files, as ``(what, path)``
    for the output guard: the study's record, its copy of the study file, its summary, and per
    trial its record and the training logs its curves are read from."""
    study_dir = Path(study_dir)
    out = [
        ("the study's record", study_dir / STUDY_FILE),
        ("the study's copy of its file", study_dir / "study.yaml"),
        ("the study's summary", study_dir / "summary.json"),
    ]
    try:
        trials = load_study_dir(study_dir)["trials"]
    except EdgeqError:
        return out  # the report itself says what is wrong with study.json
    for t in trials:
        run = trial_dir(study_dir, t["name"])
        out.append((f"trial {t['name']}'s record", run / "sweep" / TRIAL_FILE))
        out += [
            (f"trial {t['name']}'s training log", run / "transitions" / f"{log}.log.txt")
            for log in ("executed-action", "reward-value")
        ]
    return out


def trial_row(study_dir: Path, spec: Dict[str, Any], notes: Optional[List[str]] = None) -> Dict[str, Any]:
    """One trial's figures from its record (None where a stage did not run). A record that cannot
    be read or does not fit :data:`TRIAL_RECORD` is one line in ``notes`` and a row without figures."""
    try:
        rec = read_trial_record(study_dir, spec["name"])
        bad = False
    except EdgeqError as e:
        if notes is not None:
            notes.append(f"left out {first_line(e, limit=300)}")
        rec, bad = {}, True
    stages = rec.get("stages") or {}
    row: Dict[str, Any] = {
        "name": spec["name"],
        "group": spec["group"],
        "seed": spec["train"].get("seed", 0),
        "arch": spec["train"]["arch"],
        "status": "unreadable record" if bad else rec.get("status", "not started"),
        "attempts": len(rec.get("attempts", [])),
        "train": stages.get("train"),
        "sets": {},
    }
    for precision in ("fp32", "int8"):
        ev = stages.get(f"evaluate-{precision}")
        for label, s in (ev or {}).get("sets", {}).items():
            row["sets"].setdefault(label, {})[precision] = {m: s["overall"][m]["mean"] for m in METRICS}
    cal = stages.get("calibrate")
    row["fidelity"] = cal.get("fidelity") if cal else None
    b = stages.get("bench")
    row["bench_ms"] = {r["entry"].split("@")[0]: r["median_ms"] for r in b["rows"]} if b else None
    return row


def build_report(study_dir: PathLike) -> Dict[str, Any]:
    study_dir = Path(study_dir)
    study = load_study_dir(study_dir)
    notes: List[str] = []
    rows = [trial_row(study_dir, t, notes) for t in study["trials"]]
    groups: Dict[str, List[Dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(r["group"], []).append(r)
    configs = []
    for group, members in groups.items():
        done = [m for m in members if m["status"] == "done"]
        c: Dict[str, Any] = {
            "group": group,
            "trials": [m["name"] for m in members],
            "seeds": [m["seed"] for m in done],
            "train_grasp_success": mean_se([(m["train"] or {}).get("grasp_success") for m in done]),
            "sets": {},
        }
        labels = sorted({lab for m in done for lab in m["sets"]}, key=lambda s: (s != "edgeq", s))
        for label in labels:
            for precision in ("fp32", "int8"):
                vals = [m["sets"].get(label, {}).get(precision) for m in done]
                if not any(vals):
                    continue
                c["sets"].setdefault(label, {})[precision] = {
                    metric: mean_se([(v or {}).get(metric) for v in vals]) for metric in METRICS
                }
        c["fidelity_top1"] = mean_se([(m["fidelity"] or {}).get("top1") for m in done])
        c["fidelity_regret_p99"] = mean_se([(m["fidelity"] or {}).get("regret_p99") for m in done])
        configs.append(c)
    return {
        "format": "edgeq-sweep-report",
        "version": 1,
        "study": study["name"],
        "folder": str(study_dir),
        "metrics_unit": "percent; mean ± standard error over seeds",
        "configs": configs,
        "trials": rows,
        "notes": notes,
    }


def format_table(report: Dict[str, Any]) -> str:
    """Markdown: Table 2 per configuration (mean ± s.e. over seeds), then one row per trial."""
    lines = [
        f"# Study {report['study']}",
        "",
        "Completion, grasp success and action efficiency (percent) on each scenario set, mean ± standard "
        "error over seeds; INT8 rows carry the decision fidelity (top-1 agreement with fp32 on held-out "
        "policy states).",
        "",
        "| configuration | seeds | scenarios | model | completion % | grasp success % | efficiency % "
        "| top-1 vs fp32 % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in report["configs"]:
        if not c["sets"]:
            lines.append(f"| {c['group']} | {len(c['seeds'])} | - | - | - | - | - | - |")
        for label, by in c["sets"].items():
            for precision, m in by.items():
                fid = _ms_text(c["fidelity_top1"], 100) if precision == "int8" else ""
                n = m["completion"]["n"]
                lines.append(
                    f"| {c['group']} | {n} | {label} | {precision} | "
                    + " | ".join(_ms_text(m[k], of=n) for k in METRICS)
                    + f" | {fid} |"
                )
    lines += [
        "",
        "Per trial:",
        "",
        "| trial | status | attempts | iterations | train grasp % | scenarios | fp32 C / G / E "
        "| INT8 C / G / E | top-1 % |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def cge(d: Optional[Dict[str, Any]]) -> str:
        return "-" if not d else " / ".join("-" if d[k] is None else f"{d[k]:.1f}" for k in METRICS)

    for r in report["trials"]:
        tr = r["train"] or {}
        g = tr.get("grasp_success")
        top1 = (r["fidelity"] or {}).get("top1")
        labels = list(r["sets"]) or ["-"]
        for label in labels:
            s = r["sets"].get(label, {})
            lines.append(
                f"| {r['name']} | {r['status']} | {r['attempts']} | {tr.get('iterations', '-')} | "
                f"{'-' if g is None else f'{100 * g:.1f}'} | {label} | {cge(s.get('fp32'))} | "
                f"{cge(s.get('int8'))} | "
                f"{'-' if top1 is None else f'{100 * top1:.1f}'} |"
            )
    return "\n".join(lines) + "\n"


def plot_curves(
    study_dir: PathLike, report: Dict[str, Any], output: PathLike, window: int = 200
) -> Optional[Path]:
    """Running grasp and push success of every trial (the paper's Figure 7), one colour per configuration."""
    from ..errors import MissingDependency
    from ..train.logger import success_rates

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise MissingDependency("matplotlib", "tools", "the study's training curves") from None
    study_dir = Path(study_dir)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), dpi=110, sharey=True)
    colours = plt.get_cmap("tab10")
    styles = ["-", "--", ":", "-."]
    drawn = 0
    for gi, c in enumerate(report["configs"]):
        for si, name in enumerate(c["trials"]):
            run = trial_dir(study_dir, name)
            if not (run / "transitions" / "executed-action.log.txt").is_file():
                continue
            try:
                for log in ("executed-action", "reward-value"):  # regular files of a bounded size
                    fd = open_regular(run / "transitions" / f"{log}.log.txt")
                    size = os.fstat(fd).st_size
                    os.close(fd)
                    if size > MAX_LOG_BYTES:
                        raise EdgeqError(
                            f"'{run / 'transitions' / log}.log.txt' is {size:,} bytes; "
                            f"accepted: at most {MAX_LOG_BYTES:,}"
                        )
                cfg = read_trial_record(study_dir, name).get("train") or {}
                sw = cfg.get("success_window", window) if isinstance(cfg, dict) else window
                sw = sw if isinstance(sw, int) and not isinstance(sw, bool) and 1 <= sw <= 10**6 else window
                rates = success_rates(run, min(window, sw))
            except (EdgeqError, ValueError) as e:  # a garbage log: its curve is left out
                report.setdefault("notes", []).append(
                    f"no curve for trial {name}: {first_line(e, limit=200)}"
                )
                continue
            if rates["iteration"].size == 0:
                continue
            seed = next((t["seed"] for t in report["trials"] if t["name"] == name), si)
            for ax, key in zip(axes, ("grasp", "push")):
                ax.plot(
                    rates["iteration"],
                    100 * rates[key],
                    color=colours(gi % 10),
                    linestyle=styles[si % len(styles)],
                    linewidth=1.3,
                    label=f"{c['group']} (seed {seed})",
                )
            drawn += 1
    if not drawn:
        plt.close(fig)
        return None
    for ax, title in zip(axes, ("grasp success", "push success (scene changed)")):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("training iteration")
        ax.set_ylim(0, 100)
        ax.set_xlim(left=0)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel(f"% over the previous {window} iterations")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="center right", fontsize=7, frameon=False)
    fig.suptitle(f"study {report['study']}: {drawn} trials", fontsize=11)
    fig.tight_layout(rect=(0, 0, 0.78, 0.95))
    return save_figure(fig, output)


def write_report(
    study_dir: PathLike,
    output: Optional[PathLike] = None,
    json_path: Optional[PathLike] = None,
    plot: Optional[PathLike] = None,
) -> Dict[str, Any]:
    """Write the table (``report.md``), its JSON (``report.json``) and the curves (``report.png``)
    into the study folder unless other paths are given; returns the paths and the report."""
    study_dir = Path(study_dir)
    report = build_report(study_dir)
    table = Path(output or study_dir / "report.md")
    jpath = Path(json_path or study_dir / "report.json")
    atomic_write_text(table, format_table(report))
    atomic_write_text(jpath, json.dumps(report, indent=2) + "\n")
    png = plot_curves(study_dir, report, plot or study_dir / "report.png")
    return {"table": table, "json": jpath, "plot": png, "report": report}
