"""Runs that never lose work: checkpoints of plain data only (a pickle is refused, its code never
runs), resume past a corrupt newest checkpoint, from a moved directory, from converted pickles,
exactly; and one error line, with nothing written or lost, for each bad input of a table."""

from __future__ import annotations

import hashlib
import json
import pickle
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

from comic.agents import checkpoints as ckpt
from comic.agents import train as tr
from comic.cli import main

CMU = Path(__file__).parents[1] / "data" / "cmu"
TOY = ["--task", "toy", "--num-envs", "8", "--unroll-length", "8", "--eval-every-steps", "128",
       "--eval-envs", "4", "--log-every-updates", "1", "--seed", "3", "--width", "16",
       "--latent-size", "4", "--no-progress"]  # fmt: skip
CK64, CK128 = "step_000000000064.msgpack", "step_000000000128.msgpack"


def _train(run_dir: Path, steps: int, *extra: str) -> None:
    main(["train", *TOY, "--run-dir", str(run_dir), "--steps", str(steps), *extra])


class SideEffect:
    """Unpickling it creates the file `marker`: the code a shared pickle could run."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    """run/: a toy run stopped at 64 steps and resumed to 128 (checkpoints at both);
    straight/: the same run to 192 steps; short/: a clip directory of one 8-frame clip."""
    root = tmp_path_factory.mktemp("runs")
    _train(root / "run", 64)
    main(["train", "--run-dir", str(root / "run"), "--resume", "--steps", "128"])
    _train(root / "straight", 192)
    main(["data", "import", "bvh", str(CMU / "09_01.bvh"), "--out", str(root / "short"),
          "--frames", "0:8"])  # fmt: skip
    return root


def _newest(run_dir: Path) -> dict:
    return ckpt.load_checkpoint(ckpt.latest_checkpoint(run_dir))


def _same_run(a: Path, b: Path) -> None:
    """Two runs' newest checkpoints are equal in every learner array, and their metrics rows."""
    ca, cb = _newest(a), _newest(b)
    assert ca["env_steps"] == cb["env_steps"]
    jax.tree_util.tree_map(np.testing.assert_array_equal, ca["train_state"], cb["train_state"])
    timing = {
        "wall_s",
        "steps_per_s",
        "time/physics_frac",
        "time/inference_frac",
        "time/learn_frac",
    }

    def rows(d: Path) -> list[list[str]]:
        lines = [line.split(",") for line in (d / "metrics.csv").read_text().splitlines()]
        keep = [i for i, c in enumerate(lines[0]) if c not in timing]
        return [[r[i] for i in keep] for r in lines]

    assert rows(a) == rows(b)


def test_checkpoint_files_hold_plain_data_and_resume_exactly(runs, tmp_path, capsys):
    """The run stopped at 64 and resumed equals the straight run; so does one moved elsewhere
    and resumed from there (its stale temporary files cleaned), and one whose newest checkpoint
    is truncated (it resumes from the previous one, saying so)."""
    run = runs / "run"
    assert sorted(p.name for p in (run / "checkpoints").glob("step_*")) == [CK64, CK128]
    assert ckpt.read_checkpoint_file(run / "checkpoints" / CK128)["env_steps"] == 128
    moved = tmp_path / "elsewhere" / "moved"
    shutil.copytree(run, moved)
    (moved / "checkpoints" / f"{CK128}.tmp").write_bytes(b"partial")
    (moved / "metrics.csv.tmp").write_bytes(b"partial")
    main(["train", "--run-dir", str(moved), "--resume", "--steps", "192"])
    assert not list(moved.rglob("*.tmp"))
    _same_run(moved, runs / "straight")

    broken = tmp_path / "broken"
    shutil.copytree(run, broken)
    newest = broken / "checkpoints" / CK128
    newest.write_bytes(newest.read_bytes()[:1000])
    capsys.readouterr()
    main(["train", "--run-dir", str(broken), "--resume", "--steps", "192"])
    err = capsys.readouterr().err
    assert (
        f"warning: {newest}: truncated or corrupt (1000 bytes; checksum mismatch); using the "
        f"previous checkpoint {CK64}" in err
    )
    _same_run(broken, runs / "straight")


