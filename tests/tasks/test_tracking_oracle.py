"""Oracle: our batched tracking task equals dm_control's `MultiClipMocapTracking(reward_type='comic')`.

Both are started on the same states — every start frame of the reference, and randomly perturbed
copies (noisy pose and velocity, random actions) — and stepped with the same actions until
dm_control's episode ends. After reset and after every step we compare every observable, the
reward and its named terms, the termination error, how the episode ended, and the physics state.
On the 2019 body with dm_control's own test file, and on the 2020 body with clips exported to
dm_control's format.
"""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest

from comic.mocap.dm_control_h5 import export_h5, import_h5
from comic.mocap.library import ClipLibrary
from comic.tasks.tracking import REFERENCE, TrackingConfig, TrackingTask
from comic.tasks.walker import PROPRIO

TOL = 1e-6


def dm_env(walker_cls, path, ids, min_steps, seed=0):
    from dm_control import composer
    from dm_control.locomotion import arenas
    from dm_control.locomotion.tasks.reference_pose import tracking, types

    task = tracking.MultiClipMocapTracking(
        walker=walker_cls,
        arena=arenas.Floor(),
        ref_path=str(path),
        dataset=types.ClipCollection(ids=tuple(ids)),
        ref_steps=(1, 2, 3, 4, 5),
        min_steps=min_steps,
        reward_type="comic",
    )
    return composer.Environment(
        task=task, random_state=seed, strip_singleton_obs_buffer_dim=True
    ), task


def start_dm(env, task, clip: int, frame: int, dq: np.ndarray, dv: np.ndarray):
    """Reset dm_control's env at (clip, frame) with the walker's qpos/qvel offset by dq/dv."""
    task._possible_starts = [(clip, frame)]
    task._start_probabilities = np.array([1.0])
    set_walker = type(task)._set_walker

    def perturbed(physics):
        set_walker(task, physics)
        physics.data.qpos[:] += dq
        physics.data.qvel[:] += dv
        physics.data.qpos[3:7] /= np.linalg.norm(physics.data.qpos[3:7])
        from dm_control.mujoco.wrapper import mjbindings

        mjbindings.mjlib.mj_kinematics(physics.model.ptr, physics.data.ptr)

    task._set_walker = perturbed
    ts = env.reset()
    return ts, env.physics.data.qpos.copy(), env.physics.data.qvel.copy()


def part(obs_group: np.ndarray, layout, name: str) -> np.ndarray:
    return obs_group[dict(layout)[name]]


def compare_obs(ours: dict, theirs: dict, layout, row: int, where: str, errs: dict):
    for group, names in (("proprio", PROPRIO), ("reference", REFERENCE)):
        for name in names:
            a = part(ours[group][row], layout[group], name)
            b = np.asarray(theirs[f"walker/{name}"], dtype=np.float64).ravel()
            assert a.shape == b.shape, f"{where} {name}: shape {a.shape} vs {b.shape}"
            errs[name] = max(errs.get(name, 0.0), float(np.max(np.abs(a - b), initial=0.0)))
    assert int(ours["clip_id"][row, 0]) == int(np.ravel(theirs["walker/clip_id"])[0]), where
    errs["time_in_clip"] = max(
        errs.get("time_in_clip", 0.0),
        abs(
            float(ours["time_in_clip"][row, 0]) - float(np.ravel(theirs["walker/time_in_clip"])[0])
        ),
    )


def run_oracle(
    library: ClipLibrary,
    walker_cls,
    h5_path,
    rng,
    perturb: bool,
    min_steps: int,
    every: int = 1,
    num_envs: int = 3,
):
    """Max |ours - dm_control| per compared quantity over every start of every clip.

    Our task holds `num_envs` environments; each dm_control episode is replayed on one row while
    the other rows run their own episodes on random actions (they must not influence it).
    """
    env, dtask = dm_env(walker_cls, h5_path, library.names, min_steps)
    starts = list(dtask._possible_starts)[::every]
    ours = TrackingTask(
        library,
        TrackingConfig(num_envs=num_envs, min_steps=min_steps, obs_dtype="float64", nthread=2),
    )
    ours.reset(0)
    nq, nv = ours.body.nq, ours.body.nv
    errs: dict[str, float] = {}
    endings = {"terminated": 0, "truncated": 0}
    for i, (clip, frame) in enumerate(starts):
        row = i % num_envs
        dq, dv = np.zeros(nq), np.zeros(nv)
        if perturb:
            dq[7:] = rng.uniform(-0.004, 0.004, nq - 7)
            # mild and strong pushes: the strong ones end in termination within the short clips
            dv[:] = rng.normal(0.0, 0.5 if i % 2 else 5.0, nv)
        ts, qpos, qvel = start_dm(env, dtask, clip, frame, dq, dv)
        ours.reset_to(np.array([row]), np.array([clip]), np.array([frame]), qpos[None], qvel[None])
        compare_obs(
            ours.obs, ts.observation, ours.obs_layout, row, f"clip {clip} start {frame}", errs
        )
        t = frame
        while True:
            target = library[clip].joints[min(t + 1, library[clip].num_frames - 1)]
            action = dtask._walker.cmu_pose_to_actuation(target)
            if perturb:
                action = np.clip(action + rng.normal(0.0, 0.3, action.shape), -1.0, 1.0)
            batch_action = rng.uniform(-1.0, 1.0, (num_envs, ours.action_size))
            batch_action[row] = action
            ts = env.step(action)
            ots = ours.step(batch_action)
            t += 1
            where = f"clip {clip} start {frame} step {t}"
            assert not ots.info["faults"][row], where
            compare_obs(ots.final_obs, ts.observation, ours.obs_layout, row, where, errs)
            _max(errs, "reward", abs(ots.reward[row] - ts.reward))
            for k, v in dtask.last_reward_channels.items():
                _max(errs, f"reward/{k}", abs(ots.reward_terms[k][row] - v))
            _max(
                errs,
                "termination_error",
                abs(ots.info["termination_error"][row] - dtask._termination_error),
            )
            if ts.last():
                assert ots.terminated[row] == (ts.discount == 0.0), where
                assert ots.truncated[row] == (ts.discount == 1.0), where
                endings["terminated" if ts.discount == 0.0 else "truncated"] += 1
                break
            assert not (ots.terminated[row] or ots.truncated[row]), where
            _max(errs, "qpos", np.abs(ours.sim.qpos[row] - env.physics.data.qpos).max())
            _max(errs, "qvel", np.abs(ours.sim.qvel[row] - env.physics.data.qvel).max())
    return errs, endings


