"""The layering of docs/architecture.md, checked on the code's own imports (read with ast, every
import statement, also those inside functions): no import circle in server/ or in analysis/,
every import between packages of server/ and analysis/ goes down the layer order (or sideways
within a level) except the listed arrows, and the lower packages (sim, control, assist,
learners) never reach the web or the database except where the architecture lists the
exception."""

from __future__ import annotations

import ast
from collections.abc import Collection
from pathlib import Path

SERVER = Path(__file__).resolve().parents[2] / "server"
ANALYSIS = SERVER.parent / "analysis"
LOWER = ("server.sim", "server.control", "server.assist", "server.learners")
WEB_OR_DB = (
    "server.api",
    "server.app",
    "server.storage",
    "fastapi",
    "starlette",
    "sqlalchemy",
    "uvicorn",
)
# docs/architecture.md: the bots are HTTP clients of a running server; a simulated study creates
# its rows and starts that server.
WEB_OR_DB_EXCEPTIONS = {"server.learners.bot", "server.learners.simulate"}

DOCS = SERVER.parent / "docs" / "architecture.md"
# docs/architecture.md, "Layers": lowest first; a package imports from its own level and the
# levels below. The first level is the foundation (the package's __init__, settings, logging,
# security helpers). `analysis` lives beside server/ and sits above the study layer: it reads
# the studies' protocols and stored data (and the instruments and client conditions that shape
# them), and the platform below it never needs it.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("server", "server.config", "server.logs", "server.security"),
    ("server.sim",),
    ("server.control", "server.stream", "server.storage"),
    ("server.assist",),
    ("server.learners",),
    ("server.study",),
    ("analysis",),
    ("server.testing",),
    ("server.bench", "server.api"),
    ("server.app", "server.commands"),
    ("server.cli",),
)
# The arrows that go up on purpose, each with its reason in docs/architecture.md ("Layers").
UPWARD_EXCEPTIONS = {
    # the study repository stores a validated Protocol (and its hash) and assigns each new
    # participant's condition by the study's permuted blocks; both modules are pure (pydantic,
    # numpy) and import nothing of storage; Protocol cannot move below storage (it embeds
    # assist's AssistParams)
    ("server.storage.repo", "server.study.protocol"),
    ("server.storage.repo", "server.study.assignment"),
    # `psnlab simulate` drives the whole platform with the bots it sits beside: it creates the
    # study from its protocol and starts a real server process through the test harness (as a
    # subprocess: it imports neither the app nor the harness's callers)
    ("server.learners.simulate", "server.study.protocol"),
    ("server.learners.simulate", "server.study.estimators"),
    ("server.learners.simulate", "server.testing.harness"),
    # ... and it writes the simulated study's analysis report when the bots are done
    ("server.learners.simulate", "analysis.report"),
    # the LunarLander study's figures annotate the Welch tests of analysis.stats, a pure module
    # (numpy, scipy, pandas) that imports nothing of server/
    ("server.learners.lunar.plots", "analysis.stats"),
}


def _modules(root: Path = SERVER) -> dict[str, Path]:
    out = {}
    for p in root.rglob("*.py"):
        parts = p.relative_to(root.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def _imports(path: Path, modules: dict[str, Path] | None = None) -> set[str]:
    """What a file imports; `from pkg import sub` of a submodule counts as importing `sub` (a
    package's __init__ runs for any submodule: that is not an arrow of its own)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            subs = {f"{node.module}.{a.name}" for a in node.names}
            if modules is None or not subs & modules.keys():
                names.add(node.module)
            names.update(subs)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return names


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {m: {i for i in _imports(p, mods) if i in mods and i != m} for m, p in mods.items()}


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_circle_finder_finds_a_circle() -> None:
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_circle_in_server() -> None:
    assert _circles(_graph()) == []


def test_no_import_circle_in_analysis() -> None:
    mods = _modules(ANALYSIS)
    graph = {m: {i for i in _imports(p, mods) if i in mods and i != m} for m, p in mods.items()}
    assert len(graph) > 5 and _circles(graph) == []


def test_lower_packages_reach_neither_the_web_nor_the_database() -> None:
    bad = []
    for m, p in _modules().items():
        if not m.startswith(LOWER) or m in WEB_OR_DB_EXCEPTIONS:
            continue
        for i in _imports(p):
            if i.startswith(WEB_OR_DB):
                bad.append(f"{m} imports {i}")
    assert bad == []


def _package(name: str) -> str:
    """The layer unit a module belongs to: server's subpackage or top-level module, `server`
    itself, or `analysis`."""
    parts = name.split(".")
    if parts[0] == "analysis":
        return "analysis"
    return ".".join(parts[:2])


RANK = {pkg: level for level, pkgs in enumerate(LAYERS) for pkg in pkgs}


def _layer_graph() -> dict[str, set[str]]:
    """The modules of server/ and analysis/ and what each imports of either."""
    mods = _modules(SERVER) | _modules(ANALYSIS)
    return {m: {i for i in _imports(p, mods) if i in mods and i != m} for m, p in mods.items()}


def _upward(graph: dict[str, set[str]], exceptions: Collection[tuple[str, str]] = ()) -> list[str]:
    """The imports that go up the layer order (and the modules of no listed layer)."""
    bad = []
    for m, imported in sorted(graph.items()):
        if _package(m) not in RANK:
            bad.append(f"{m}: package {_package(m)} is in no layer")
            continue
        for i in sorted(imported):
            if _package(i) not in RANK:
                bad.append(f"{i}: package {_package(i)} is in no layer")
            elif RANK[_package(i)] > RANK[_package(m)] and (m, i) not in exceptions:
                bad.append(f"{m} -> {i}")
    return bad


def test_the_layer_checker_flags_an_upward_arrow() -> None:
    planted = {
        "server.sim.racing": {"server.sim.track", "server.study.protocol"},  # up: flagged
        "server.study.protocol": {"server.sim", "server.assist.params"},  # down
        "server.storage.repo": {"server.control.pid"},  # sideways, one level
        "server.bench.db": {"server.testing.tempserver", "server.config"},  # down
        "server.newpkg.x": set(),  # in no layer
    }
    assert _upward(planted) == [
        "server.newpkg.x: package server.newpkg is in no layer",
        "server.sim.racing -> server.study.protocol",
    ]
    assert _upward(planted, {("server.sim.racing", "server.study.protocol")}) == [
        "server.newpkg.x: package server.newpkg is in no layer"
    ]


def test_imports_go_down_the_layer_order() -> None:
    assert _upward(_layer_graph(), UPWARD_EXCEPTIONS) == []


def test_every_upward_exception_is_a_real_import() -> None:
    graph = _layer_graph()
    assert sorted(e for e in UPWARD_EXCEPTIONS if e[1] not in graph.get(e[0], set())) == []


def test_the_architecture_lists_the_same_layers_and_exceptions() -> None:
    text = " ".join(DOCS.read_text().split())
    order = " < ".join(", ".join(p.removeprefix("server.") for p in level) for level in LAYERS)
    assert order in text
    missing = [e for e in UPWARD_EXCEPTIONS if f"`{e[0]}` -> `{e[1]}`" not in text]
    assert missing == []