def _old_pickle_writer(run_dir, payload, keep):
    """The checkpoint writer of earlier comics: a pickle, the toy task pickled whole."""
    d = Path(run_dir) / "checkpoints"
    d.mkdir(parents=True, exist_ok=True)
    task = payload["tasks"]["toy"]
    payload = {**payload, "tasks": {"toy": ("pickle", pickle.dumps(_task_of(task)))}}
    path = d / f"step_{payload['env_steps']:012d}.pkl"
    path.write_bytes(pickle.dumps(jax.device_get(payload)))
    return path


def _task_of(snapshot):
    from comic.tasks.toy import ToyTrackingTask

    task = ToyTrackingTask(8)
    task.set_state(snapshot[1])
    return task


def test_old_pickles_are_refused_and_convert_on_request(runs, tmp_path, capsys, monkeypatch):
    old = tmp_path / "old"
    with monkeypatch.context() as m:
        m.setattr(tr, "save_checkpoint", _old_pickle_writer)
        _train(old, 64)
    assert [p.name for p in (old / "checkpoints").glob("step_*")] == ["step_000000000064.pkl"]
    with pytest.raises(SystemExit):
        main(["train", "--run-dir", str(old), "--resume", "--steps", "192"])
    assert "comic checkpoint convert" in capsys.readouterr().err
    main(["checkpoint", "convert", str(old), "--trust-pickle"])
    assert f"converted {old}/checkpoints/step_000000000064.pkl" in capsys.readouterr().out
    main(["train", "--run-dir", str(old), "--resume", "--steps", "192"])
    _same_run(old, runs / "straight")


def test_a_crafted_checkpoint_never_runs_its_code(runs, tmp_path, capsys):
    """A pickle with a side effect, as an old checkpoint, renamed as a new one, or inside a new
    one as an old-style pickled task: refused or ignored, and the side effect never happens."""
    marker = tmp_path / "ran"
    bait = pickle.dumps({"train_state": SideEffect(marker), "env_steps": 0})
    pickle.loads(bait)
    assert marker.exists()  # the bait works: unpickling it runs its code
    marker.unlink()
    for name, data in [("step_000000000064.pkl", bait), (CK64, bait)]:
        run = tmp_path / name
        (run / "checkpoints").mkdir(parents=True)
        shutil.copy(runs / "run" / "config.json", run)
        (run / "checkpoints" / name).write_bytes(data)
        for argv in (["eval", str(run)], ["train", "--run-dir", str(run), "--resume"],
                     ["train", *TOY, "--run-dir", str(tmp_path / "t"), "--low-level-from",
                      str(run)]):  # fmt: skip
            with pytest.raises(SystemExit) as e:
                main(argv)
            assert e.value.code == 1 and not marker.exists()
            err = capsys.readouterr().err
            assert err.startswith("error: ") and len(err.splitlines()) == 1, err
    # a checkpoint of this format whose task snapshot is a pickle: the task is reset, not loaded
    inside = tmp_path / "inside"
    shutil.copytree(runs / "run", inside)
    path = inside / "checkpoints" / CK128
    tree = ckpt.read_checkpoint_file(path)
    tree["tasks"] = {"toy": ["pickle", pickle.dumps(SideEffect(marker))]}
    ckpt.write_checkpoint_file(path, tree)
    with pytest.warns(UserWarning, match="restarts its episodes"):
        main(["train", "--run-dir", str(inside), "--resume", "--steps", "192"])
    assert not marker.exists()


def _snapshot(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "d"
        for p in sorted(root.rglob("*"))
    }


