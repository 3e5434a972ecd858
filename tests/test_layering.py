"""The layering of docs/layout.md, checked on the source with ``ast`` (no module is imported).

- ``edgeq/runtime/`` imports nothing of the toolchain: every ``import`` / ``from ... import``
  anywhere in its files (functions included, relative imports resolved) names the runtime itself
  or a shared helper (:data:`SHARED`); there is no allowed list. The toolchain code two backends
  call (the checkpoint reader, the torch2trt conversion) is registered in ``edgeq.providers``;
- every import in edgeq follows the import order that docs/layout.md states (its order line,
  parsed here), with no exception: the doc says that no import climbs, and names none;
- no import cycle anywhere in edgeq (imports under ``if TYPE_CHECKING:`` never run and are left out);
- docs/layout.md and the README's layout name what the tree holds, and nothing it does not.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Set, Tuple

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "edgeq"
LAYOUT = ROOT / "docs" / "layout.md"

#: What the runtime may import from the rest of edgeq: errors, atomic files, the version string, and the
#: table of functions the toolchain lends it (``edgeq.providers``).
SHARED = ("edgeq.errors", "edgeq.fileio", "edgeq.version", "edgeq.providers")
#: The line of docs/layout.md that states the import order (floors separated by ``<-``).
ORDER_LEAD = "Import order:"


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def edgeq_modules(pkg: Path = PKG) -> Dict[str, Path]:
    return {module_name(p, pkg.parent): p for p in sorted(pkg.rglob("*.py"))}


def _type_checking_nodes(tree: ast.AST) -> Set[int]:
    """ids of the import nodes under ``if TYPE_CHECKING:`` (they never run)."""
    out: Set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.dump(node.test):
            for stmt in node.body:
                out.update(id(n) for n in ast.walk(stmt))
    return out


def imports_of(
    path: Path, modules: Dict[str, Path], with_type_checking: bool = True
) -> Iterator[Tuple[str, int, bool]]:
    """(edgeq module imported, line, inside a function) for every import node of ``path``."""
    name = next(m for m, p in modules.items() if p == path)
    tree = ast.parse(path.read_text(encoding="utf-8"))
    skip = set() if with_type_checking else _type_checking_nodes(tree)
    in_function: Set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            in_function.update(id(n) for n in ast.walk(node) if n is not node)
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        targets: List[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)] if node.level > 1 else package
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # ``from pkg import sub`` imports the module pkg.sub when there is one
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in modules else mod for a in node.names]
        for t in targets:
            while t not in modules and "." in t:
                t = t.rsplit(".", 1)[0]
            if t in modules and t != name:
                yield t, node.lineno, id(node) in in_function


def upward_imports(pkg: Path = PKG) -> List[str]:
    """The runtime's imports of edgeq modules that are neither the runtime nor shared, one line each."""
    modules = edgeq_modules(pkg)
    bad = []
    for path in sorted((pkg / "runtime").rglob("*.py")):
        rel = path.relative_to(pkg.parent).as_posix()
        for target, line, lazy in imports_of(path, modules):
            if target == "edgeq.runtime" or target.startswith("edgeq.runtime.") or target in SHARED:
                continue
            bad.append(f"{rel}:{line} imports {target}" + (" (inside a function)" if lazy else ""))
    return bad


def room(module: str) -> str:
    """The folder or top-level module of edgeq a module belongs to (``edgeq.quant.ptq`` -> ``quant``);
    ``edgeq`` for the package top."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "edgeq"


def stated_order(text: str) -> Dict[str, int]:
    """{room: floor} from docs/layout.md's order line."""
    lines = [line for line in text.splitlines() if line.startswith(ORDER_LEAD)]
    assert len(lines) == 1, f"docs/layout.md has {len(lines)} lines starting {ORDER_LEAD!r}; expected 1"
    floors: Dict[str, int] = {}
    for i, floor in enumerate(lines[0][len(ORDER_LEAD) :].strip().rstrip(".").split("<-")):
        names = re.findall(r"`([^`]+)`", floor)
        assert names, f"an empty floor in the order line: {floor!r}"
        for n in names:
            assert n not in floors, f"the order line names {n} twice"
            floors[n] = i
    return floors


def order_breaks(pkg: Path, floors: Dict[str, int]) -> List[str]:
    """The imports that do not go down the stated floors, one line each.

    Every import counts, inside functions too (TYPE_CHECKING ones never run). Rooms of one floor do
    not import each other; the package top (``edgeq/__init__.py``) stands above every floor."""
    modules = edgeq_modules(pkg)
    rooms = {room(m) for m in modules} - {"edgeq"}
    bad = [f"docs/layout.md's order line does not place {r}" for r in sorted(rooms - set(floors))]
    bad += [
        f"docs/layout.md's order line names {r}, which is not in edgeq" for r in sorted(set(floors) - rooms)
    ]
    for name, path in modules.items():
        for target, line, _ in imports_of(path, modules, with_type_checking=False):
            a, b = room(name), room(target)
            if b == "edgeq" and a != "edgeq":
                bad.append(f"{path.relative_to(pkg.parent).as_posix()}:{line} {a} imports the package top")
                continue
            if a == b or a == "edgeq" or a not in floors or b not in floors:
                continue
            if floors[b] < floors[a]:
                continue
            how = "same floor" if floors[a] == floors[b] else "a higher floor"
            bad.append(f"{path.relative_to(pkg.parent).as_posix()}:{line} {a} imports {b} ({how})")
    return bad


