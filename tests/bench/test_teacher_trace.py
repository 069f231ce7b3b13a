"""`comic bench teacher --trace`: the teacher's episode on a bundled clip, step by step."""

from benchmarks.teacher import trace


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