PORT = "must be a TCP port, 1..65535 (or 0: any free one)"
PICKLE_HINT = (
    "a pickle checkpoint of an earlier comic (loading it could run code in it); if you trust it, "
    "convert the run's checkpoints with: comic checkpoint convert pickled --trust-pickle"
)
BAD_INPUTS = [
    (["train", "--task", "toy", "--num-envs", "0"], "--num-envs 0: must be >= 1", 2),
    (["train", "--task", "toy", "--latent-size", "0"], "--latent-size 0: must be >= 1", 2),
    (["train", "--task", "toy", "--beta", "-1"], "--beta -1.0: must be >= 0", 2),
    (["train", "--task", "toy", "--beta", "nan"], "--beta nan: must be a finite number", 2),
    (["train", "--task", "toy", "--steps", "-5"], "--steps -5: must be >= 1", 2),
    (["train", "--task", "toy", "--unroll-length", "0"], "--unroll-length 0: must be >= 1", 2),
    (["train", "--task", "toy", "--seed", "-1"], "--seed -1: must be >= 0", 2),
    (["train", "--task", "toy", "--checkpoint-minutes", "inf"],
     "--checkpoint-minutes inf: must be a finite number", 2),
    (["train", "--task", "toy", "--run-dir", "afile"], "--run-dir afile: a file, not a directory", 1),
    (["train", "--task", "toy", "--run-dir", "run"],
     "--run-dir run: already holds a run: continue it with --resume, or choose another --run-dir", 1),
    (["train", "--resume", "--run-dir", "missing"],
     "--resume missing: no run there to resume (no config.json)", 1),
    (["train", "--resume", "--run-dir", "nockpt"], "--resume nockpt: the run saved no checkpoint "
     "to resume from; start it again without --resume", 1),
    (["train", "--resume", "--run-dir", "run", "--seed", "9"],
     "--resume run: options differ from the run's config.json: --seed (the run's 3, now 9) "
     "(resume with the run's own options, or start a new --run-dir)", 1),
    (["train", "--resume", "--run-dir", "run", "--beta", "0.5"],
     "--resume run: options differ from the run's config.json: --beta (the run's 0.0001, now "
     "0.5) (", 1),
    (["train", "--task", "toy", "--run-dir", "pretrained"], "--run-dir pretrained: names the "
     "shipped skills, which are read-only: train into another directory (", 1),
    (["train", "--task", "toy", "--num-envs", "100000"], "--num-envs 100000: must be at most 4096",
     2),
    (["train", "--task", "toy", "--eval-envs", "5000"], "--eval-envs 5000: must be at most 4096",
     2),
    (["eval", "crlf"], "crlf/checkpoints/step_000000000128.msgpack: its header line is damaged (",
     1),
    (["eval", "diverged"], "diverged/checkpoints/step_000000000128.msgpack: the policy's "
     "parameters are not finite (the run diverged): lower --learning-rate", 1),
    (["eval", "huge"], "huge/checkpoints/step_000000000128.msgpack: malformed: env_steps is "
     "1000000000000000000, not a whole number in 0..2**53", 1),
    (["render", "--playback", "deepmimic_backflip", "--width", "5"],
     "--width 5: must be 16..4096 pixels", 2),
    (["render", "--playback", "deepmimic_backflip", "--height", "10000"],
     "--height 10000: must be 16..4096 pixels", 2),
    (["view", "--port", "99999"], f"--port 99999: {PORT}", 2),
    (["view", "--port", "65536"], f"--port 65536: {PORT}", 2),
    (["view", "--port=-5"], f"--port -5: {PORT}", 2),
    (["view", "--save", "dir.html"], "--save dir.html: is a directory, not a file", 1),
    (["view", "--save", "afile/x.html"], "--save afile/x.html: afile is a file, not a directory",
     1),
    (["view", "--save", "x.txt"], "--save x.txt: a recording is a .html or a .viser file", 1),
    (["view", "--save", "/proc/x.html"], "--save /proc/x.html: cannot write in /proc (", 1),
    (["train", "--resume", "--run-dir", "pickled"],
     f"pickled/checkpoints/step_000000000064.pkl: {PICKLE_HINT}", 1),
    (["train", "--task", "toy", "--run-dir", "new", "--low-level-from", "missing"],
     "--low-level-from missing: no such run directory or checkpoint file", 1),
    (["train", "--data", "short", "--num-envs", "2", "--run-dir", "new"], "--data short: no clip "
     "has more than max(ref_steps) + min_steps = 10 frames: nowhere to start an episode", 1),
    (["eval", "missing"], "run directory missing: does not exist", 1),
    (["eval", "empty"], "run directory empty: holds no config.json (not a comic run directory)", 1),
    (["eval", "afile"], "run directory afile: is a file", 1),
    (["eval", "nockpt"], "run directory nockpt: holds no checkpoint (the run saved none)", 1),
    (["eval", "bestonly"], "run directory bestonly: holds no checkpoint (the run saved none); its "
     "best policy is bestonly/checkpoints/best.msgpack, which a run may start from", 1),
    (["eval", "trunc"], "trunc/checkpoints/step_000000000128.msgpack: truncated or corrupt "
     "(100 bytes; checksum mismatch)", 1),
    (["eval", "run", "--num-envs", "0"], "--num-envs 0: must be >= 1", 2),
    (["eval", "run", "--num-envs", "100000"], "--num-envs 100000: must be at most 4096", 2),
    (["train", "--task", "toy", "--width", "100000"], "--width 100000: must be 4..8192", 2),
    (["eval", "wide"], "wide/checkpoints/step_000000000128.msgpack: ['high_level']['toy']"
     "['Dense_0']['kernel'] is (16, 8) float32, this run expects (32, 8) float32", 1),
    (["eval", "run", "--checkpoint", "run/nope.msgpack"],
     "run/nope.msgpack: no such checkpoint file", 1),
    (["eval", "pickled"], f"pickled/checkpoints/step_000000000064.pkl: {PICKLE_HINT}", 1),
    (["eval", "run", "--checkpoint", "run/config.json"],
     "run/config.json: not a comic checkpoint (its first bytes are not the header)", 1),
    (["checkpoint", "convert", "pickled"], "pickled: loading pickle checkpoints runs any code "
     "they hold: pass --trust-pickle if you trust them", 1),
    (["checkpoint", "convert", "run", "--trust-pickle"],
     "run: no pickle checkpoints (step_*.pkl) to convert", 1),
    (["data", "export", "--out", "empty"], "--out empty: is a directory, not a file", 1),
    (["data", "export", "--out", "afile/x.h5"], "--out afile/x.h5: afile is a file, not a directory", 1),
    (["data", "export", "--out", "/proc/x.h5"], "--out /proc/x.h5: cannot write in /proc (", 1),
    (["data", "import", "bvh", str(CMU / "09_01.bvh"), "--out", "afile"],
     "--out afile: is a file, not a directory", 1),
    (["render", "--playback", "deepmimic_backflip", "--out", "empty"],
     "--out empty: is a directory, not a file", 1),
    (["render", "--run", "run", "--out", "afile"], "--out afile: is a file, not a directory", 1),
]  # fmt: skip


