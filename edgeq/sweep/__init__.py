"""Studies on Ray Tune (``edgeq sweep study.yaml``): many training runs, each evaluated, quantized
and compared, in one study folder, with the paper's Table 2 and Figure 7 for all of them.

::

    from edgeq.sweep import load_study, run_study, write_report

    study = load_study("examples/study-small.yaml")     # checked whole: one EdgeqError per problem
    run_study(study)                                    # embedded Ray, or address="auto" / "ray://HOST:10001"
    write_report(study.output)                          # report.md, report.json, report.png

Ray is the optional extra ``edgeq[sweep]``; :func:`load_study` and :func:`write_report` need no
Ray. Every stage of a trial is the library's own function (:mod:`edgeq.sweep.trial`).
docs/sweeps.md describes the study file, the folder and the cost model.
"""

from __future__ import annotations

from .study import Study, TrialSpec, load_study

__all__ = ["Study", "TrialSpec", "load_study", "run_study", "write_report", "build_report"]


def run_study(*args, **kwargs):  # type: ignore[no-untyped-def]
    """See :func:`edgeq.sweep.tuner.run_study` (imported on use: Ray is optional)."""
    from .tuner import run_study as _run

    return _run(*args, **kwargs)


def write_report(*args, **kwargs):  # type: ignore[no-untyped-def]
    """See :func:`edgeq.sweep.report.write_report`."""
    from .report import write_report as _write

    return _write(*args, **kwargs)


def build_report(*args, **kwargs):  # type: ignore[no-untyped-def]
    """See :func:`edgeq.sweep.report.build_report`."""
    from .report import build_report as _build

    return _build(*args, **kwargs)
