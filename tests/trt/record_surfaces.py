"""Record the TensorRT Python API surface of each supported version into ``surfaces/<version>.json``.

``make trt-surfaces`` runs this. For each binding wheel on the package index
(``tensorrt-bindings==8.6.1``, ``tensorrt-cu12-bindings==10.0.1 / 10.3.0 / 10.16.1.11 / 11.4.0.106``)
it downloads the wheel (``pip download --no-deps``), compiles a stand-in for the native
libraries the bindings link (``libnvinfer.so.N`` etc.: the few entry points they import, returning
nothing, see :data:`STAND_IN_C`), imports the bindings in a subprocess and writes every class, its
members (method parameter names, ``property``, enum values) and the module-level functions.
TensorRT 8.5 (JetPack 5.1) has no wheel: ``--sources DIR`` (a checkout of NVIDIA/TensorRT at
``release/8.5``) parses its pybind11 sources (``python/src``) and C++ headers (enum values) instead;
such a file says ``"from": "sources"``, and a method whose parameters the sources do not name
(``arg0`` bindings, or none) is recorded as ``"*"`` (any call shape). Checked against the
8.6.1 wheel with the same parser on ``release/8.6``: members and enum values agree except enum
aliases and a handful of unnamed parameters.

The surface tests (:mod:`tests.trt.test_surfaces`) build strict mocks from these files, so they
prove names and call shapes per version, never numerics. Needs ``cc`` and the network; run by hand.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import re
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Dict, List, Union

HERE = Path(__file__).resolve().parent
SURFACES = HERE / "surfaces"
WHEELS = {
    "8.6.1": "tensorrt-bindings==8.6.1",
    "10.0.1": "tensorrt-cu12-bindings==10.0.1",
    "10.3.0": "tensorrt-cu12-bindings==10.3.0",
    "10.16.1.11": "tensorrt-cu12-bindings==10.16.1.11",
    "11.4.0.106": "tensorrt-cu12-bindings==11.4.0.106",
}
STAND_IN_C = r"""
/* Stand-in for TensorRT's native libraries: the entry points the Python bindings link, returning
   nothing. Enough to import the bindings and read their classes; no TensorRT call can run. */
