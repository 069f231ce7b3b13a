"""The `comic data` commands on dm_control's bundled test file."""

from __future__ import annotations

import pytest

from comic import cli
from comic.cli import main


def run(capsys, *argv: str) -> str:
    main(list(argv))
    return capsys.readouterr().out


def test_data_list_import_show_export(capsys, tmp_path, dm_test_file):
    out = run(capsys, "data", "list", "--data", str(dm_test_file), "--body", "2019")
    assert "cmuv2019_001  10" in out and "2 clips, 0.9 s at 0.050 s/frame" in out

    clips = tmp_path / "clips"
    out = run(
        capsys,
        "data",
        "import",
        "dm_control",
        str(dm_test_file),
        "--out",
        str(clips),
        "--body",
        "2019",
    )
    assert "imported 2 clips" in out
    assert sorted(p.name for p in clips.iterdir()) == ["cmuv2019_001.npz", "cmuv2019_002.npz"]

    png = tmp_path / "strip.png"
    out = run(
        capsys,
        "data",
        "show",
        "cmuv2019_002",
        "--data",
        str(clips),
        "--body",
        "2019",
        "--png",
        str(png),
        "--poses",
        "3",
    )
    assert "frames    10 at 0.050 s" in out
    import imageio.v3 as iio

    img = iio.imread(png)
    assert img.shape[1] == 3 * img.shape[0] and img.std() > 10  # three rendered poses, not blank

    h5 = tmp_path / "out.h5"
    run(capsys, "data", "export", "--data", str(clips), "--body", "2019", "--out", str(h5))
    out = run(capsys, "data", "list", "--data", str(h5), "--body", "2019")
    assert "2 clips" in out


def test_bad_data_argument_is_one_clear_error(capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        main(["data", "list", "--data", str(tmp_path / "nope.h5")])
    assert e.value.code == 1
    err = capsys.readouterr().err
    assert "nope.h5" in err and "no such file" in err and "Traceback" not in err


def test_unknown_group_prints_usage(capsys):
    with pytest.raises(SystemExit) as e:
        main(["fly"])
    assert e.value.code == 2
    assert "comic data" in capsys.readouterr().out


def test_bench_usage_and_unknown_benchmark(capsys):
    with pytest.raises(SystemExit) as e:
        main(["bench"])
    assert (
        e.value.code == 2 and "data,env,train,learning,teacher,planner" in capsys.readouterr().out
    )
    with pytest.raises(SystemExit) as e:
        main(["bench", "nope"])
    assert e.value.code == 1
    assert "error: comic bench nope: no such benchmark" in capsys.readouterr().err


@pytest.mark.parametrize("name", cli.BENCHMARKS)
def test_every_benchmark_prints_its_help_and_runs_nothing(name, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["bench", name, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: comic bench {name}")


def test_printed_commands_run_as_printed(monkeypatch):
    """Under `uv run` (or with no `comic` on the PATH) a command to paste gets `uv run` in front."""
    from comic.errors import runnable

    monkeypatch.setenv("UV_RUN_RECURSION_DEPTH", "1")
    assert runnable("comic train --resume") == "uv run comic train --resume"
    monkeypatch.delenv("UV_RUN_RECURSION_DEPTH")
    monkeypatch.setenv("PATH", "")
    assert runnable("comic train --resume") == "uv run comic train --resume"


def _every_command() -> list[list[str]]:
    """Every command and subcommand line that takes --help (a task of train and transfer each)."""
    from comic.tasks import registry

    lines: list[list[str]] = [[]]
    for name, subs in cli.COMMANDS.items():
        lines += [[name, sub] for sub in subs] if subs else [[name]]
    lines += [["train", "--task", t] for t in registry.names()]
    lines += [["transfer", "--task", t] for t in registry.names() if t != "tracking"]
    return lines


@pytest.mark.parametrize("line", _every_command(), ids=lambda line: " ".join(line) or "comic")
def test_every_command_prints_its_help(line, capsys):
    """`comic ... --help` prints help and exits 0, for every command and subcommand."""
    with pytest.raises(SystemExit) as e:
        cli.main([*line, "--help"])
    out, err = capsys.readouterr()
    assert e.value.code == 0, err
    assert "usage:" in out and "error:" not in out + err


def test_known_dependency_warnings_stay_quiet_behind_dm_controls_filter():
    """dm_control's composer puts an 'always' filter for DeprecationWarning in front of every other
    one when imported; tensorflow_probability's deprecated-JAX-name warning still is not shown,
    and other warnings still are."""
    import warnings

    from comic.cli import quiet_known_warnings

    shown = []
    with warnings.catch_warnings():
        warnings.showwarning = lambda message, *rest, **kw: shown.append(str(message))
        quiet_known_warnings()
        warnings.simplefilter("always", DeprecationWarning)  # what dm_control's import does
        tfp = "site-packages/tensorflow_probability/python/internal/backend/jax/ops.py"
        warnings.warn_explicit("jax.core.x is deprecated.", DeprecationWarning, tfp, 684)
        warnings.warn_explicit("ours is deprecated.", DeprecationWarning, "comic/x.py", 1)
    assert shown == ["ours is deprecated."]
