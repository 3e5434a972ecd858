"""The install a robot gets: the wheel plus its core dependencies only (numpy, OpenCV, ONNX Runtime,
PyYAML, typer, rich), no torch, onnx, matplotlib or pybullet.

The slow tests build the wheel from this checkout, install it with ``--no-deps`` into a fresh
virtual environment and give that environment exactly the core dependencies (resolved from the
wheel's own ``Requires-Dist``, recursively) by linking them from the environment running the tests:
offline, and no toolchain library can leak in (checked). There they run the robot-side commands on
the small committed ONNX files, a ``Runtime.step``, and toolchain commands that must answer with one
line naming the extra to install. The fast tests do the same for the commands' imports in this
environment, with the toolchain libraries blocked.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path
from types import SimpleNamespace
from typing import Dict, List, Set

import numpy as np
import pytest
from decisions import assert_same_or_tied

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "tests" / "fixtures"
FP32, INT8, SCENES = FIXTURES / "tiny-160.onnx", FIXTURES / "tiny-160.int8.onnx", FIXTURES / "scenes.npz"
ZOO_MODEL = ROOT / "edgeq" / "zoo" / "fcn-160-4l.pt"
# Libraries of the extras: none may be importable on the robot install.
TOOLCHAIN_LIBS = ("torch", "torchvision", "onnx", "onnxscript", "matplotlib", "pybullet", "openvino", "nncf")
# edgeq's toolchain packages: the robot-side commands must not load them.
# edgeq.sim is not here: synthetic tabletops (bench, compare --data synth) draw the simulator's
# block shapes with its rasterizer (numpy only; pybullet is imported only when a world is made).
TOOLCHAIN_PACKAGES = ("edgeq.models", "edgeq.export", "edgeq.quant.ptq", "edgeq.qat", "edgeq.train")
ROBOT_COMMANDS = ("backends", "bench", "compare", "build-engine")
WHEEL_LIMIT_MB = 16  # the shipped model is ~5 MB; anything far beyond it is an artifact swept in


def _pyproject() -> dict:
    try:
        import tomllib
    except ImportError:  # Python < 3.11
        from pip._vendor import tomli as tomllib
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _req_name(req: str) -> str:
    return re.split(r"[\s<>=!~;\[(]", req.strip(), maxsplit=1)[0].lower().replace("_", "-")


def _one_line_error(code: int, err: str, extra: str) -> None:
    assert code == 2, err
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert f"pip install 'edgeq[{extra}]'" in lines[0], err


# ---------------------------------------------------------------- fast: this environment


def test_core_dependencies_carry_the_cli_and_module_extras_name_real_extras() -> None:
    from edgeq.cli.app import MODULE_EXTRAS

    project = _pyproject()["project"]
    core = {_req_name(r) for r in project["dependencies"]}
    assert {"numpy", "opencv-python-headless", "onnxruntime", "typer", "rich"} <= core
    assert not core & set(TOOLCHAIN_LIBS), core
    extras = {k: {_req_name(r) for r in v} for k, v in project["optional-dependencies"].items()}
    for module, extra in MODULE_EXTRAS.items():
        assert module in extras.get(extra, ()), f"{module} is not in the '{extra}' extra of pyproject.toml"
    assert project["scripts"]["edgeq"] == "edgeq.cli:main"


# Makes the top-level modules named in argv[1] unimportable, as if not installed.
_BLOCKER = r"""
import contextlib, importlib.abc, io, json, sys
BLOCKED = set(sys.argv[1].split(","))

class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None

sys.meta_path.insert(0, Block())
"""
# Runs the CLI commands given as JSON in argv[2]; prints [[exit code, stdout, stderr], ...].
_BLOCKED_RUN = (
    _BLOCKER
    + r"""
from edgeq.cli.app import main
results = []
for argv in json.loads(sys.argv[2]):
    out, err, code = io.StringIO(), io.StringIO(), 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            main(argv)
        except SystemExit as e:
            code = int(e.code or 0)
    results.append([code, out.getvalue(), err.getvalue()])