@pytest.fixture(scope="module")
def workspace(runs, tmp_path_factory) -> Path:
    """A directory of good and bad inputs: run/ (a toy run), empty/, afile, nockpt/ (a config,
    no checkpoint), bestonly/ (its best policy alone), trunc/ (its one checkpoint truncated), wide/ (a config of wider networks than
    its checkpoints'), pickled/ (an old pickle checkpoint
    with a side effect), short/ (clips too short to track)."""
    ws = tmp_path_factory.mktemp("ws")
    shutil.copytree(runs / "run", ws / "run")
    shutil.copytree(runs / "short", ws / "short")
    (ws / "empty").mkdir()
    (ws / "afile").write_text("not a run\n")
    (ws / "nockpt").mkdir()
    shutil.copy(ws / "run" / "config.json", ws / "nockpt")
    shutil.copytree(ws / "run", ws / "bestonly")  # the best policy kept, as training/ keeps it
    for path in ckpt.checkpoint_files(ws / "bestonly"):
        path.unlink()
    shutil.copytree(ws / "run", ws / "trunc")
    (ws / "trunc" / "checkpoints" / CK64).unlink()
    trunc = ws / "trunc" / "checkpoints" / CK128
    trunc.write_bytes(trunc.read_bytes()[:100])
    shutil.copytree(ws / "run", ws / "wide")  # its config says other networks than its checkpoint's
    cfg = json.loads((ws / "wide" / "config.json").read_text())
    cfg["network"]["width"] = 32
    (ws / "wide" / "config.json").write_text(json.dumps(cfg))
    (ws / "pickled" / "checkpoints").mkdir(parents=True)
    shutil.copy(ws / "run" / "config.json", ws / "pickled")
    bait = pickle.dumps({"train_state": SideEffect(ws / "ran"), "env_steps": 64})
    (ws / "pickled" / "checkpoints" / "step_000000000064.pkl").write_bytes(bait)
    (ws / "dir.html").mkdir()
    for name, edit in (("crlf", None), ("diverged", _nan_params), ("huge", _huge_steps)):
        shutil.copytree(ws / "run", ws / name)  # its one checkpoint damaged
        (ws / name / "checkpoints" / CK64).unlink()
        _damage(ws / name / "checkpoints" / CK128, edit)
    return ws


