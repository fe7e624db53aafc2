"""The package's import graph has no circle (issue 22, section 4): every import,
at module level or inside a function, points down."""
import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "drake_mfc"


def import_graph() -> dict[str, set[str]]:
    mods = {}
    for f in PKG.rglob("*.py"):
        name = ".".join(f.relative_to(PKG.parent).with_suffix("").parts)
        mods[name[:-9] if name.endswith(".__init__") else name] = f
    graph = {m: set() for m in mods}
    for m, f in mods.items():
        pkg = m if f.name == "__init__.py" else m.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split(".")[:len(pkg.split(".")) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                subs = [f"{target}.{a.name}" for a in node.names]
                names = [c for c in subs if c in mods]
                if len(names) < len(subs):        # a name that is not a submodule: the module itself
                    names.append(target)
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            graph[m].update(n for n in names if n in mods and n != m)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_has_no_circle():
    found = cycles(import_graph())
    assert found == [], f"modules importing each other in a circle: {found}"


def test_the_cycle_finder_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    g = import_graph()
    assert "drake_mfc.env.resolve" in g["drake_mfc.env.evaluate"] and "drake_mfc.common.shipped" in g["drake_mfc.learn.policy"]


@pytest.mark.long
def test_one_module_per_command():
    """drake_mfc/cli/ holds one module per command, each with register(sub) and
    run(args), all listed in COMMANDS (a file left out of it, or a command whose
    module is gone, fails here); commands share code only through the private
    _common/_flight modules, never by importing each other."""
    import importlib

    from drake_mfc.cli import COMMANDS, build_parser

    files = sorted(f.stem for f in (PKG / "cli").glob("*.py") if not f.name.startswith("_"))
    assert sorted(COMMANDS) == files
    graph = import_graph()
    for name in COMMANDS:
        mod = importlib.import_module(f"drake_mfc.cli.{name}")
        assert callable(mod.register) and callable(mod.run), name
        assert not graph[f"drake_mfc.cli.{name}"] & {f"drake_mfc.cli.{c}" for c in COMMANDS}, name
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert list(sub.choices) == list(COMMANDS)
    for name, p in sub.choices.items():
        assert p.get_default("func") is importlib.import_module(f"drake_mfc.cli.{name}").run, name


def test_flight_is_planning_formats_lab_and_twin_and_the_old_paths_still_import():
    """flight/ is split by what runs where (offline planning, files, the live lab,
    the firmware's twin); no flat module is left behind, and each old path
    (``drake_mfc.flight.planfile``) gives the moved module itself, with a
    DeprecationWarning, so a script written for 0.1 keeps working."""
    import importlib
    import sys
    import warnings

    import pytest

    from drake_mfc.flight import MOVED

    # what planning, the lab and the twin all read (planner: the firmware's go_to, flown by the twin and
    # predicted by the lab's closed loop)
    shared = ("__init__", "config", "timeline", "planner")
    flat = sorted(f.stem for f in (PKG / "flight").glob("*.py") if f.stem not in shared)
    assert flat == [], f"modules left flat in flight/: {flat}"
    assert {n.split(".")[0] for n in MOVED.values()} == {"planning", "formats", "lab", "twin"}
    for old, new in MOVED.items():
        assert (PKG / "flight" / (new.replace(".", "/") + ".py")).is_file(), new
    sys.modules.pop("drake_mfc.flight.planfile", None)
    with pytest.warns(DeprecationWarning, match="formats.planfile"):
        old = importlib.import_module("drake_mfc.flight.planfile")
    new = importlib.import_module("drake_mfc.flight.formats.planfile")
    assert old is new and new.__spec__.name == "drake_mfc.flight.formats.planfile"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        importlib.import_module("drake_mfc.flight.lab.upload")     # the new paths do not warn
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("drake_mfc.flight.no_such_module")


def test_only_the_lab_imports_cflib_at_module_level():
    """Planning, the files and the twin run on a machine without a radio stack:
    cflib is imported at the top only under flight/lab/ (compressed.cflib_elements
    imports it inside the function the upload calls)."""
    bad = []
    for f in PKG.rglob("*.py"):
        rel = f.relative_to(PKG).as_posix()
        for node in ast.parse(f.read_text()).body:
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            if any(n.split(".")[0] == "cflib" for n in names) and not rel.startswith("flight/lab/"):
                bad.append(rel)
    assert bad == []


#: what the core may import besides itself: the standard library and the numeric stack
CORE_THIRD_PARTY = {"numpy", "torch", "numba", "scipy", "ot"}


def outside_imports(pkg: Path, folder: str, allowed: set[str]) -> list[str]:
    """Every import (module level or in a function) of ``pkg/folder``'s modules that
    leaves the folder: another part of the package, or a third-party module not in
    ``allowed``; as ``file: module`` lines."""
    import sys

    inside = f"{pkg.name}.{folder.replace('/', '.')}"
    bad = []
    for f in sorted((pkg / folder).rglob("*.py")):
        name = ".".join(f.relative_to(pkg.parent).with_suffix("").parts)
        here = name if f.name == "__init__.py" else name.rsplit(".", 1)[0]
        if f.name == "__init__.py":
            here = name[: -len(".__init__")]
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = here.split(".")[: len(here.split(".")) - node.level + 1]
                targets = [".".join(base + ([node.module] if node.module else []))]
            elif isinstance(node, ast.ImportFrom):
                targets = [node.module or ""]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            for t in targets:
                top = t.split(".")[0]
                if top == pkg.name:
                    ok = t == inside or t.startswith(inside + ".")
                else:
                    ok = top in sys.stdlib_module_names or top in allowed or top == "__future__"
                if not ok:
                    bad.append(f"{f.relative_to(pkg).as_posix()}: {t}")
    return bad


def test_the_core_imports_nothing_outside_itself():
    """drake_mfc/core/ is the model, once: no pydrake, no cflib, no shell (env/, diagram/,
    flight/, learn/, studies/, cli/) and no plumbing above it; only the standard library
    and the numeric stack. Bug it catches: a core module reaching for a shell's helper
    (``from ..env.swarm import ...``) or pydrake."""
    assert outside_imports(PKG, "core", CORE_THIRD_PARTY) == []


def test_the_core_check_finds_an_import_that_leaves_the_core(tmp_path):
    pkg = tmp_path / "drake_mfc"
    (pkg / "core" / "tasks").mkdir(parents=True)
    (pkg / "core" / "__init__.py").write_text("")
    (pkg / "core" / "tasks" / "__init__.py").write_text("from ..space import Space\n")
    (pkg / "core" / "space.py").write_text("import numpy\nfrom . import rng\n")
    (pkg / "core" / "bad.py").write_text("def f():\n    from ..env.swarm import SwarmEnv\n    import pydrake.systems\n")
    (pkg / "core" / "tasks" / "worse.py").write_text("from ...common.io import load_yaml\nimport cflib\n")
    assert outside_imports(pkg, "core", CORE_THIRD_PARTY) == [
        "core/bad.py: drake_mfc.env.swarm", "core/bad.py: pydrake.systems",
        "core/tasks/worse.py: drake_mfc.common.io", "core/tasks/worse.py: cflib"]


def test_the_package_root_is_its_public_face():
    """The root holds at most 8 modules (the public face: ``__init__``, ``__main__``,
    ``scenario``); everything else lives in the folder of its layer."""
    mods = sorted(f.stem for f in PKG.glob("*.py"))
    assert len(mods) <= 8, mods
    assert {"core", "env", "diagram", "flight", "learn", "studies", "cli", "common"} <= {
        d.name for d in PKG.iterdir() if (d / "__init__.py").is_file()}
