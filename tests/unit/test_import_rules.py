"""The layering of docs/architecture.md, checked on the code's own imports (read with ast, every
import statement, also those inside functions): no import circle in server/, and the lower
packages (sim, control, assist, learners) never reach the web or the database except where the
architecture lists the exception."""

from __future__ import annotations

import ast
from pathlib import Path

SERVER = Path(__file__).resolve().parents[2] / "server"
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
# its rows and starts that server; training phi_zpd from a study reads it through the storage
# layer (`train_from_study`, the thin database wrapper of a pure core).
EXCEPTIONS = {"server.learners.bot", "server.learners.simulate", "server.assist.train"}


def _modules() -> dict[str, Path]:
    out = {}
    for p in SERVER.rglob("*.py"):
        parts = p.relative_to(SERVER.parent).with_suffix("").parts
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


def test_lower_packages_reach_neither_the_web_nor_the_database() -> None:
    bad = []
    for m, p in _modules().items():
        if not m.startswith(LOWER) or m in EXCEPTIONS:
            continue
        for i in _imports(p):
            if i.startswith(WEB_OR_DB):
                bad.append(f"{m} imports {i}")
    assert bad == []