def _nan_params(tree: dict) -> None:
    tree["train_state"]["params"] = jax.tree_util.tree_map(
        lambda a: np.full_like(a, np.nan), tree["train_state"]["params"]
    )


def _huge_steps(tree: dict) -> None:
    tree["env_steps"] = 10**18


def _damage(path: Path, edit) -> None:
    """Rewrite checkpoint `path` with its plain data changed by `edit(tree)` (None: its
    header's line end made CRLF, as a copy in text mode does)."""
    if edit is None:
        path.write_bytes(path.read_bytes().replace(ckpt.MAGIC, ckpt.MAGIC[:-1] + b"\r\n", 1))
        return
    tree = ckpt.read_checkpoint_file(path)
    edit(tree)
    ckpt.write_checkpoint_file(path, tree)


@pytest.mark.parametrize("argv,line,status", BAD_INPUTS, ids=[" ".join(c[0]) for c in BAD_INPUTS])
def test_a_bad_input_gets_one_error_line_and_nothing_changes(
    workspace, argv, line, status, capsys, monkeypatch
):
    monkeypatch.chdir(workspace)
    before = _snapshot(workspace)
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == status, err
    assert len(err.strip().splitlines()) == 1 and err.startswith(f"error: {line}"), err
    if not line.endswith("("):
        assert err == f"error: {line}\n"
    assert _snapshot(workspace) == before  # nothing written, nothing lost, no code run


def _deep(tree: dict) -> bytes:
    """A body nested 100000 lists deep (msgpack: 0x91 is a list of one)."""
    return b"\x82\xabtrain_state" + b"\x91" * 100_000 + b"\x00" + b"\xa9env_steps\x00"


def _raw(body: bytes):
    return lambda tree: body


MALFORMED = {
    "deep nesting": _raw(_deep({})),
    "a 5000-digit integer": lambda t: t.update(env_steps={"__int__": "9" * 5000}),
    "a chunked array without a shape": lambda t: t["train_state"].update(
        params={"__msgpack_chunked_array__": True, "chunks": {}}
    ),
    "env_steps a string": lambda t: t.update(env_steps="128"),
    "env_steps 1e18": lambda t: t.update(env_steps=10**18),
    "env_steps -1e6": lambda t: t.update(env_steps=-(10**6)),
    "updates a float": lambda t: t.update(updates=2.5),
    "csv_rows a bool": lambda t: t.update(csv_rows=True),
    "wall_s infinite": lambda t: t.update(wall_s=float("inf")),
    "next_eval NaN": lambda t: t.update(next_eval=float("nan")),
    "params a list": lambda t: t["train_state"].update(params=[1, 2]),
    "params NaN": _nan_params,
    "tasks a list": lambda t: t.update(tasks=[1]),
    "a clip index -1": lambda t: t["tasks"]["toy"][1].update(_clip=np.full(8, -1)),
    "a frame index a float": lambda t: t["tasks"]["toy"][1].update(_frame=np.zeros(8)),
}


@pytest.mark.parametrize("name", MALFORMED)
def test_a_malformed_checkpoint_is_unreadable_and_passed_over(runs, tmp_path, capsys, name):
    """Every kind of malformed content is a CheckpointError (never another exception), so that
    `load_newest` passes over it to the previous checkpoint as it does over a truncated one."""
    import hashlib

    run = tmp_path / "run"
    shutil.copytree(runs / "run", run)
    newest = run / "checkpoints" / CK128
    tree = ckpt.read_checkpoint_file(newest)
    body = MALFORMED[name](tree)
    if isinstance(body, bytes):
        newest.write_bytes(ckpt.MAGIC + hashlib.sha256(body).digest() + body)
    else:
        ckpt.write_checkpoint_file(newest, tree)
    with pytest.raises(ckpt.CheckpointError):
        ckpt.load_checkpoint(newest)
    path, ck = ckpt.load_newest(run)
    assert path.name == CK64 and ck["env_steps"] == 64
    assert f"using the previous checkpoint {CK64}" in capsys.readouterr().err


