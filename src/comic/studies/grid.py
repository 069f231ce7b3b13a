"""The paper's experiments (section 5) as declared grids of runs.

A study is a list of `RunSpec`s: each an ordinary `comic train | transfer | plan | distill` command
line with its run directory inside the study's, the settings it stands for (`factors`: D, beta,
architecture, data regime, task, seed, ...), and the runs it needs first (a transfer needs its
skills). `STUDIES` names the builders; `build(name, scale)` expands one into its runs, exactly:

    latent-kl       D x beta tracking runs (table 1), each low level transferred to go-to-target,
                    gaps and walls (figure 6, tables 2 and 3)
    architectures   mlp, lstm, mixture, product x data regimes (figure 7), each transferred to the
                    three tasks (tables 4-6)
    value-heads     one value head per reward term or one for the total, with and without the
                    clip id in the value's input (figure 5)
    joint           tracking alone, with get-up (10%), with catching (20%); then get-up and
                    catching learnt over each frozen low level (figure 8)
    two-stage       one-stage RL against experts planned, distilled and fine-tuned (section 6's
                    comparison with Merel et al. 2019), each transferred to go-to-target

A command line names another run of the study as `{study}/NAME`; the runner puts the study's
directory there.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from comic.errors import OptionError

STUDY = "{study}"
"""Where a command line names the study's directory (filled in by the runner)."""


@dataclass(frozen=True)
class RunSpec:
    """One run of a study: `comic COMMAND ARGS`, into `{study}/NAME`."""

    name: str
    """The run's directory inside the study's (e.g. 'tracking/D20_beta1e-05_seed0')."""
    command: str
    """'train', 'transfer', 'plan' or 'distill'."""
    args: tuple[str, ...]
    """Its options, the run directory (or the expert set's --out) included."""
    factors: dict[str, str] = field(default_factory=dict)
    """The settings the run stands for, by name (the report's rows and columns)."""
    after: tuple[str, ...] = ()
    """Runs of the study that must finish first."""
    kind: str = "tracking"
    """What the report reads from it: 'tracking' (reward per step), 'transfer' (episode return) or
    'experts' (an expert set, not reported)."""

    @property
    def path(self) -> str:
        return f"{STUDY}/{self.name}"

    def argv(self, study_dir: str) -> list[str]:
        """`comic ARGV` of the run, the study's directory filled in."""
        return [self.command, *(a.replace(STUDY, study_dir) for a in self.args)]


@dataclass(frozen=True)
class Scale:
    """How big a study's runs are."""

    name: str
    tracking_steps: int
    """Env steps of each tracking (and joint, and fine-tuning) run."""
    transfer_steps: int
    """Env steps of each transfer run."""
    num_envs: int
    eval_every_steps: int
    preset: str
    """The networks' size preset: 'cpu' (128 wide) or 'paper' (1024)."""
    window: float
    """The reported window: the last this fraction of each run's logged rows (the paper's
    tables average the logged returns of the last 1/30 to 1/20 of their runs)."""
    distill_steps: int = 20_000
    plan_samples: int = 128


SCALES = {
    # on this project's 2-core machine: a few minutes a run, every table labelled tiny scale
    "mini": Scale("mini", 100_000, 60_000, 32, 25_000, "cpu", 0.2, 5_000, 64),
    # the paper's transitions: 6e9 tracking (table 1), 3e9 go-to-target (table 4)
    "paper": Scale("paper", 6_000_000_000, 3_000_000_000, 64, 50_000_000, "paper", 1 / 30,
                   200_000, 256),
}  # fmt: skip

TRANSFER_TASKS = ("go_to_target", "gaps", "walls")
"""The locomotion transfer tasks (section 4.2, figure 3)."""

BUNDLED_REGIMES = {
    "walking": ("deepmimic_walk", "deepmimic_walk_loop"),
    "running": ("deepmimic_run", "deepmimic_run_loop", "deepmimic_jump"),
    "locomotion": (
        "deepmimic_walk", "deepmimic_walk_loop", "deepmimic_run", "deepmimic_run_loop",
        "deepmimic_jump", "deepmimic_spin", "deepmimic_crawl", "deepmimic_roll",
    ),
    "large": (),  # every clip
}  # fmt: skip
"""The data regimes of the bundled clips (`deepmimic_loops`, 17 clips, 2.1 minutes), standing
for the paper's four (figure 7): its walk_tiny (2 minutes of walking) by the walk and its 10 s
loop; run_jump_tiny (running and jumping) by the run, its loop and the jump; locomotion_small (40
minutes of locomotion) by every clip that moves the body across the floor; and the whole CMU
set (220 minutes) by all 17 clips. Each holds far less motion than the paper's: what they keep
is the order, from one gait to every motion there is."""
CMU_REGIMES = {
    "walking": "walk_tiny",
    "running": "run_jump_tiny",
    "locomotion": "locomotion_small",
    "large": None,
}
"""The paper's regimes in dm_control's CMU file (`--cmu cmu_2020.h5`): its subsets (None: all)."""
BUNDLED_DATA = "deepmimic_loops"