print(json.dumps(results))
"""
)


def _run_blocked(commands: List[List[str]], cwd: Path) -> List[List]:
    """Run CLI commands in a fresh interpreter of this environment with TOOLCHAIN_LIBS unimportable."""
    argv = [sys.executable, "-c", _BLOCKED_RUN, ",".join(TOOLCHAIN_LIBS), json.dumps(commands)]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=str(cwd), env=env)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_toolchain_commands_without_their_libraries_name_the_extra(tmp_path: Path) -> None:
    """Without torch, onnx or pybullet the whole CLI still registers, and each toolchain command
    says in one line which extra to install (exit 2), instead of a traceback."""
    cases = [
        (["export", str(ZOO_MODEL), "-o", str(tmp_path / "m.onnx")], "tools"),
        (["calibrate", str(FP32), "-o", str(tmp_path / "m.int8.onnx")], "tools"),
        (["qat", str(ZOO_MODEL), "--sim", "-o", str(tmp_path / "q.onnx")], "tools"),
        (["train", "--iterations", "1", "-o", str(tmp_path / "run")], "tools"),
        (["info", "--all"], "tools"),
        (["init", "-o", str(tmp_path / "i.pt")], "tools"),
        (["evaluate", str(FP32)], "sim"),
        (["sim", "show", "-o", str(tmp_path / "show")], "sim"),
    ]
    (help_code, help_out, _), *results = _run_blocked([["--help"]] + [c for c, _ in cases], ROOT)
    assert help_code == 0 and all(c in help_out for c in ROBOT_COMMANDS + ("export", "train", "sim")), (
        help_out
    )
    for (_, extra), (code, _, err) in zip(cases, results):
        _one_line_error(code, err, extra)
    assert "torch is not installed (needed for edgeq export)" in results[0][2]
    assert list(tmp_path.iterdir()) == [], "a failed command left files behind"


def test_without_typer_the_command_says_what_to_install() -> None:
    """A ``--no-deps`` install that skipped the CLI's libraries: one line, exit 2."""
    code = _BLOCKER + "from edgeq.cli import main\nmain(['--help'])\n"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run(
        [sys.executable, "-c", code, "typer,rich"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=str(ROOT),
        env=env,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.strip() == (
        "error: the edgeq command needs typer, which is not installed; "
        "install it with: pip install 'typer>=0.12' 'rich>=13'"
    ), proc.stderr


def test_a_missing_library_that_is_no_extra_stays_a_traceback() -> None:
    """Only a known optional library that is really absent becomes the one-line message."""
    from edgeq.cli.app import _command_name, missing_extra

    assert missing_extra(ModuleNotFoundError("x", name="edgeq.nothing"), ["export"]) is None
    assert missing_extra(ModuleNotFoundError("x", name="sqlite_nothing"), ["export"]) is None
    if importlib.util.find_spec("torch") is not None:  # installed, but broken: show the real error
        assert missing_extra(ModuleNotFoundError("x", name="torch._C"), ["export"]) is None
    assert _command_name(["data", "synth", "-n", "3"]) == "data synth"
    assert _command_name(["--help"]) == "this command"


# ---------------------------------------------------------------- slow: a real runtime-only install


def _clean_env() -> Dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["PYTHONNOUSERSITE"] = "1"
    return env


def _sh(argv: List[str], cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(a) for a in argv],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=str(cwd),
        env=_clean_env(),
    )


def _build_wheel(tmp: Path) -> Path:
    if importlib.util.find_spec("setuptools") is None:
        pytest.fail(
            "setuptools is needed to build the wheel offline; install it with: pip install 'edgeq[dev]'"
        )
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    shutil.copytree(ROOT / "edgeq", src / "edgeq", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    proc = _sh(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "--disable-pip-version-check",
            "-q",
            "-w",
            tmp / "dist",
            src,
        ],
        tmp,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (wheel,) = (tmp / "dist").glob("edgeq-*.whl")
    return wheel


def _core_distributions(wheel: Path) -> List[importlib.metadata.Distribution]:
    """The wheel's Requires-Dist without extras, and theirs, recursively, as installed here."""
    try:
        from packaging.requirements import Requirement
    except ImportError:
        from pip._vendor.packaging.requirements import Requirement
    with zipfile.ZipFile(wheel) as z:
        meta = z.read(next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))).decode()
    todo = [
        Requirement(ln.split(":", 1)[1].strip())
        for ln in meta.splitlines()
        if ln.startswith("Requires-Dist:")
    ]
    seen: Dict[str, importlib.metadata.Distribution] = {}
    while todo:
        req = todo.pop()
        if req.marker is not None and not req.marker.evaluate({"extra": ""}):
            continue
        key = req.name.lower().replace("_", "-")
        if key in seen:
            continue
        try:
            dist = importlib.metadata.distribution(req.name)
        except importlib.metadata.PackageNotFoundError:
            pytest.fail(f"core dependency {req.name} is not installed here; run `make setup`")
        seen[key] = dist
        todo += [Requirement(r) for r in dist.requires or ()]
    return list(seen.values())


