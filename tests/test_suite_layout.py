"""The test suite collects as one session: pytest's default import mode takes a test module by its
basename (the test folders are not packages), so two modules of one name in different folders stop
the whole run at collection."""

from __future__ import annotations

from collections import Counter
from pathlib import Path


def test_test_modules_have_unique_basenames():
    names = Counter(p.name for p in Path(__file__).parent.rglob("test_*.py"))
    assert [n for n, k in names.items() if k > 1] == []
