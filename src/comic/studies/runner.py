"""Running a study's grid on Ray Tune: here within a CPU budget, or on a cluster.

Each round of the grid (`grid.levels`: transfers after their skills) is one Ray Tune experiment
whose trials are the round's runs. A trial runs its command line (`comic train ...`) as a child
process, its output in STUDY/logs/NAME.log, and on success leaves STUDY/NAME/study_done.json: a
finished run is never run again, and an interrupted study, run again, starts only what is left,
each unfinished run resumed from its newest checkpoint (`--resume`). A run that fails is retried
once (Tune's `max_failures`, the retry resuming), then reported: in STUDY/status.json, in the
summary printed at the end, and by the runs that needed it, which are skipped, not dropped.

STUDY/study.json holds the declared grid; a study directory runs one study at one scale.
On a cluster (`--ray HOST:PORT`) the study directory must be on a file system every node sees.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from comic.errors import Stopped, UserError
from comic.studies.grid import RunSpec, levels

DONE = "study_done.json"
"""Left in a run's directory when its command finished."""
STATUS = "status.json"
MANIFEST = "study.json"
RESUMABLE = ("train", "transfer", "distill")
"""Commands whose run directory resumes with --resume (`comic plan` resumes by itself)."""


def run_dir(study_dir: Path, run: RunSpec) -> Path:
    return study_dir / run.name


def finished(study_dir: Path, run: RunSpec) -> bool:
    return (run_dir(study_dir, run) / DONE).is_file()


def log_path(study_dir: Path, run: RunSpec) -> Path:
    return study_dir / "logs" / (run.name.replace("/", "__") + ".log")


def started(study_dir: Path, run: RunSpec) -> bool:
    """The run began before and saved a checkpoint to resume from."""
    return any((run_dir(study_dir, run) / "checkpoints").glob("*.msgpack"))


def command_line(study_dir: Path, run: RunSpec) -> list[str]:
    """`comic ARGV` of the run: as declared, or resuming the run it started before."""
    argv = run.argv(str(study_dir))
    if run.command in RESUMABLE and started(study_dir, run):
        if run.command == "transfer":  # a resumed transfer keeps the skills it saved
            i = argv.index("--skills")
            argv = argv[:i] + argv[i + 2 :]
        argv.append("--resume")
    return argv


_CHILD = (
    "import ctypes, os, signal, sys\n"
    "try:\n"
    "    ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG\n"
    "except (OSError, AttributeError):\n"
    "    pass\n"
    "os.execv(sys.executable, [sys.executable, '-m', 'comic.cli', *sys.argv[1:]])\n"
)
"""A trial's child: `comic ARGV`, sent SIGTERM (on which a run checkpoints and stops) if the trial's
process dies first (Linux), so that no run outlives a stopped study and holds its directory."""


def execute(spec: dict[str, Any]) -> None:
    """Run one trial: `comic ARGV` as a child process (the Ray Tune trainable). Raises with the
    log's last lines when the command fails; leaves DONE when it succeeds."""
    study_dir, name = Path(spec["study"]), spec["name"]
    run = RunSpec(**spec["run"])
    path = run_dir(study_dir, run)
    if (
        run.command in RESUMABLE
        and (path / "config.json").is_file()
        and not started(study_dir, run)
    ):
        shutil.rmtree(path)  # stopped while it set up: nothing to keep, and it starts afresh
    argv = command_line(study_dir, run)
    log = log_path(study_dir, run)
    log.parent.mkdir(parents=True, exist_ok=True)
    cpus = str(spec["cpus"])
    env = {**os.environ, "COMIC_PHYSICS_THREADS": cpus, "OMP_NUM_THREADS": cpus}
    if spec["cpus"] == 1:
        env["XLA_FLAGS"] = (
            env.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false"
        ).strip()
    start = time.time()
    with open(log, "a") as out:
        out.write(f"$ comic {' '.join(argv)}\n")
        out.flush()
        rc = subprocess.run(
            [sys.executable, "-c", _CHILD, *argv], stdout=out, stderr=subprocess.STDOUT,
            env=env, cwd=spec["cwd"], check=False,
        ).returncode  # fmt: skip
    if rc != 0:
        lines = log.read_text(errors="replace").strip().splitlines() or ["no output"]
        said = [line for line in lines if line.startswith(("error:", "stopped", "interrupted"))]
        raise RuntimeError(f"{name}: comic {run.command} exited {rc}: {(said or lines)[-1]}")
    path.mkdir(parents=True, exist_ok=True)
    done = {"argv": argv, "wall_s": time.time() - start}
    (path / DONE).write_text(json.dumps(done, indent=2))