void *createInferBuilder_INTERNAL(void *l, int v) { return 0; }
void *createInferRuntime_INTERNAL(void *l, int v) { return 0; }
void *createInferRefitter_INTERNAL(void *e, void *l, int v) { return 0; }
void *createNvOnnxParser_INTERNAL(void *n, void *l, int v) { return 0; }
void *createNvOnnxParserRefitter_INTERNAL(void *r, void *l, int v) { return 0; }
int getNvOnnxParserVersion(void) { return PARSER_VERSION; }
void *getPluginRegistry(void) { return 0; }
void *getBuilderPluginRegistry(int c) { return 0; }
int initLibNvInferPlugins(void *l, const char *ns) { return 0; }
void *_ZN11nvuffparser15createUffParserEv(void) { return 0; }
void _ZN11nvuffparser8FieldMapC1EPKcPKvNS_9FieldTypeEi(void) {}
void *_ZN14nvcaffeparser117createCaffeParserEv(void) { return 0; }
void _ZN14nvcaffeparser123shutdownProtobufLibraryEv(void) {}
"""
KEPT_DUNDERS = ("__init__", "__iter__", "__len__", "__getitem__", "__enter__", "__exit__", "__int__")
Member = Union[str, List[str]]  # "property" | "attribute" | "*" (overloaded) | parameter names


# ---- recording an imported module (runs in the subprocess) ------------------------------------


def _params_from_doc(doc: str) -> Member:
    """Parameter names (``name=`` when defaulted, no ``self``) from a pybind11 signature line."""
    first = (doc or "").strip().splitlines()[0] if (doc or "").strip() else ""
    if first.startswith("Overloaded function") or "(" not in first:
        return "*"
    inner = first[first.index("(") + 1 :]
    depth, cur, parts = 0, "", []
    for ch in inner:
        if ch in "([{":
            depth += 1
        elif ch in ")]}":
            if depth == 0:
                break
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    parts.append(cur)
    names = []
    for p in (x.strip() for x in parts):
        if not p or p.startswith("*"):
            if p.startswith("*"):
                return "*"
            continue
        name = p.split(":")[0].split("=")[0].strip()
        if name == "self":
            continue
        names.append(name + ("=" if "=" in p else ""))
    return names


def _member(cls: type, name: str) -> Member:
    raw = inspect.getattr_static(cls, name)
    if isinstance(raw, property) or type(raw).__name__ == "property":
        return "property"
    if not callable(raw) and not isinstance(raw, (staticmethod, classmethod)):
        return "attribute"
    return _params_from_doc(getattr(getattr(cls, name), "__doc__", "") or "")


def record_module(trt: Any, label: str) -> Dict[str, Any]:
    """The surface of an imported ``tensorrt`` module: classes, members, enums, functions."""
    classes: Dict[str, Any] = {}
    functions: Dict[str, Member] = {}
    attributes: Dict[str, str] = {}
    for name in sorted(vars(trt)):
        if name.startswith("_"):
            continue
        obj = getattr(trt, name)
        if not isinstance(obj, type) and isinstance(type(obj), type) and hasattr(type(obj), "__members__"):
            attributes[name] = f"{type(obj).__name__}.{obj.name}"  # e.g. float32 = DataType.FLOAT
            continue
        if isinstance(obj, type) and obj.__name__ != name:
            attributes[name] = obj.__name__  # an alias, e.g. ResizeMode = InterpolationMode
            continue
        if isinstance(obj, type):
            members = getattr(obj, "__members__", None)
            entry: Dict[str, Any] = {"members": {}}
            if isinstance(members, dict) and members:
                entry["enum"] = {k: int(v) for k, v in members.items()}
            for m in sorted(dir(obj)):
                if (m.startswith("_") and m not in KEPT_DUNDERS) or m in entry.get("enum", {}):
                    continue
                try:
                    entry["members"][m] = _member(obj, m)
                except AttributeError:
                    continue
            classes[name] = entry
        elif callable(obj):
            functions[name] = _params_from_doc(getattr(obj, "__doc__", "") or "")
    return {
        "version": str(trt.__version__),
        "from": label,
        "functions": functions,
        "classes": classes,
        "attributes": attributes,
    }


# ---- recording pybind11 sources (TensorRT 8.5) ------------------------------------------------


def _past_string(text: str, i: int) -> int:
    """Index of the closing quote of the C++ string literal opening at ``text[i] == '"'``."""
    i += 1
    while i < len(text) and text[i] != '"':
        i += 2 if text[i] == "\\" else 1
    return i


def _balanced(text: str, start: int) -> int:
    """Index just past the parenthesis group opening at ``text[start] == '('`` (strings skipped)."""
    depth, i, n = 0, start, len(text)
    while i < n:
        ch = text[i]
        if ch == '"':
            i = _past_string(text, i)
        elif ch == "(":
            depth += 1
        elif ch == ")":
            depth -= 1
            if depth == 0:
                return i + 1
        i += 1
    return n


def _cpp_enums(headers: str) -> Dict[str, Dict[str, int]]:
    """``enum class Name : T { kA = 0, kB, ... }`` values from the C++ headers."""
    out: Dict[str, Dict[str, int]] = {}
    for m in re.finditer(r"enum class (\w+)\s*(?::\s*[\w:]+)?\s*\{(.*?)\};", headers, re.S):
        values, nxt = {}, 0
        body = re.sub(r"//[^\n]*|/\*.*?\*/", "", m.group(2), flags=re.S)
        for item in body.split(","):
            item = item.strip()
            if not item:
                continue
            key, _, val = item.partition("=")
            key = key.split()[0] if key.split() else key  # "kDEFAULT TRT_DEPRECATED_ENUM"
            val = val.strip()
            if val:
                try:
                    nxt = int(val, 0)
                except ValueError:
                    ref = re.sub(r"^\w+::", "", val)
                    nxt = values.get(ref, nxt)
            values[key] = nxt
            nxt += 1
        out[m.group(1)] = values
    return out


def _statements(src: str) -> List[str]:
    """C++ statements split at ``;`` outside parentheses and strings (comments removed)."""
    src = re.sub(r"//[^\n]*|/\*.*?\*/", "", src, flags=re.S)
    out, depth, i, n, begin = [], 0, 0, len(src), 0
    while i < n:
        ch = src[i]
        if ch == '"':
            i = _past_string(src, i)
        elif ch == "(":
            depth += 1
        elif ch == ")":
            depth = max(depth - 1, 0)
        elif ch == ";" and depth == 0:
            out.append(src[begin:i])
            begin = i + 1
        i += 1
    return out


DECL = re.compile(r"py::(class_|enum_)<(.*?)>\s*(\w+)?\s*[({]\s*(\w+)\s*,\s*\"(\w+)\"", re.S)
DEFS = re.compile(
    r"\.(def|def_static|def_property|def_property_readonly|def_readwrite|def_readonly)\(\s*\"(\w+)\""
)


def _params(call: str) -> List[str]:
    return [a.group(1) + ("=" if a.group(2) else "") for a in re.finditer(r"\"(\w+)\"_a(\s*=)?", call)]


def record_sources(root: Path, version: str) -> Dict[str, Any]:
    """The surface parsed from a TensorRT source checkout (``python/src`` + ``include``)."""
    src = "\n".join(p.read_text(errors="replace") for p in sorted((root / "python" / "src").rglob("*.cpp")))
    headers = "\n".join(p.read_text(errors="replace") for p in sorted((root / "include").glob("*.h")))
    cpp_enums = _cpp_enums(headers)
    classes: Dict[str, Any] = {}
    cpp_to_py: Dict[str, str] = {}
    bases: Dict[str, List[str]] = {}
    var_to_py: Dict[str, str] = {}
    functions: Dict[str, Member] = {}
    for stmt in _statements(src):
        m = DECL.search(stmt)
        name = None
        if m:
            kind, targs, var, parent, name = m.groups()
            cpp = [t.strip().split("::")[-1] for t in targs.split(",")]
            entry = classes.setdefault(name, {"members": {}})
            cpp_to_py.setdefault(cpp[0], name)
            bases[name] = cpp[1:]
            if var:
                var_to_py[var] = name
            if kind == "enum_":
                vals = cpp_enums.get(cpp[0], {})
                entry["enum"] = {}
                for v in re.finditer(r"\.value\(\s*\"(\w+)\"\s*,\s*[\w:]*::(\w+)", stmt):
                    entry["enum"][v.group(1)] = vals.get(v.group(2), len(entry["enum"]))
                owner = classes.get(var_to_py.get(parent, ""))
                if owner is not None:  # nested enum (e.g. ILogger.Severity), maybe exported into the class
                    owner["members"][name] = "*"
                    if ".export_values" in stmt:
                        for k in entry["enum"]:
                            owner["members"][k] = "attribute"
            body = stmt[m.end() :]
        else:
            lead = re.match(r"\s*(\w+)\s*\.", stmt)
            if lead and lead.group(1) in var_to_py:
                name, body = var_to_py[lead.group(1)], stmt
            for f in re.finditer(r"\bm\.def\(\s*\"(\w+)\"", stmt):
                functions[f.group(1)] = _params(stmt[f.start() + 5 : _balanced(stmt, f.start() + 5)])
        if name is None:
            continue
        entry = classes[name]
        for d in DEFS.finditer(body):
            mname = d.group(2)
            if mname.startswith("_") and mname not in KEPT_DUNDERS:
                continue
            if d.group(1) in ("def", "def_static"):
                open_at = d.start() + len(d.group(1)) + 1
                params: Member = _params(body[open_at : _balanced(body, open_at)])
                if not params:  # unnamed (arg0) or no parameters: the sources do not say which
                    params = "*"
                prev = entry["members"].get(mname)
                entry["members"][mname] = "*" if prev is not None and prev != params else params
            else:
                entry["members"][mname] = "property"
        if "py::init" in body and "__init__" not in entry["members"]:
            entry["members"]["__init__"] = "*"
    for _ in range(3):  # inherited members, a few levels deep
        for name, bs in bases.items():
            for b in bs:
                parent = classes.get(cpp_to_py.get(b, ""))
                if parent and parent is not classes[name]:
                    for k, v in parent["members"].items():
                        classes[name]["members"].setdefault(k, v)
    attributes: Dict[str, str] = {}
    for a in re.finditer(r"m\.attr\(\"(\w+)\"\)\s*=\s*(?:(\w+)::k(\w+)|m\.attr\(\"(\w+)\"\))", src):
        name, enum_cls, value, alias = a.groups()
        if alias:
            attributes[name] = alias
        elif enum_cls in cpp_to_py and "enum" in classes[cpp_to_py[enum_cls]]:
            py_enum = cpp_to_py[enum_cls]
            cpp_vals = cpp_enums.get(enum_cls, {})
            num = cpp_vals.get("k" + value)
            names = [k for k, v in classes[py_enum]["enum"].items() if v == num]
            attributes[name] = f"{py_enum}.{names[0]}" if names else f"{py_enum}.?"
    init = root / "python" / "packaging" / "tensorrt" / "__init__.py"
    if init.is_file():
        text = init.read_text()
        for f in re.finditer(r"^def (\w+)\(([^)]*)\)", text, re.M):
            if not f.group(1).startswith("_"):
                functions[f.group(1)] = [
                    p.strip().split("=")[0] + ("=" if "=" in p else "")
                    for p in f.group(2).split(",")
                    if p.strip()
                ]
        for f in re.finditer(r"^\s*(\w+)\.(__enter__|__exit__) =", text, re.M):
            if f.group(1) in classes:
                classes[f.group(1)]["members"][f.group(2)] = "*"
    for entry in classes.values():
        entry["members"] = dict(sorted(entry["members"].items()))
    return {
        "version": version,
        "from": "sources",
        "functions": dict(sorted(functions.items())),
        "classes": dict(sorted(classes.items())),
        "attributes": dict(sorted(attributes.items())),
    }


# ---- driver --------------------------------------------------------------------------------------


def _stand_ins(work: Path, major: int) -> Path:
    """Compile the stand-in native libraries the bindings of TensorRT ``major`` link."""
    out = work / f"stand-in-{major}"
    out.mkdir(parents=True, exist_ok=True)
    c = work / "stand_in.c"
    c.write_text(STAND_IN_C)
    names = ["libnvinfer", "libnvonnxparser", "libnvinfer_plugin"] + (["libnvparsers"] if major == 8 else [])
    for n in names:
        so = f"{n}.so.{major}"
        subprocess.run(
            [
                "cc",
                "-shared",
                "-fPIC",
                f"-DPARSER_VERSION={major}000",
                "-o",
                str(out / so),
                str(c),
                f"-Wl,-soname,{so}",
            ],
            check=True,
        )
    return out


def record_wheel(version: str, requirement: str, work: Path) -> Dict[str, Any]:
    """Download, unpack and record one binding wheel (in a subprocess with the stand-ins)."""
    wheels = work / "wheels"
    wheels.mkdir(parents=True, exist_ok=True)
    subprocess.run(
        [sys.executable, "-m", "pip", "download", "-q", "--no-deps", "-d", str(wheels), requirement],
        check=True,
    )
    wheel = next(p for p in wheels.glob("*.whl") if f"-{version}-" in p.name)
    target = work / "unpacked" / version
    with zipfile.ZipFile(wheel) as z:
        z.extractall(target)
    env = dict(
        os.environ, PYTHONPATH=str(target), LD_LIBRARY_PATH=str(_stand_ins(work, int(version.split(".")[0])))
    )
    code = (
        "import json, sys; sys.path.insert(0, sys.argv[1]); "
        "import record_surfaces as r, tensorrt_bindings as t; "
        "print(json.dumps(r.record_module(t, sys.argv[2])))"
    )
    res = subprocess.run(
        [sys.executable, "-c", code, str(HERE), f"wheel {requirement}"],
        env=env,
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(res.stdout)


def write_surface(surface: Dict[str, Any]) -> Path:
    SURFACES.mkdir(exist_ok=True)
    path = SURFACES / f"{surface['version']}.json"
    path.write_text(json.dumps(surface, indent=1, sort_keys=True) + "\n")
    return path


def main(argv: Union[List[str], None] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--versions", default=",".join(WHEELS), help="wheel versions to record")
    ap.add_argument("--sources", type=Path, help="NVIDIA/TensorRT checkout at release/8.5 (records 8.5)")
    ap.add_argument("--source-version", default="8.5", help="version label of --sources")
    ap.add_argument("--work", type=Path, help="download/compile folder [default: a temp folder]")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        for v in [x for x in args.versions.split(",") if x]:
            print(f"wrote {write_surface(record_wheel(v, WHEELS[v], work))}")
    if args.sources is not None:
        print(f"wrote {write_surface(record_sources(args.sources, args.source_version))}")
    elif not (SURFACES / f"{args.source_version}.json").is_file():
        print(
            "TensorRT 8.5 not recorded: pass --sources DIR (NVIDIA/TensorRT at release/8.5)", file=sys.stderr
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
