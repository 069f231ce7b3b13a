"""The benchmarks as a package: `comic bench`'s names, and `comic bench train --against`'s layouts."""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import pytest

from comic.errors import UserError


def test_every_module_of_the_package_but_common_is_a_benchmark_of_the_cli():
    import comic.bench
    from comic import cli

    modules = {m.name for m in pkgutil.iter_modules(comic.bench.__path__)} - {"common"}
    assert modules == set(cli.BENCHMARKS)


def test_importing_the_cli_and_the_package_imports_no_jax():
    code = "import sys, comic.cli, comic.bench; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_against_finds_the_benchmark_in_either_layout(tmp_path):
    from comic.bench.train import ROOT, train_module

    assert train_module(ROOT) == "comic.bench.train"  # this checkout
    old = tmp_path / "old"
    (old / "benchmarks").mkdir(parents=True)
    (old / "benchmarks" / "train.py").write_text("")
    assert train_module(old) == "benchmarks.train"  # revisions before the benchmarks moved
    with pytest.raises(UserError, match="neither src/comic/bench/train.py nor benchmarks/train.py"):
        train_module(tmp_path)