def write_manifest(
    study_dir: Path, name: str, options: dict[str, Any], runs: list[RunSpec]
) -> None:
    """STUDY/study.json; a directory that holds another study (or another scale) is refused."""
    manifest = {"study": name, "options": options, "runs": [dataclasses.asdict(r) for r in runs]}
    path = study_dir / MANIFEST
    if path.is_file():
        saved = json.loads(path.read_text())
        if (saved.get("study"), saved.get("options")) != (name, options):
            raise UserError(
                f"--out {study_dir}",
                f"holds study {saved.get('study')!r} with options {saved.get('options')}: "
                "run it with those, or pass another --out",
            )
    study_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(manifest, indent=2))


def read_manifest(study_dir: Path) -> tuple[str, dict[str, Any], list[RunSpec]]:
    path = study_dir / MANIFEST
    if not path.is_file():
        raise UserError(str(study_dir), f"is not a study directory (no {MANIFEST})")
    saved = json.loads(path.read_text())
    return saved["study"], saved["options"], [RunSpec(**r) for r in saved["runs"]]


def read_status(study_dir: Path) -> dict[str, dict[str, Any]]:
    path = study_dir / STATUS
    return json.loads(path.read_text()) if path.is_file() else {}


def summary(study_dir: Path, runs: list[RunSpec]) -> dict[str, list[str]]:
    """Run names by state: finished, failed, skipped (a run it needs failed), left."""
    status = read_status(study_dir)
    out: dict[str, list[str]] = {"finished": [], "failed": [], "skipped": [], "left": []}
    for r in runs:
        state = "finished" if finished(study_dir, r) else status.get(r.name, {}).get("state")
        out[state if state in out else "left"].append(r.name)
    return out


class Progress:
    """The study as a whole on stderr: runs finished, running and left, and the time left, from
    the mean wall time of the runs finished here and the runs going at once. A run retried after
    a failure counts once."""

    def __init__(self, total: int, done: int, parallel: int) -> None:
        self.total, self.done, self.parallel = total, done, parallel
        self.walls: list[float] = []
        self.starts: dict[str, float] = {}
        """The runs going now, and when each started."""

    def line(self) -> str:
        running = len(self.starts)
        left = self.total - self.done - running
        eta = ""
        if self.walls:
            mean = sum(self.walls) / len(self.walls)
            eta = f", about {mean * (left + running / 2) / self.parallel / 60:.0f} min left"
        return f"study: {self.done}/{self.total} runs finished, {running} running, {left} left{eta}"

    def started(self, name: str) -> None:
        self.starts.setdefault(name, time.time())
        print(self.line(), file=sys.stderr, flush=True)

    def ended(self, name: str, ok: bool) -> None:
        start = self.starts.pop(name, time.time())
        if ok:
            self.done += 1
            self.walls.append(time.time() - start)
        print(self.line(), file=sys.stderr, flush=True)


def _callback(progress: Progress) -> Any:
    from ray import tune

    class _Callback(tune.Callback):  # type: ignore[misc]
        def on_trial_start(self, iteration, trials, trial, **info):  # type: ignore[no-untyped-def]
            progress.started(trial.config["trial"]["name"])

        def on_trial_complete(self, iteration, trials, trial, **info):  # type: ignore[no-untyped-def]
            progress.ended(trial.config["trial"]["name"], True)

        def on_trial_error(self, iteration, trials, trial, **info):  # type: ignore[no-untyped-def]
            progress.ended(trial.config["trial"]["name"], False)

    return _Callback()


