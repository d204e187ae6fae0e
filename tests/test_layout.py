"""The package's import graph: no circles, and every import points down the stages.

The stages, lowest first (a module may import its own stage and those below):
kernels < sims < foundation (errors, fileio, interop, camera, progress) < ops < models < viz
< prior < data < tracking < avatar < top (pipeline, demo, cli, commands, bench).
Lazy imports inside functions count: they are where circles used to hide.
"""

from __future__ import annotations

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
FOLDERS = {"warpavatar": "warpavatar", "kernels": "warpavatar.kernels", "sims": "warpavatar.sims"}

# module-name prefix -> stage (the longest matching prefix wins)
STAGES = {
    "warpavatar.kernels": 0,
    "warpavatar.sims": 1,
    "warpavatar": 2,  # the package root
    "warpavatar.errors": 2,
    "warpavatar.fileio": 2,
    "warpavatar.interop": 2,
    "warpavatar.camera": 2,
    "warpavatar.progress": 2,
    "warpavatar.ops": 3,
    "warpavatar.models": 4,
    "warpavatar.viz": 5,
    "warpavatar.prior": 6,
    "warpavatar.data": 7,
    "warpavatar.tracking": 8,
    "warpavatar.avatar": 9,
    "warpavatar.pipeline": 10,
    "warpavatar.demo": 10,
    "warpavatar.cli": 10,
    "warpavatar.commands": 10,
    "warpavatar.bench": 10,
}


def modules() -> dict[str, pathlib.Path]:
    found = {}
    for folder, package in FOLDERS.items():
        base = ROOT / folder
        for path in base.rglob("*.py"):
            rel = path.relative_to(base).with_suffix("")
            if "__pycache__" in rel.parts:
                continue
            parts = [p for p in rel.parts if p != "__init__"]
            found[".".join([package, *parts])] = path
    return found


def stage_of(module: str) -> int | None:
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        stage = STAGES.get(".".join(parts[:n]))
        if stage is not None and (n > 1 or module == "warpavatar"):
            return stage
    return None


def imports_of(name: str, path: pathlib.Path, known: set[str]) -> set[str]:
    """Every package module that ``name`` imports, at the top or inside functions."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            # `from pkg import sub` imports the module pkg.sub
            targets = [f"{target}.{a.name}" if f"{target}.{a.name}" in known else target for a in node.names]
        else:
            continue
        out.update(t for t in targets if t in known and t != name)
    return out


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {name: imports_of(name, path, known) for name, path in mods.items()}


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One import circle of ``edges`` (as the list of its modules), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        path.append(n)
        for m in sorted(edges.get(n, ())):
            if state.get(m) == 1:
                return path[path.index(m):] + [m]
            if m not in state:
                found = visit(m)
                if found:
                    return found
        path.pop()
        state[n] = 2
        return None

    for n in sorted(edges):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return None


def upward_imports(edges: dict[str, set[str]]) -> list[str]:
    bad = []
    for a, targets in sorted(edges.items()):
        for b in sorted(targets):
            if stage_of(b) > stage_of(a):
                bad.append(f"{a} (stage {stage_of(a)}) imports {b} (stage {stage_of(b)})")
    return bad


def test_every_module_has_a_stage():
    missing = [m for m in modules() if stage_of(m) is None]
    assert not missing, f"modules without a stage in tests/test_layout.py: {missing}"


def test_no_import_circles():
    cycle = find_cycle(graph())
    assert cycle is None, "import circle: " + " -> ".join(cycle)


def test_imports_point_down_the_stages():
    bad = upward_imports(graph())
    assert not bad, "upward imports:\n" + "\n".join(bad)


def test_the_checks_catch_a_circle_and_an_upward_import():
    # the checks themselves, on hand-made graphs: a planted circle and a planted upward import
    edges = {"warpavatar.prior.pca": {"warpavatar.prior.chart"}, "warpavatar.prior.chart": {"warpavatar.prior.scenarios"},
             "warpavatar.prior.scenarios": {"warpavatar.prior.pca"}}
    cycle = find_cycle(edges)
    assert cycle[0] == cycle[-1] and set(cycle) == set(edges) and len(cycle) == 4
    assert find_cycle({"a": {"b"}, "b": set()}) is None
    assert upward_imports({"warpavatar.sims.solver": {"warpavatar.interop"}, "warpavatar.avatar.trainer": {"warpavatar.data.sequence"}}) == [
        "warpavatar.sims.solver (stage 1) imports warpavatar.interop (stage 2)"]
    # and the graph sees lazy imports inside functions (the avatar's trainer imports the sequence format lazily)
    assert "warpavatar.data.sequence" in graph()["warpavatar.avatar.frames"] | graph()["warpavatar.avatar.trainer"] | graph()["warpavatar.pipeline"]


def test_each_stage_package_names_its_public_api():
    import importlib

    for package in ("warpavatar.prior", "warpavatar.data", "warpavatar.tracking", "warpavatar.avatar"):
        mod = importlib.import_module(package)
        assert mod.__all__ and all(hasattr(mod, n) for n in mod.__all__), package
        assert len(set(mod.__all__)) == len(mod.__all__), f"{package}: a name twice in __all__"
