"""tests/slow.txt, read as tests/conftest.py reads it (its own `SLOW` set): every entry names a
test file that exists, and an entry `file::name` a test function defined in that file. A renamed
or deleted test would otherwise leave a line behind that marks nothing, and the test it meant
would run in `make test-fast` again."""

from __future__ import annotations

import ast
from collections.abc import Iterable
from pathlib import Path

from tests.conftest import SLOW, TESTS


def _test_functions(path: Path) -> set[str]:
    """The test functions and methods a file defines (what pytest's item names start with)."""
    return {
        node.name
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.name.startswith("test")
    }


def _stale(entries: Iterable[str], root: Path = TESTS) -> list[str]:
    """The entries that name no existing test, or that a whole-file entry already covers."""
    files = {e for e in entries if "::" not in e}
    bad = []
    for entry in sorted(entries):
        file, _, name = entry.partition("::")
        path = root / file
        if not (path.name.startswith("test_") and path.suffix == ".py" and path.is_file()):
            bad.append(f"{entry}: no test file tests/{file}")
        elif name and name not in _test_functions(path):
            bad.append(f"{entry}: no test function {name} in tests/{file}")
        elif name and file in files:
            bad.append(f"{entry}: tests/{file} is listed whole")
    return bad


def test_the_slow_list_is_read() -> None:
    assert len(SLOW) > 10 and all(e.startswith(("unit/", "integration/")) for e in SLOW)


def test_every_slow_entry_names_an_existing_test() -> None:
    assert _stale(SLOW) == []


def test_the_checker_flags_what_names_no_test(tmp_path: Path) -> None:
    (tmp_path / "unit").mkdir()
    (tmp_path / "unit" / "test_a.py").write_text(
        "def test_one():\n    pass\n\n\nclass TestB:\n    async def test_two(self):\n        pass\n"
    )
    (tmp_path / "unit" / "helper.py").write_text("def test_x():\n    pass\n")
    entries = {
        "unit/test_a.py::test_one",  # a function
        "unit/test_a.py::test_two",  # a method of a test class: pytest's item name is the same
        "unit/test_a.py::test_gone",  # renamed or deleted
        "unit/test_gone.py",  # the file is gone
        "unit/helper.py::test_x",  # not a test file
        "unit/test_a.py::test_one[1]",  # conftest compares names without parameters
    }
    assert _stale(entries, tmp_path) == [
        "unit/helper.py::test_x: no test file tests/unit/helper.py",
        "unit/test_a.py::test_gone: no test function test_gone in tests/unit/test_a.py",
        "unit/test_a.py::test_one[1]: no test function test_one[1] in tests/unit/test_a.py",
        "unit/test_gone.py: no test file tests/unit/test_gone.py",
    ]
    assert _stale({"unit/test_a.py", "unit/test_a.py::test_one"}, tmp_path) == [
        "unit/test_a.py::test_one: tests/unit/test_a.py is listed whole"
    ]