def import_cycle(pkg: Path = PKG) -> Optional[List[str]]:
    """One import cycle among edgeq's modules (a list ending where it starts), or None."""
    modules = edgeq_modules(pkg)
    graph = {
        m: sorted({t for t, _, _ in imports_of(p, modules, with_type_checking=False)})
        for m, p in modules.items()
    }
    state: Dict[str, int] = {}  # 1 on the current path, 2 done
    path: List[str] = []

    def visit(m: str) -> Optional[List[str]]:
        state[m] = 1
        path.append(m)
        for d in graph[m]:
            if state.get(d) == 1:
                return path[path.index(d) :] + [d]
            if d not in state:
                found = visit(d)
                if found:
                    return found
        path.pop()
        state[m] = 2
        return None

    for m in graph:
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


# -- the rules on this tree -------------------------------------------------------------------
def test_runtime_imports_no_toolchain_module() -> None:
    assert upward_imports() == []


def test_every_import_follows_the_order_docs_layout_states() -> None:
    text = LAYOUT.read_text(encoding="utf-8")
    assert "No import climbs" in text and "- climbs:" not in text, (
        "docs/layout.md says that no import climbs against its order line, and names none"
    )
    assert order_breaks(PKG, stated_order(text)) == []


def test_layout_names_the_runtime_s_shared_helpers() -> None:
    text = LAYOUT.read_text(encoding="utf-8")
    runtime_part = text.split("## The toolchain", 1)[0]
    for helper in SHARED:
        assert f"`{helper}`" in runtime_part, f"docs/layout.md's runtime section does not name {helper}"


def test_no_import_cycles_in_edgeq() -> None:
    assert import_cycle() is None


# -- the checks can fail --------------------------------------------------------------------
def _write(root: Path, files: Dict[str, str]) -> Path:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text, encoding="utf-8")
    return root / "edgeq"


def test_an_upward_import_is_found_also_when_lazy_or_relative(tmp_path: Path) -> None:
    pkg = _write(
        tmp_path,
        {
            "edgeq/__init__.py": "",
            "edgeq/errors.py": "",
            "edgeq/providers.py": "",
            "edgeq/models/__init__.py": "",
            "edgeq/models/checkpoint.py": "",
            "edgeq/data/__init__.py": "",
            "edgeq/runtime/__init__.py": "from . import spec\nfrom ..errors import x\nfrom .. "
            "import providers\n",
            "edgeq/runtime/spec.py": "def f():\n    from ..data import open_source\n",
            "edgeq/runtime/backends/__init__.py": "from ...models.checkpoint import load\n",
        },
    )
    assert upward_imports(pkg) == [
        "edgeq/runtime/backends/__init__.py:1 imports edgeq.models.checkpoint",
        "edgeq/runtime/spec.py:2 imports edgeq.data (inside a function)",
    ]


def test_an_import_against_the_stated_order_is_found(tmp_path: Path) -> None:
    pkg = _write(
        tmp_path,
        {
            "edgeq/__init__.py": "def f():\n    from .cli import app\n",
            "edgeq/errors.py": "",
            "edgeq/runtime/__init__.py": "from ..errors import x\n",
            "edgeq/data/__init__.py": "from ..runtime import y\n",
            "edgeq/sim/__init__.py": "def g():\n    from ..data import z\n",
            "edgeq/cli/__init__.py": "from ..data import z\n",
            "edgeq/recipe.py": "from .cli import app\nfrom .data import z\n",
        },
    )
    floors = stated_order("Import order: `errors` <- `runtime` <- `sim`, `data` <- `recipe` <- `cli`.\n")
    assert floors == {"errors": 0, "runtime": 1, "sim": 2, "data": 2, "recipe": 3, "cli": 4}
    assert order_breaks(pkg, floors) == [
        "edgeq/recipe.py:1 recipe imports cli (a higher floor)",
        "edgeq/sim/__init__.py:2 sim imports data (same floor)",
    ]
    floors.pop("errors")
    bad = order_breaks(pkg, floors)
    assert bad[0] == "docs/layout.md's order line does not place errors"
    assert "edgeq/recipe.py:1 recipe imports cli (a higher floor)" in bad