@dataclass(frozen=True)
class Options:
    """What every study takes from the command line."""

    scale: Scale
    seeds: tuple[int, ...] = (0,)
    cmu: str | None = None
    """dm_control's cmu_2020.h5, for the paper's data regimes (None: the bundled clips)."""


def data_args(regime: str, options: Options) -> tuple[str, ...]:
    """`--data ... [--subset ...]` of a data regime."""
    if options.cmu is not None:
        subset = CMU_REGIMES[regime]
        return ("--data", options.cmu, *(("--subset", subset) if subset else ()))
    clips = BUNDLED_REGIMES[regime]
    return ("--data", BUNDLED_DATA, *(("--subset", ",".join(clips)) if clips else ()))


def _run_args(options: Options, steps: int, seed: int) -> tuple[str, ...]:
    s = options.scale
    return (
        "--steps", str(steps), "--seed", str(seed), "--num-envs", str(s.num_envs),
        "--eval-every-steps", str(min(s.eval_every_steps, steps)), "--no-progress",
    )  # fmt: skip


def tracking(
    name: str, factors: dict[str, str], options: Options, seed: int, *extra: str
) -> RunSpec:
    """A tracking run of `comic train` with the scale's schedule and network preset."""
    s = options.scale
    args = (
        "--run-dir", f"{STUDY}/{name}", "--preset", s.preset,
        *_run_args(options, s.tracking_steps, seed), *extra,
    )  # fmt: skip
    return RunSpec(name, "train", args, {**factors, "seed": str(seed)})


def transfers(
    skills: RunSpec, tasks: tuple[str, ...], options: Options, prefix: str = ""
) -> list[RunSpec]:
    """A fresh high level of each task learnt over the frozen low level of `skills`."""
    seed = int(skills.factors["seed"])
    out = []
    for task in tasks:
        name = f"{prefix}{task}/{skills.name.split('/', 1)[1]}"
        args = (
            "--task", task, "--skills", skills.path, "--run-dir", f"{STUDY}/{name}",
            *_run_args(options, options.scale.transfer_steps, seed),
        )  # fmt: skip
        factors = {**skills.factors, "task": task}
        out.append(RunSpec(name, "transfer", args, factors, (skills.name,), "transfer"))
    return out


# ---------------------------------------------------------------------------------------------
# The studies.
# ---------------------------------------------------------------------------------------------

LATENT_SIZES = (20, 40, 60)
BETAS = (1e-5, 1e-4, 2e-4, 5e-4)


def latent_kl(options: Options) -> list[RunSpec]:
    """Table 1, figure 6, tables 2 and 3: MLP low levels on the locomotion regime."""
    runs: list[RunSpec] = []
    for seed in options.seeds:
        for d in LATENT_SIZES:
            for beta in BETAS:
                name = f"tracking/D{d}_beta{beta:g}_seed{seed}"
                factors = {"D": str(d), "beta": f"{beta:g}"}
                run = tracking(
                    name, factors, options, seed, *data_args("locomotion", options),
                    "--latent-size", str(d), "--beta", f"{beta:g}",
                )  # fmt: skip
                runs += [run, *transfers(run, TRANSFER_TASKS, options)]
    return runs


ARCHITECTURES = ("mlp", "lstm", "mixture", "product")


def architectures(options: Options) -> list[RunSpec]:
    """Figure 7 and tables 4-6: the four low levels in the four data regimes."""
    runs: list[RunSpec] = []
    for seed in options.seeds:
        for regime in BUNDLED_REGIMES:
            for arch in ARCHITECTURES:
                name = f"tracking/{arch}_{regime}_seed{seed}"
                factors = {"architecture": arch, "data": regime}
                run = tracking(
                    name, factors, options, seed, *data_args(regime, options),
                    "--architecture", arch,
                )  # fmt: skip
                runs += [run, *transfers(run, TRANSFER_TASKS, options)]
    return runs


