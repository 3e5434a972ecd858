"""Kill tests (slow): real SIGKILL / SIGTERM / SIGINT sent to `edgeq export` and `edgeq calibrate`
running in a subprocess, at several moments (scratch folder made, temp file being written, temp
file being checked / fidelity report running). After each: the target is the old file or a
complete new one (it loads and its digest verifies), no temp file or scratch folder is left
(SIGTERM / SIGINT: at once, with one line saying what was kept; SIGKILL: after the next run,
which sweeps what a dead process left).

Each moment is an event of the command's own progress: a file it makes, then for the latest
moment 0.4 s more of its CPU time (not of the wall clock, which a loaded machine stretches).
Every outcome is checked, so a signal that lands just after the command finished passes as what
it is (a complete new file, nothing left); only the count of mid-run hits
(test_signals_were_delivered_mid_run) needs most signals to land while the command works.

The commands are forked from one warm interpreter (tests/fork_cli.py): each is its own process
with its own environment, receiving real signals, without paying the interpreter's start and
the imports of torch, onnx and ONNX Runtime 18 times over.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Dict, Iterator, List, Optional, Tuple

import pytest

pytestmark = pytest.mark.slow
pytest.importorskip("torch")

FIXTURES = Path(__file__).parent / "fixtures"
OLD = b"the previous artifact"
FORK_CLI = Path(__file__).with_name("fork_cli.py")
#: Bound on a command's run: generous for a machine 3x slower than a 2-core Zen 3 under load 4.
BOUND = 300.0


class _Forked:
    """The part of subprocess.Popen these tests use, for a command forked by tests/fork_cli.py."""

    def __init__(self, pid: int, out: Path, err: Path, rc: Path) -> None:
        self.pid, self._out, self._err, self._rc = pid, out, err, rc
        self.returncode: Optional[int] = None

    def poll(self) -> Optional[int]:
        if self.returncode is None and self._rc.exists():
            self.returncode = int(self._rc.read_text())
        return self.returncode

    def send_signal(self, sig: int) -> None:
        os.kill(self.pid, sig)

    def communicate(self, timeout: float) -> Tuple[bytes, bytes]:
        end = time.monotonic() + timeout
        while self.poll() is None:
            if time.monotonic() > end:
                os.kill(self.pid, signal.SIGKILL)
                raise subprocess.TimeoutExpired(str(self.pid), timeout)
            time.sleep(0.01)
        return self._out.read_bytes(), self._err.read_bytes()


class _ForkServer:
    def __init__(self, folder: Path) -> None:
        self.folder, self.jobs = folder, 0
        tmp = folder / "tmp"
        tmp.mkdir()
        env = dict(os.environ, OMP_NUM_THREADS="1", TMPDIR=str(tmp))
        self.proc = subprocess.Popen(
            [sys.executable, str(FORK_CLI)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
            cwd=str(folder),
            text=True,
        )

    def start(self, args: List[str], cwd: Path, env: Dict[str, str]) -> _Forked:
        self.jobs += 1
        base = self.folder / f"job{self.jobs}"
        job = {
            "args": args,
            "cwd": str(cwd),
            "env": env,
            "out": f"{base}.out",
            "err": f"{base}.err",
            "rc": f"{base}.rc",
        }
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps(job) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        assert line.strip(), f"tests/fork_cli.py ended (exit {self.proc.poll()})"
        return _Forked(int(line), Path(job["out"]), Path(job["err"]), Path(job["rc"]))

    def run(self, args: List[str], cwd: Path, env: Dict[str, str]) -> subprocess.CompletedProcess:
        child = self.start(args, cwd, env)
        out, err = child.communicate(BOUND)
        return subprocess.CompletedProcess(args, child.returncode, out.decode(), err.decode())

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(BOUND)


@pytest.fixture(scope="module")
def cli(tmp_path_factory: pytest.TempPathFactory) -> Iterator[_ForkServer]:
    server = _ForkServer(tmp_path_factory.mktemp("fork-cli"))
    yield server
    server.close()


def _leftovers(folder: Path, tmpdir: Path) -> List[str]:
    tmp = [
        p.name for p in folder.iterdir() if ".edgeq.tmp" in p.name or p.name == "sym_shape_infer_temp.onnx"
    ]
    # the system temp folder: nothing of a run (edgeq-run-*, edgeq-calib-*, ORT's pre.quant.* ...);
    # ".ses" is onnxruntime's session-id file, written by `import onnxruntime` itself
    runs = [p.name for p in tmpdir.iterdir() if p.name != ".ses"]
    return tmp + runs


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) process ``pid`` has used, from /proc/PID/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _wait(cond: Callable[[], bool], proc: _Forked, timeout: float = 120.0) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if cond():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.005)
    return False


def _moment(name: str, folder: Path, tmpdir: Path, target: str) -> Callable[[_Forked], bool]:
    """A function that waits for the moment ``name`` in a running command; False if it ended first."""

    def scratch() -> bool:
        return any(p.name.startswith("edgeq-run-") for p in tmpdir.iterdir())

    def temp() -> bool:
        return any(
            p.name.startswith(f".{target}.") and p.name.endswith(".edgeq.tmp") for p in folder.iterdir()
        )

    def wait(proc: _Forked) -> bool:
        if name == "scratch":
            return _wait(scratch, proc)
        if not _wait(temp, proc):
            return False
        if name == "temp+0.4s":  # 0.4 s more of the command's own CPU time
            try:
                start = _cpu_s(proc.pid)
                if not _wait(lambda: _cpu_s(proc.pid) >= start + 0.4, proc):
                    return False
            except (OSError, IndexError, ValueError):  # it ended (and was reaped) meanwhile
                return False
        return proc.poll() is None

    return wait


def _run(
    cli: _ForkServer,
    args: List[str],
    cwd: Path,
    env: Dict[str, str],
    sig: int,
    moment: Callable[[_Forked], bool],
) -> subprocess.CompletedProcess:
    proc = cli.start(args, cwd, env)
    hit = moment(proc)
    if hit:
        proc.send_signal(sig)
    out, err = proc.communicate(BOUND)
    return subprocess.CompletedProcess(
        args, proc.returncode, out.decode(), err.decode() + ("" if hit else "\n[finished before the signal]")
    )


def _check_target(path: Path) -> str:
    """'old' or 'new' (a complete, loadable, digest-verified model); fails otherwise."""
    from edgeq.runtime.onnx_meta import read_spec

    data = path.read_bytes()
    if data == OLD:
        return "old"
    read_spec(path)  # parses, graph fits the spec, digest matches
    return "new"


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from edgeq.models.checkpoint import init_checkpoint

    d = tmp_path_factory.mktemp("kill")
    init_checkpoint(d / "c.pt", "fcn-80-3l")
    shutil.copy(FIXTURES / "tiny-160.onnx", d / "m.onnx")
    return d


COMMANDS = {
    "export": (["export", "c.pt", "-o", "out.onnx"], "out.onnx"),
    "calibrate": (
        ["calibrate", "m.onnx", "-o", "out.onnx", "--images", "4", "--heldout", "8", "--method", "minmax"],
        "out.onnx",
    ),
}
SIGNALS = {"SIGKILL": signal.SIGKILL, "SIGTERM": signal.SIGTERM, "SIGINT": signal.SIGINT}
MOMENTS = ("scratch", "temp", "temp+0.4s")
CASES = [(c, s, m) for c in COMMANDS for s in SIGNALS for m in MOMENTS]
_hits: Dict[str, int] = {}


@pytest.mark.parametrize("command, sig, moment", CASES, ids=[f"{c}-{s}-{m}" for c, s, m in CASES])
def test_kill(command: str, sig: str, moment: str, work: Path, tmp_path: Path, cli: _ForkServer) -> None:
    folder = tmp_path / "run"
    folder.mkdir()
    for name in ("c.pt", "m.onnx"):
        os.link(work / name, folder / name)
    args, target = COMMANDS[command]
    (folder / target).write_bytes(OLD)
    tmpdir = tmp_path / "systemp"
    tmpdir.mkdir()
    env = dict(os.environ, TMPDIR=str(tmpdir), OMP_NUM_THREADS="1")
    r = _run(cli, args, folder, env, SIGNALS[sig], _moment(moment, folder, tmpdir, target))
    finished = "[finished before the signal]" in r.stderr
    state = _check_target(folder / target)
    if finished or r.returncode == 0:  # done before the signal, or it landed as the process exited
        assert r.returncode == 0 and state == "new", r.stderr[-800:]
        assert _leftovers(folder, tmpdir) == [], r.stderr[-800:]
        return
    if sig != "SIGKILL" and r.returncode == -SIGNALS[sig] and state == "new":
        # it landed after the command's work and cleanup, when main had given the default handlers
        # back (calibrate writes its file last, after the fidelity report): the output is complete
        assert _leftovers(folder, tmpdir) == [], r.stderr[-800:]
        return
    _hits[sig] = _hits.get(sig, 0) + 1
    if sig == "SIGKILL":
        assert r.returncode == -signal.SIGKILL
        # the next run (any command writing in that folder) sweeps what the dead process left
        nxt = cli.run(["init", "--arch", "fcn-80-3l", "-o", "next.pt"], folder, env)
        assert nxt.returncode == 0, nxt.stderr[-800:]
    else:
        code = 143 if sig == "SIGTERM" else 130
        lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
        assert r.returncode == code and lines and lines[-1].startswith("interrupted ("), r.stderr[-800:]
        if state == "old":
            assert "not written" in lines[-1] or "no output" in lines[-1], lines[-1]
    assert _leftovers(folder, tmpdir) == [], r.stderr[-800:]


def test_signals_were_delivered_mid_run() -> None:
    """The kill cases above must mostly hit a running command, or they test nothing."""
    if not _hits:
        pytest.skip("run with the kill cases")
    assert all(_hits.get(s, 0) >= 2 for s in SIGNALS), _hits