def _link_distribution(dist: importlib.metadata.Distribution, site: Path) -> None:
    """Link a distribution's top-level files (packages, modules, .libs, dist-info) into ``site``."""
    if not dist.files:
        pytest.fail(f"{dist.metadata['Name']} has no RECORD; cannot tell its files")
    tops = {f.parts[0] for f in dist.files if f.parts[0] not in ("..", "__pycache__")}
    for top in sorted(tops):
        target, link = Path(dist.locate_file(top)), site / top
        if target.exists() and not link.exists():
            link.symlink_to(target, target_is_directory=target.is_dir())


@pytest.fixture(scope="module")
def robot(tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    """A fresh venv with the wheel (``--no-deps``) and exactly its core dependencies."""
    tmp = tmp_path_factory.mktemp("robot")
    wheel = _build_wheel(tmp)
    env = tmp / "venv"
    proc = _sh([sys.executable, "-m", "venv", env], tmp)
    assert proc.returncode == 0, proc.stderr
    python = env / "bin" / "python"
    site = Path(
        _sh([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp).stdout.strip()
    )
    for dist in _core_distributions(wheel):
        _link_distribution(dist, site)
    proc = _sh(
        [
            python,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "--no-index",
            "--disable-pip-version-check",
            "-q",
            wheel,
        ],
        tmp,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    work = tmp / "work"
    work.mkdir()
    (tmp / "driver").mkdir()  # a folder of its own: a script's folder goes first on sys.path
    driver = tmp / "driver" / "edgeq_modules.py"  # runs the `edgeq` command, then lists the modules it loaded
    driver.write_text(
        "import atexit, json, sys\n"
        "out = sys.argv.pop(1)\n"
        "atexit.register(lambda: open(out, 'w').write(json.dumps(sorted(sys.modules))))\n"
        "sys.argv[0] = 'edgeq'\n"
        "from edgeq.cli import main\n"
        "main()\n"
    )
    return SimpleNamespace(
        wheel=wheel,
        python=python,
        edgeq=env / "bin" / "edgeq",
        site=site,
        work=work,
        driver=driver,
        loaded=set(),
    )


def _edgeq(robot: SimpleNamespace, *args: object, audit: bool = True) -> subprocess.CompletedProcess:
    """``edgeq ARGS`` on the robot install; with ``audit`` through the driver, noting loaded modules."""
    if not audit:
        return _sh([robot.edgeq, *args], robot.work)
    out = robot.work / "modules.json"
    proc = _sh([robot.python, robot.driver, out, *args], robot.work)
    if out.is_file():
        robot.loaded |= set(json.loads(out.read_text()))
        out.unlink()
    return proc


@pytest.mark.slow
def test_robot_install_is_runtime_only(robot: SimpleNamespace) -> None:
    code = (
        "import importlib.util as u, json, edgeq\n"
        f"print(json.dumps([edgeq.__file__, [m for m in {list(TOOLCHAIN_LIBS)!r} if u.find_spec(m)]]))\n"
    )
    proc = _sh([robot.python, "-c", code], robot.work)
    assert proc.returncode == 0, proc.stderr
    edgeq_file, importable = json.loads(proc.stdout)
    assert robot.site.resolve() in Path(edgeq_file).resolve().parents, (
        edgeq_file
    )  # the wheel, not the checkout
    assert importable == [], f"toolchain libraries leaked into the robot install: {importable}"
    proc = _sh([robot.python, "-m", "pip", "check", "--disable-pip-version-check"], robot.work)
    assert proc.returncode == 0, proc.stdout + proc.stderr  # every core dependency is there


@pytest.mark.slow
def test_wheel_carries_the_package_and_its_data_and_nothing_else(robot: SimpleNamespace) -> None:
    import edgeq

    with zipfile.ZipFile(robot.wheel) as z:
        names = [n for n in z.namelist() if not n.endswith("/")]
    dist_info = f"edgeq-{edgeq.__version__}.dist-info"
    assert {n.split("/")[0] for n in names} == {"edgeq", dist_info}, "only the package and its metadata"
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]
    in_wheel = {n for n in names if n.startswith("edgeq/")}
    in_checkout = {
        p.relative_to(ROOT).as_posix()
        for p in (ROOT / "edgeq").rglob("*")
        if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"
    }
    assert in_wheel == in_checkout, (
        f"missing from the wheel: {sorted(in_checkout - in_wheel)}; "
        f"not in the package: {sorted(in_wheel - in_checkout)}"
    )
    assert "edgeq/zoo/fcn-160-4l.pt" in in_wheel and "edgeq/zoo/README.md" in in_wheel
    size_mb = robot.wheel.stat().st_size / 1e6
    print(f"wheel {robot.wheel.name}: {size_mb:.1f} MB, {len(names)} files")
    assert size_mb < WHEEL_LIMIT_MB, f"wheel is {size_mb:.1f} MB"


@pytest.mark.slow
def test_help_backends_and_a_toolchain_command(robot: SimpleNamespace) -> None:
    proc = _edgeq(robot, "--help", audit=False)  # the installed console script itself
    assert proc.returncode == 0 and all(c in proc.stdout for c in ROBOT_COMMANDS), proc.stdout + proc.stderr
    proc = _edgeq(robot, "backends")
    assert proc.returncode == 0, proc.stderr
    rows = {ln.split()[0]: ln for ln in proc.stdout.splitlines() if ln.strip()}
    assert "available: yes" in rows["ort-int8"] and "available: yes" in rows["ort-fp32"], proc.stdout
    assert "pip install 'edgeq[tools]'" in rows["torch"], proc.stdout
    proc = _edgeq(robot, "export", ZOO_MODEL, "-o", robot.work / "m.onnx", audit=False)
    _one_line_error(proc.returncode, proc.stderr, "tools")
    assert "torch" in proc.stderr and not (robot.work / "m.onnx").exists()
    if "loop" in _edgeq(robot, "--help", audit=False).stdout:
        proc = _edgeq(robot, "loop", "--help")
        assert proc.returncode == 0, proc.stderr


@pytest.mark.slow
def test_bench_on_onnx_and_engine(robot: SimpleNamespace) -> None:
    out = robot.work / "bench.json"
    proc = _edgeq(
        robot, "bench", "--model", INT8, "--backend", "ort-int8", "--steps", 3, "--warmup", 1, "--json", out
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (row,) = json.loads(out.read_text())["rows"]
    assert row["backend"] == "ort-int8" and row["median_ms"] > 0, row
    # An engine without TensorRT (or without its build facts) gets as far as the TensorRT backend.
    engine = robot.work / "tiny-160.trt-int8.engine"
    engine.write_bytes(b"not an engine")
    proc = _edgeq(robot, "bench", "--model", engine, "--backend", "trt-int8", "--steps", 1)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("error: "), proc.stderr  # after bench's log lines
    assert "edgeq[tools]" not in proc.stderr and "No module named" not in proc.stderr, proc.stderr


@pytest.mark.slow
def test_compare_and_build_engine(robot: SimpleNamespace) -> None:
    out = robot.work / "compare.json"
    # copies: compare caches its states and fp32 reference beside model A, never in the source tree
    fp32, int8 = robot.work / FP32.name, robot.work / INT8.name
    shutil.copy2(FP32, fp32)
    shutil.copy2(INT8, int8)
    # synthetic tabletops: the default policy states (--data sim) need the simulator, edgeq[sim]
    proc = _edgeq(robot, "compare", fp32, int8, "--images", 2, "--data", "synth", "--json", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert json.loads(out.read_text()), proc.stdout
    proc = _edgeq(robot, "build-engine", FP32, "--precision", "fp16", "-o", robot.work / "t.engine")
    _one_line_error(proc.returncode, proc.stderr, "tensorrt")  # no TensorRT here: the one line, no torch
    assert not (robot.work / "t.engine").exists()


@pytest.mark.slow
def test_runtime_step_matches_the_development_install(robot: SimpleNamespace) -> None:
    """The installed runtime decides as the checkout's does (tested against torch elsewhere)."""
    code = (
        "import json, sys, numpy as np\n"
        "from edgeq import Runtime\n"
        "s = np.load(sys.argv[2])\n"
        "with Runtime(sys.argv[1], backend='ort-int8') as rt:\n"
        "    acts = [rt.step(c, d, previous=None) for c, d in zip(s['color'], s['depth'])]\n"
        "print(json.dumps([[list(a.key()), a.q, list(a.position), 'torch' in sys.modules] for a in acts]))\n"
    )
    proc = _sh([robot.python, "-c", code, INT8, SCENES], robot.work)
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    from edgeq.runtime.runtime import Runtime

    scenes = np.load(SCENES)
    with Runtime(INT8, backend="ort-int8") as rt:
        want, maps = [], []
        for c, d in zip(scenes["color"], scenes["depth"]):
            want.append(rt.step(c, d, previous=None))
            maps.append(rt.last_q)
    for g, q in zip(got, maps):  # the same INT8 file and ORT build: equal up to float rounding
        assert_same_or_tied(g[0], q, 1e-6)
    np.testing.assert_allclose([g[1] for g in got], [a.q for a in want], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose([g[2] for g in got], [a.position for a in want], atol=1e-9)
    assert not any(g[3] for g in got)


@pytest.mark.slow
def test_robot_commands_load_only_python38_checked_modules(robot: SimpleNamespace) -> None:
    """Every edgeq module the robot-side commands loaded is covered by ``edgeq.cli.ROBOT_MODULES``
    (so tests/test_py38.py checks it), and none of them is toolchain."""
    if not robot.loaded:
        pytest.skip("runs after the command tests, which record what they load")
    code = (
        "import importlib, json, pkgutil, sys, edgeq.cli, edgeq.runtime\nfor m in edgeq.cli.ROBOT_MODULES: "
        "importlib.import_module(m)\nfor m in pkgutil.walk_packages(edgeq.runtime.__path__, "
        "'edgeq.runtime.'): importlib.import_module(m.name)\nprint(json.dumps(sorted(sys.modules)))\n"
    )
    proc = _sh([robot.python, "-c", code], robot.work)
    assert proc.returncode == 0, proc.stderr
    covered: Set[str] = set(json.loads(proc.stdout.strip().splitlines()[-1]))
    loaded = {m for m in robot.loaded if m == "edgeq" or m.startswith("edgeq.")}
    assert loaded - covered == set(), "add these to edgeq.cli.ROBOT_MODULES"
    toolchain = [m for m in covered | loaded if m.startswith(TOOLCHAIN_PACKAGES)]
    assert toolchain == [], toolchain
    assert not [m for m in robot.loaded if m.partition(".")[0] in TOOLCHAIN_LIBS]