def value_heads(options: Options) -> list[RunSpec]:
    """Figure 5: a value head per reward term or one, with and without the clip id (MLP, D=60,
    beta=1e-4, the locomotion regime)."""
    runs = []
    for seed in options.seeds:
        for heads in ("per_term", "single"):
            for clip_id in (True, False):
                label = "with_clip_id" if clip_id else "without_clip_id"
                runs.append(
                    tracking(
                        f"tracking/{heads}_{label}_seed{seed}",
                        {"value heads": heads, "clip id": "yes" if clip_id else "no"},
                        options,
                        seed,
                        *data_args("locomotion", options),
                        "--value-heads",
                        heads,
                        "--value-clip-id" if clip_id else "--no-value-clip-id",
                    )  # fmt: skip
                )
    return runs


JOINT = {"alone": (), "get_up": ("--joint", "get_up=0.1"), "catch": ("--joint", "catch=0.2")}
"""The low levels of the joint study: tracking alone and with each complementary task."""


def joint(options: Options) -> list[RunSpec]:
    """Figure 8: tracking (all clips) alone, with get-up 10% and with catching 20%; then get-up and
    catching learnt over each frozen low level."""
    runs: list[RunSpec] = []
    for seed in options.seeds:
        for label, extra in JOINT.items():
            run = tracking(
                f"tracking/{label}_seed{seed}", {"trained with": label}, options, seed,
                *data_args("large", options), *extra,
            )  # fmt: skip
            runs += [run, *transfers(run, ("get_up", "catch"), options)]
    return runs


def two_stage(options: Options) -> list[RunSpec]:
    """One-stage RL (the paper's) against two stages (experts planned by `comic plan`, distilled by
    `comic distill`, fine-tuned by RL toward the experts), each transferred to go-to-target, on the
    walking regime (2 clips: the planning is the cost)."""
    s = options.scale
    data = data_args("walking", options)
    runs: list[RunSpec] = []
    for seed in options.seeds:
        one = tracking(
            f"tracking/one_stage_seed{seed}", {"route": "one-stage"}, options, seed, *data
        )
        experts = f"experts/seed{seed}"
        clips = ("--clips", *BUNDLED_REGIMES["walking"]) if options.cmu is None else ()
        plan = RunSpec(
            experts, "plan",
            (*data[:2], *clips, "--out", f"{STUDY}/{experts}", "--samples", str(s.plan_samples),
             "--lookahead", "60", "--seed", str(seed)),
            {"route": "experts", "seed": str(seed)}, kind="experts",
        )  # fmt: skip
        distilled = f"distilled/seed{seed}"
        distill = RunSpec(
            distilled, "distill",
            ("--experts", f"{STUDY}/{experts}", "--run-dir", f"{STUDY}/{distilled}",
             "--steps", str(s.distill_steps), "--seed", str(seed), "--preset", s.preset,
             "--no-progress"),
            {"route": "distilled", "seed": str(seed)}, (experts,),
        )  # fmt: skip
        tuned = tracking(
            f"tracking/two_stage_seed{seed}", {"route": "two-stage"}, options, seed, *data,
            "--init-from", f"{STUDY}/{distilled}", "--experts", f"{STUDY}/{experts}",
            "--imitation-weight", "1",
        )  # fmt: skip
        tuned = RunSpec(tuned.name, tuned.command, tuned.args, tuned.factors, (distilled, experts))
        runs += [one, plan, distill, tuned]
        runs += transfers(one, ("go_to_target",), options) + transfers(
            tuned, ("go_to_target",), options
        )
    return runs


STUDIES: dict[str, Callable[[Options], list[RunSpec]]] = {
    "latent-kl": latent_kl,
    "architectures": architectures,
    "value-heads": value_heads,
    "joint": joint,
    "two-stage": two_stage,
}


def build(name: str, options: Options) -> list[RunSpec]:
    """The runs of study `name`, each once, every `after` naming a run of the study."""
    if name not in STUDIES:
        raise OptionError("study", name, f"no such study; studies: {', '.join(STUDIES)}")
    runs = STUDIES[name](options)
    names = [r.name for r in runs]
    if len(set(names)) != len(names):
        raise ValueError(f"study {name} declares a run twice")
    for r in runs:
        missing = set(r.after) - set(names)
        if missing:
            raise ValueError(f"run {r.name} of study {name} needs {sorted(missing)}, not declared")
    return runs


def levels(runs: list[RunSpec]) -> list[list[RunSpec]]:
    """The runs in rounds: each round's runs need only runs of earlier rounds."""
    done: set[str] = set()
    left = list(runs)
    out = []
    while left:
        ready = [r for r in left if set(r.after) <= done]
        if not ready:
            raise ValueError(f"runs that wait on each other: {[r.name for r in left]}")
        out.append(ready)
        done |= {r.name for r in ready}
        left = [r for r in left if r.name not in done]
    return out
