"""A warm `edgeq` CLI for tests that start many short commands (tests/test_kill.py).

    python fork_cli.py          # then one JSON job per line on stdin

It imports what the commands import (torch, onnx, ONNX Runtime, the simulator, edgeq's export
and calibrate) once, then for each job ``{"args", "cwd", "env", "out", "err", "rc"}`` forks a
child that runs ``edgeq.cli.app.main(args)`` in ``cwd`` with exactly ``env`` (``tempfile``'s
cached folder cleared, so ``TMPDIR`` holds), stdout and stderr in the files ``out`` / ``err``.
It prints the child's pid on stdout, waits for it and writes its exit status to the file ``rc``
(via a temp file and rename) as ``subprocess`` reports it: the exit code, or minus the signal
that ended it. Each command is still its own process receiving real signals; only the
interpreter's start and imports (~3 s of CPU per command) are shared.

The child ends as a fresh ``python -c 'from edgeq.cli.app import main; main()'`` would: an
uncaught KeyboardInterrupt (SIGINT after main gave the default handlers back) ends it by SIGINT,
SIGTERM with its default action is untouched. Jobs run one at a time.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import tempfile
import traceback


def _child(job: dict) -> None:
    code = 1
    try:
        os.chdir(job["cwd"])
        os.environ.clear()
        os.environ.update(job["env"])
        tempfile.tempdir = None  # gettempdir() reads TMPDIR again
        for fd, name in ((1, job["out"]), (2, job["err"])):
            f = os.open(name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(f, fd)
            os.close(f)
        devnull = os.open(os.devnull, os.O_RDONLY)
        os.dup2(devnull, 0)
        sys.stdin = open(0, closefd=False)
        sys.stdout = open(1, "w", closefd=False)
        sys.stderr = open(2, "w", closefd=False)
        from edgeq.cli.app import main

        try:
            main(job["args"])
            code = 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
            if e.code is not None and not isinstance(e.code, int):
                print(e.code, file=sys.stderr)
        except KeyboardInterrupt:  # as the interpreter does: end by SIGINT
            sys.stdout.flush()
            sys.stderr.flush()
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGINT)
        except BaseException:  # noqa: BLE001 - a traceback, exit 1, as a fresh interpreter
            traceback.print_exc()
            code = 1
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(code)


def serve() -> None:
    for line in sys.stdin:
        job = json.loads(line)
        pid = os.fork()
        if pid == 0:
            _child(job)
        print(pid, flush=True)
        _, status = os.waitpid(pid, 0)
        rc = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)
        tmp = job["rc"] + ".part"
        with open(tmp, "w") as f:
            f.write(str(rc))
        os.replace(tmp, job["rc"])


if __name__ == "__main__":
    import onnx  # noqa: F401 - what export and calibrate import, loaded once before any fork
    import onnxruntime  # noqa: F401
    import torch  # noqa: F401

    import edgeq.cli.app  # noqa: F401
    import edgeq.export  # noqa: F401
    import edgeq.quant.ptq  # noqa: F401
    import edgeq.sim  # noqa: F401

    serve()
