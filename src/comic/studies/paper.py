"""The paper's numbers (section 5), keyed as the studies' factors are, for the report's columns."""

from __future__ import annotations

BETA_KEYS = ("1e-05", "0.0001", "0.0002", "0.0005")
"""beta as a study's factors spell it (`f"{beta:g}"`), in the tables' column order."""


def _by_d_beta(rows: dict[str, tuple]) -> dict[tuple[str, ...], tuple]:
    return {(d, b): v for d, values in rows.items() for b, v in zip(BETA_KEYS, values, strict=True)}


TABLE_1 = _by_d_beta(
    {
        "20": ((0.69,), (0.69,), (0.69,), (0.62,)),
        "40": ((0.69,), (0.69,), (0.70,), (0.59,)),
        "60": ((0.70,), (0.69,), (0.70,), (0.62,)),
    }
)
"""Average tracking reward per step after 6e9 transitions, by (D, beta)."""
TABLE_2 = _by_d_beta(
    {
        "20": ((514, 6), (550, 5), (551, 5), (578, 5)),
        "40": ((536, 5), (532, 6), (520, 5), (576, 6)),
        "60": ((527, 5), (447, 5), (614, 7), (628, 5)),
    }
)
"""Gaps: mean return ± s.e. over the logged rewards of one run, 1.45e9-1.5e9 transitions."""
TABLE_3 = _by_d_beta(
    {
        "20": ((576, 4), (635, 4), (643, 4), (817, 3)),
        "40": ((641, 5), (591, 4), (621, 4), (785, 4)),
        "60": ((647, 4), (524, 4), (592, 4), (788, 4)),
    }
)
"""Walls: mean return ± s.e. over the logged rewards of one run, 0.95e9-1e9 transitions."""

REGIMES = ("walking", "running", "locomotion", "large")
"""The paper's data regimes in its tables' column order: walk_tiny (2 min), run_jump_tiny
(2 min), locomotion_small (40 min), all (220 min)."""


def _by_arch_regime(rows: dict[str, tuple]) -> dict[tuple[str, ...], tuple]:
    return {(a, r): v for a, values in rows.items() for r, v in zip(REGIMES, values, strict=True)}


TABLE_4 = _by_arch_regime(
    {
        "mlp": ((151, 6), (213, 6), (261, 4), (280, 7)),
        "lstm": ((19, 1), (30, 1), (181, 4), (264, 5)),
        "mixture": ((19, 1), (84, 2), (100, 3), (177, 4)),
        "product": ((73, 3), (13, 1), (142, 3), (154, 3)),
    }
)
"""Go-to-target: mean return ± s.e., 2.9e9-3e9 transitions, three runs."""
TABLE_5 = _by_arch_regime(
    {
        "mlp": ((461, 8), (500, 8), (628, 5), (556, 3)),
        "lstm": ((77, 1), (217, 3), (261, 2), (266, 2)),
        "mixture": ((144, 1), (421, 4), (506, 4), (433, 3)),
        "product": ((164, 1), (216, 1), (174, 2), (417, 6)),
    }
)
"""Gaps: mean return ± s.e., 1.4e9-1.5e9 transitions, one run."""
TABLE_6 = _by_arch_regime(
    {
        "mlp": ((626, 5), (569, 5), (807, 6), (622, 5)),
        "lstm": ((152, 2), (368, 5), (660, 7), (725, 6)),
        "mixture": ((159, 2), (351, 4), (512, 11), (679, 10)),
        "product": ((391, 5), (264, 4), (638, 7), (647, 6)),
    }
)
"""Walls: mean return ± s.e., 0.95e9-1e9 transitions, one run."""