def test_a_cycle_is_found_also_through_lazy_imports(tmp_path: Path) -> None:
    pkg = _write(
        tmp_path,
        {
            "edgeq/__init__.py": "",
            "edgeq/bench/__init__.py": "",
            "edgeq/bench/run.py": "from .peers import x\n",
            "edgeq/bench/peers.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .stats "
            "import y\ndef f():\n    from . import run\n",
            "edgeq/bench/stats.py": "from .peers import z\n",
        },
    )
    assert import_cycle(pkg) == ["edgeq.bench.peers", "edgeq.bench.run", "edgeq.bench.peers"]
    (pkg / "bench" / "peers.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .stats import y\n"
    )
    assert import_cycle(pkg) is None  # TYPE_CHECKING imports never run


# -- docs/layout.md and the README's layout match the tree ---------------------------------------
def _layout_names() -> Dict[str, Set[str]]:
    """Backticked first-column names of docs/layout.md's tables, per section base folder."""
    names: Dict[str, Set[str]] = {}
    base = None
    for line in LAYOUT.read_text(encoding="utf-8").splitlines():
        head = re.match(r"^## .*?`(edgeq/[^`]*)`", line)
        if head:
            base = head.group(1).rstrip("/")
        elif line.startswith("## "):
            base = "edgeq"
        if base and line.startswith("| `"):
            cell = line.split("|")[1]
            names.setdefault(base, set()).update(re.findall(r"`([^`]+)`", cell))
    return names


def _packages() -> List[Path]:
    return sorted(p.parent for p in PKG.rglob("__init__.py"))


def test_every_name_in_layout_exists() -> None:
    names = _layout_names()
    assert set(names) == {"edgeq/runtime", "edgeq"}
    for base, found in names.items():
        for n in found:
            assert (ROOT / base / n.rstrip("/")).exists(), (
                f"docs/layout.md names {base}/{n}, which does not exist"
            )


def test_layout_names_every_package_and_every_module_of_the_two_layers() -> None:
    names = _layout_names()
    shown = {f"{b}/{n.rstrip('/')}" for b, found in names.items() for n in found}
    shown |= set(names)  # a section's own folder (edgeq/runtime)
    want = {p.relative_to(ROOT).as_posix() for p in _packages() if p != PKG}
    want |= {
        p.relative_to(ROOT).as_posix()
        for d in (PKG, PKG / "runtime")
        for p in d.glob("*.py")
        if p.name not in ("__init__.py", "__main__.py")
    }
    missing = sorted(
        w
        for w in want
        if w not in shown and not any(w.startswith(s + "/") for s in shown if s.endswith("backends"))
    )
    assert missing == [], f"docs/layout.md does not name: {missing}"


def test_readme_layout_names_every_package_and_nothing_else() -> None:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    block = text.split("## Layout", 1)[1].split("```", 2)[1]
    named = set(re.findall(r"(?<![\w./])([a-z_]+/)(?=[\s)]|$)", block.split("examples/")[0]))
    top = {p.name + "/" for p in _packages() if p.parent == PKG} | {"edgeq/", "zoo/"}
    nested = {p.name + "/" for p in _packages() if p.parent != PKG and p != PKG}
    assert top <= named, f"README layout does not name: {sorted(top - named)}"
    assert named <= top | nested, (
        f"README layout names folders that do not exist: {sorted(named - top - nested)}"
    )


# -- the design the code cites is in the repo -------------------------------------------------
def test_every_design_reference_names_a_section_of_docs_design_md() -> None:
    design = (ROOT / "docs" / "design.md").read_text(encoding="utf-8")
    sections = set(re.findall(r"^#{2,3} (\d+(?:\.\d+)?)\.? ", design, flags=re.M))
    files = [
        p
        for d in ("edgeq", "tests", "docs", "examples", "runtimes")
        for p in (ROOT / d).rglob("*")
        if p.suffix in (".py", ".md", ".yaml", ".txt") and p.is_file()
    ] + [ROOT / "README.md"]
    cited: Dict[str, Set[str]] = {}
    for p in files:
        text = p.read_text(encoding="utf-8", errors="replace")
        outside = "DESIGN" + ".md"  # the notes this project started from, not in the repo
        assert outside not in text, (
            f"{p.relative_to(ROOT)} cites {outside}, which is not in the repo: cite docs/design.md"
        )
        for ref in re.findall(
            r"design\.md`? ((?:§\d+(?:\.\d+)?(?:-\d+(?:\.\d+)?)?(?:,? (?:and )?)?)+)", text
        ):
            for num in re.findall(r"§(\d+(?:\.\d+)?)(?:-(\d+(?:\.\d+)?))?", ref):
                for n in num:
                    if n:
                        cited.setdefault(n, set()).add(p.relative_to(ROOT).as_posix())
    assert cited, "no references found: the pattern is wrong"
    unknown = {n: sorted(w) for n, w in cited.items() if n not in sections}
    assert unknown == {}, f"docs/design.md has no such section: {unknown}"
