"""`edgeq sweep` with faults at chosen reports of one trial, for
tests/sweep/test_sweep.py::test_killed_worker_is_retried_and_a_killed_driver_resumes.

    python fault_driver.py TRIAL_NAME sweep STUDY.yaml -o STUDY

The trainable is edgeq's own ``tune_trial`` with ``ray.tune.report`` wrapped in the Ray worker,
so each fault happens right after a given report returns, never at a time:

- attempt 1 of TRIAL_NAME: SIGKILL to its own worker once its report of the checkpoint at
  iteration 4 has returned. Function trainables report synchronously (Ray 2.60:
  ``synchronous_result_reporting=True``): that report returns only when the driver asks for the
  next result, which it does after it has saved and registered the checkpoint. So the retry is
  handed Tune's checkpoint 4.
- attempt 2: SIGSTOP to its own worker after its first report (iteration 6), so the test can
  kill the driver while this trial is unfinished, whatever the machine's speed.

This ``tune_trial`` lives in ``__main__``: cloudpickle sends it to the workers by value.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path
from typing import Any, Dict

TRIAL = sys.argv[1]


def tune_trial(config: Dict[str, Any]) -> None:
    """edgeq's tune_trial with the faults above (the same name: Tuner.restore checks it)."""
    from ray import tune

    from edgeq.sweep import trial

    name = config["trial"]["name"]
    real = tune.report

    def report(metrics: Dict[str, Any], checkpoint: Any = None) -> None:
        real(metrics, checkpoint=checkpoint)
        if name != TRIAL or metrics.get("stage") != "train":
            return
        attempt = len(trial.read_trial(trial.trial_dir(Path(config["study_dir"]), name))["attempts"])
        if attempt == 1 and checkpoint is not None and metrics["iteration"] == 4:
            os.kill(os.getpid(), signal.SIGKILL)
        if attempt == 2:
            os.kill(os.getpid(), signal.SIGSTOP)

    tune.report = report
    trial.tune_trial(config)


if __name__ == "__main__":
    import edgeq.sweep.trial
    from edgeq.cli.app import main

    edgeq.sweep.trial.tune_trial = tune_trial  # run_study takes the trainable from this module when it runs
    main(sys.argv[2:])
