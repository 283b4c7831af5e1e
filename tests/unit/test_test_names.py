"""The test folders are not packages, so pytest imports each test file by its base name: two
files of one name in different folders make the whole run stop at collection."""

from __future__ import annotations

from collections import Counter

from tests.conftest import TESTS


def test_no_two_test_files_share_a_name() -> None:
    names = Counter(p.name for p in TESTS.rglob("test_*.py"))
    assert [n for n, k in names.items() if k > 1] == []