def _trainable(config: dict[str, Any]) -> None:
    execute(config["trial"]["spec"])


def run_grid(
    study_dir: Path,
    runs: list[RunSpec],
    cpus: int,
    ray_address: str | None = None,
    cpus_per_run: int = 1,
    retries: int = 1,
) -> dict[str, list[str]]:
    """Run every unfinished run of the grid, round by round, on Ray Tune; returns `summary`."""
    from comic.agents.distributed import connect_ray, disconnect_ray

    study_dir = study_dir.resolve()
    # Ray would run the trials at niceness 15, below anything else on the machine
    os.environ.setdefault("RAY_worker_niceness", "0")
    status = read_status(study_dir)
    for r in runs:  # a run that failed or was skipped before gets its tries again
        if status.get(r.name, {}).get("state") in ("failed", "skipped"):
            status.pop(r.name)
    parallel = max(1, cpus // cpus_per_run)
    progress = Progress(len(runs), sum(finished(study_dir, r) for r in runs), parallel)
    started = connect_ray(ray_address or "local", cpus)
    from ray import tune

    try:
        for round_ in levels(runs):
            bad = {n for n, s in status.items() if s["state"] in ("failed", "skipped")}
            todo = []
            for r in round_:
                if finished(study_dir, r):
                    continue
                needs = sorted(set(r.after) & bad)
                if needs:
                    status[r.name] = {"state": "skipped", "error": f"needs {', '.join(needs)}"}
                    progress.total -= 1
                else:
                    todo.append(r)
            if todo:
                status.update(
                    _fit(study_dir, todo, parallel, cpus_per_run, retries, progress, tune)
                )
            (study_dir / STATUS).write_text(json.dumps(status, indent=2))
            if any(r.name not in status for r in todo):  # neither finished nor failed: stopped
                raise Stopped(
                    f"study stopped; {sum(finished(study_dir, r) for r in runs)} of {len(runs)} "
                    "runs finished; run the same command to go on"
                )
    finally:
        if started:
            disconnect_ray()
    return summary(study_dir, runs)


def _fit(
    study_dir: Path,
    todo: list[RunSpec],
    parallel: int,
    cpus_per_run: int,
    retries: int,
    progress: Progress,
    tune: Any,
) -> dict[str, dict[str, Any]]:
    """One Ray Tune experiment over `todo`; the state of each of its runs."""
    specs = [
        {
            "spec": {
                "study": str(study_dir), "name": r.name, "run": dataclasses.asdict(r),
                "cpus": cpus_per_run, "cwd": os.getcwd(),
            },
            "name": r.name,
        }
        for r in todo
    ]  # fmt: skip
    tuner = tune.Tuner(
        tune.with_resources(_trainable, {"cpu": cpus_per_run}),
        param_space={"trial": tune.grid_search(specs)},
        tune_config=tune.TuneConfig(max_concurrent_trials=parallel),
        run_config=tune.RunConfig(
            name=f"round_{int(time.time())}",
            storage_path=str(study_dir / "tune"),
            failure_config=tune.FailureConfig(max_failures=retries),
            callbacks=[_callback(progress)],
            verbose=0,
        ),
    )
    errors = {}
    for result in tuner.fit():
        if result.error is not None:
            lines = str(result.error).strip().splitlines()
            said = lines[-1] if lines else "failed"
            # Paths inside the study read relative to it: status.json is committed with reports.
            errors[result.config["trial"]["name"]] = said.replace(f"{study_dir.resolve()}/", "")
    out = {}
    for r in todo:
        if finished(study_dir, r):
            out[r.name] = {"state": "finished"}
        elif r.name in errors:
            out[r.name] = {"state": "failed", "error": errors[r.name]}
    return out