def test_a_resume_passes_over_a_huge_counter(runs, tmp_path, capsys):
    """env_steps 1e18 in the newest checkpoint ended a resumed run at once: now it resumes from
    the previous one, as the uninterrupted run."""
    broken = tmp_path / "broken"
    shutil.copytree(runs / "run", broken)
    _damage(broken / "checkpoints" / CK128, _huge_steps)
    main(["train", "--run-dir", str(broken), "--resume", "--steps", "128"])
    assert "malformed: env_steps is 1000000000000000000" in capsys.readouterr().err
    _same_run(broken, runs / "run")


def test_a_resume_passes_over_a_clip_index_beyond_the_clips(runs, tmp_path, capsys):
    """A clip index as large as the toy task's number of clips (4) in the newest checkpoint
    stopped the resume with an error: now it resumes from the previous one, saying so, as the
    uninterrupted run."""
    broken = tmp_path / "broken"
    shutil.copytree(runs / "run", broken)
    newest = broken / "checkpoints" / CK128
    _damage(newest, lambda t: t["tasks"]["toy"][1].update(_clip=np.full(8, 4)))
    main(["train", "--run-dir", str(broken), "--resume", "--steps", "128"])
    assert (
        f"warning: {newest}: malformed: task 'toy': a clip index of the task's snapshot is "
        f"outside 0..3; using the previous checkpoint {CK64}" in capsys.readouterr().err
    )
    _same_run(broken, runs / "run")


@pytest.mark.parametrize(
    "key,value,problem",
    [("_clip", 4, "clip index"), ("_clip", 10**6, "clip index"), ("_clip", -1, "_clip holds"),
     ("_frame", 60, "_frame"), ("_start", -5, "_start holds")],
)  # fmt: skip
def test_task_indices_out_of_range_are_passed_over(runs, tmp_path, capsys, key, value, problem):
    """Each index of the toy task's snapshot beyond its 4 clips of 60 frames, or below 0, makes
    the checkpoint unreadable to a resume of that task: `load_newest` takes the previous one."""
    from comic.tasks.toy import ToyTrackingTask

    run = tmp_path / "run"
    shutil.copytree(runs / "run", run)
    _damage(run / "checkpoints" / CK128, lambda t: t["tasks"]["toy"][1].update(
        **{key: np.full(8, value)}))  # fmt: skip
    path, ck = ckpt.load_newest(run, {"toy": ToyTrackingTask(8)})
    assert path.name == CK64 and ck["env_steps"] == 64
    err = capsys.readouterr().err
    assert f"{CK128}: malformed: task 'toy': " in err and problem in err, err
    assert f"using the previous checkpoint {CK64}" in err, err


def test_task_indices_beyond_the_clips_are_refused():
    from comic.agents.checkpoint_checks import check_task_indices
    from comic.tasks.toy import ToyTrackingTask

    task = ToyTrackingTask(8)
    task.reset(0)
    state = task.get_state()
    check_task_indices(task, state)
    for name, value, problem in (("_clip", 99, "clip index"), ("_frame", 10**6, "_frame")):
        bad = {**state, name: np.full(8, value)}
        with pytest.raises(ValueError, match=problem):
            check_task_indices(task, bad)


def test_a_full_disk_while_checkpointing_names_the_file_and_keeps_the_others(
    runs, tmp_path, monkeypatch
):
    import errno
    import os

    from comic.errors import UserError

    run = tmp_path / "run"
    shutil.copytree(runs / "run", run)
    before = _snapshot(run)
    ck = ckpt.load_checkpoint(run / "checkpoints" / CK128)
    payload = {**{k: ck[k] for k in ("train_state", "updates", "csv_rows", "wall_s")},
               "actor": None, "tasks": ck["tasks"], "env_steps": 192}  # fmt: skip

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(ckpt.os, "fsync", full)
    with pytest.raises(UserError) as e:
        ckpt.save_checkpoint(run, payload, keep=1)
    assert str(e.value) == (
        f"{run}/checkpoints/step_000000000192.msgpack: cannot write it (No space left on "
        "device); the checkpoints written before it are intact"
    )
    assert _snapshot(run) == before  # the older ones kept, no temporary file left