def _max(errs: dict, key: str, value) -> None:
    errs[key] = max(errs.get(key, 0.0), float(value))


def _assert_close(errs: dict, endings: dict, perturb: bool):
    worst = max(errs, key=errs.get)
    print(
        f"max errors (worst {worst} {errs[worst]:.2e}):",
        {k: f"{v:.1e}" for k, v in errs.items()},
        endings,
    )
    bad = {k: v for k, v in errs.items() if not v <= TOL}
    assert not bad, f"differ from dm_control by more than {TOL}: {bad}"
    assert endings["truncated"] > 0
    if perturb:
        assert endings["terminated"] > 0, "perturbed starts should also exercise termination"


@pytest.fixture(scope="module")
def lib2019_raw(dm_test_file, body2019):
    """dm_control's test clips as stored: its file has zeros for center_of_mass, so ours must too."""
    lib = import_h5(dm_test_file, body2019)
    with h5py.File(dm_test_file, "r") as f:
        clips = [
            dataclasses.replace(
                c, com_world=np.asarray(f[c.name]["walkers/walker_0/center_of_mass"]).T.copy()
            )
            for c in lib.clips
        ]
    return ClipLibrary(tuple(clips))


@pytest.fixture(scope="module")
def lib2020_h5(lib2020, body2020, tmp_path_factory):
    """The 2020-body test clips (0.03 s frames) exported to dm_control's format."""
    path = tmp_path_factory.mktemp("h5") / "clips2020.h5"
    export_h5(lib2020, path, body2020)
    return path


@pytest.mark.parametrize("perturb", [False, True], ids=["reference", "perturbed"])
def test_oracle_2019_body_dm_control_test_file(lib2019_raw, dm_test_file, perturb):
    from dm_control.locomotion import walkers

    errs, endings = run_oracle(
        lib2019_raw,
        walkers.CMUHumanoidPositionControlled,
        dm_test_file,
        np.random.default_rng(1),
        perturb,
        min_steps=1,  # 10-frame clips: dm_control's own test uses min_steps=1 too
    )
    _assert_close(errs, endings, perturb)


@pytest.mark.parametrize("perturb", [False, True], ids=["reference", "perturbed"])
def test_oracle_2020_body_exported_clips(lib2020, lib2020_h5, perturb):
    """Default min_steps, 6 substeps per control step (0.03 s frames), every 5th start."""
    min_steps = TrackingConfig().min_steps
    from dm_control.locomotion import walkers

    errs, endings = run_oracle(
        lib2020,
        walkers.CMUHumanoidPositionControlledV2020,
        lib2020_h5,
        np.random.default_rng(2),
        perturb,
        min_steps=min_steps,
        every=5,
    )
    _assert_close(errs, endings, perturb)


@pytest.mark.slow
@pytest.mark.parametrize("perturb", [False, True], ids=["reference", "perturbed"])
def test_oracle_2020_body_bundled_deepmimic_clips(body2020, tmp_path, perturb):
    """The bundled data set (retargeted DeepMimic clips, 0.03 s), exported: every 15th start."""
    from dm_control.locomotion import walkers

    from comic.mocap.datasets import load_dataset

    lib = load_dataset("deepmimic", body2020).select(
        ["deepmimic_walk", "deepmimic_run", "deepmimic_cartwheel"]
    )
    path = export_h5(lib, tmp_path / "deepmimic.h5", body2020)
    errs, endings = run_oracle(
        lib,
        walkers.CMUHumanoidPositionControlledV2020,
        path,
        np.random.default_rng(3),
        perturb,
        min_steps=TrackingConfig().min_steps,
        every=15,
    )
    _assert_close(errs, endings, perturb)
