"""`comic bench teacher --trace`: the teacher's episode on a bundled clip, step by step."""

from comic.bench.teacher import trace


def test_the_teacher_falls_on_the_walk_with_its_stance_knee_beyond_reach(capsys):
    figures = trace("deepmimic_walk", "deepmimic")
    out = capsys.readouterr().out
    # The bundled walk has 43 frames; the teacher alone falls within them (BENCHMARKS.md, "The
    # teacher on the walk"): the stance knee has to give more than its actuator could at the
    # reference angle, so the body sinks and pitches over.
    assert 10 < figures["steps"] < 43
    assert figures["knee_beyond_reach_steps"] >= 3
    assert f"ended after {figures['steps']} steps of 43 frames" in out
    assert (
        len([line for line in out.splitlines() if line[:4].strip().isdigit()]) == figures["steps"]
    )


def test_a_held_start_removes_the_first_steps_jolt(capsys):
    """From zero activations the stance knee's actuator starts at its full flexing force (160 Nm,
    toward mid-range); held at the start pose it starts at none, and the body still falls."""

    def first_force(hold: bool) -> tuple[float, int]:
        figures = trace("deepmimic_walk", "deepmimic", hold)
        row = [line for line in capsys.readouterr().out.splitlines() if line.startswith("   0 ")]
        return float(row[0].split()[8]), figures["steps"]

    (zero, zero_steps), (held, held_steps) = first_force(False), first_force(True)
    assert zero == -160.0 and abs(held) < 1.0
    assert 10 < held_steps < 43 and held_steps != zero_steps