KILLED_TRAIN = """
import os, signal, sys
from comic.agents import checkpoints as ckpt
from comic.agents import train as tr
die = lambda: os.kill(os.getpid(), signal.SIGKILL)
update, fsync = tr._Loop._update, os.fsync
def after_update(self, *args):  # kill -9 once the update to 192 steps is done, before its checkpoint
    window = update(self, *args)
    if sys.argv[1] == "update" and self.progress.env_steps == 192:
        die()
    return window
def half_written(fd):  # kill -9 with half the checkpoint at 192 steps written
    if sys.argv[1] == "write" and os.readlink(f"/proc/self/fd/{fd}").endswith("192.msgpack.tmp"):
        os.ftruncate(fd, os.fstat(fd).st_size // 2)
        die()
    fsync(fd)
tr._Loop._update, ckpt.os.fsync = after_update, half_written
from comic.cli import main
main(["train", "--run-dir", sys.argv[2], "--resume", "--steps", "192"])
"""


@pytest.mark.parametrize("when", [pytest.param("update", marks=pytest.mark.slow), "write"])
def test_kill_9_during_a_resume_or_a_checkpoint_write_loses_nothing(runs, tmp_path, capsys, when):
    """`kill -9` of a `comic train --resume` mid-run (after an update, before its checkpoint) and
    in the middle of writing a checkpoint (half of it in the temporary file): the checkpoints
    before stay whole, and the next resume says what it found (the killed process's lock, the
    half-written file, which it deletes) and ends as the uninterrupted run."""
    import os
    import signal
    import subprocess
    import sys

    run = tmp_path / "run"
    shutil.copytree(runs / "run", run)
    before = {p.name: p.read_bytes() for p in (run / "checkpoints").iterdir()}
    proc = subprocess.Popen(
        [sys.executable, "-c", KILLED_TRAIN, when, str(run)],
        env={**os.environ, "JAX_PLATFORMS": "cpu"}, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == -signal.SIGKILL, stderr
    tmp = run / "checkpoints" / "step_000000000192.msgpack.tmp"
    assert tmp.exists() == (when == "write")
    found = {p.name: p.read_bytes() for p in (run / "checkpoints").iterdir() if p != tmp}
    assert found == before  # the checkpoints at 64 and 128 as they were
    assert (run / ckpt.LOCK).read_text() == f"{proc.pid}\n"  # unlocked: the kernel let go
    capsys.readouterr()
    main(["train", "--run-dir", str(run), "--resume", "--steps", "192"])
    err = capsys.readouterr().err
    assert (
        f"note: {run} was held by PID {proc.pid}, which ended without letting go of it (killed, "
        "or it crashed): taking it over" in err
    ), err
    wrote = f"note: removed what an interrupted write left in {run}: checkpoints/{tmp.name}"
    assert (wrote in err) == (when == "write"), err
    assert not tmp.exists()
    assert (run / ckpt.LOCK).read_text() == ""  # finished: it let go, and names no holder
    _same_run(run, runs / "straight")


def test_a_corrupt_checkpoint_gives_the_reason_without_pythons_advice(runs, tmp_path):
    """A 5000-digit integer: the error says what is wrong, not Python's advice to raise its limit
    (sys.set_int_max_str_digits), which is no help with a damaged file."""
    run = tmp_path / "run"
    shutil.copytree(runs / "run", run)
    newest = run / "checkpoints" / CK128
    tree = ckpt.read_checkpoint_file(newest)
    MALFORMED["a 5000-digit integer"](tree)
    ckpt.write_checkpoint_file(newest, tree)
    with pytest.raises(ckpt.CheckpointError, match="corrupt .ValueError: Exceeds the limit") as e:
        ckpt.load_checkpoint(newest)
    assert "set_int_max_str_digits" not in str(e.value)
