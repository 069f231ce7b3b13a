"""The error report of a retargeted clip: each figure beside the bound it must keep.

`figures.report_figures` and `cleanup.clean_source` measure a clip; `BOUNDS` says which values are
plausible for a human motion on the CMU body, and `format_report` prints them with the ones out of
bounds marked. The bounds hold for every bundled DeepMimic clip and for the real CMU files in the
tests (a run and a backflip), with room; what they catch is what real files go wrong with: a T-pose
frame snapping into the motion (61 rad/s), a body floating above the floor (foot contact 0), feet
sunk into it or skating over it, a source that asks the joints for more than they allow.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass


@dataclass(frozen=True)
class Bound:
    """A report figure and the range it must stay in."""

    key: str
    """Key in `Clip.report`."""
    label: str
    unit: str
    low: float | None = None
    """Least plausible value (None: no lower bound)."""
    high: float | None = None
    """Greatest plausible value (None: no upper bound)."""

    def holds(self, value: float) -> bool:
        return (self.low is None or value >= self.low) and (self.high is None or value <= self.high)

    @property
    def text(self) -> str:
        """The bound as it is printed, e.g. '<= 50' or '>= 0.05'."""
        if self.low is not None and self.high is not None:
            return f"{self.low:g}..{self.high:g}"
        return f">= {self.low:g}" if self.low is not None else f"<= {self.high:g}"


BOUNDS = (
    Bound("joint_speed_max_rad_s", "joint speed, fastest", "rad/s", high=50.0),
    Bound("foot_contact_fraction", "foot contact", "of steps", low=0.05),
    Bound("foot_penetration_max_cm", "foot penetration, deepest", "cm", high=1.0),
    Bound("foot_sliding_cm_per_step", "foot sliding in contact", "cm/step", high=2.0),
    Bound("joint_limit_fraction", "joint-limit time", "of joint-frames", high=0.10),
    Bound("bone_direction_error_deg", "bone direction error", "deg", high=5.0),
    Bound("keypoint_error_cm", "keypoint error", "cm", high=10.0),
    Bound("rest_frames_inside", "rest-pose frames inside", "frames", high=0.0),
    Bound("discontinuities", "discontinuities inside", "steps", high=0.0),
)
"""Figures checked and their bounds. Joint speed: a kicking knee or a throwing elbow reaches 30-45
rad/s, the bundled clips at most 38; contact: a clip whose feet touch the floor in fewer than 5% of
its steps floats (the bundled clips: 12-72%; the real CMU run and backflip 28-29%); penetration, sliding
and bone direction: the acceptance figures of the retargeter; joint-limit time: the fraction of
(frame, joint) pairs held at a limit (bundled: 1-5%)."""

COUNTS = ("frames", "steps")
"""Units of figures that count things (printed without decimals)."""

NOTES = (
    ("source_frames", "source frames", "{:.0f}"),
    ("rest_frames_dropped", "rest-pose frames dropped", "{:.0f}"),
    ("frames_trimmed", "frames trimmed at a discontinuity", "{:.0f}"),
    ("repaired_bone_frames", "foot directions repaired (frames)", "{:.0f}"),
    ("discontinuity_frame", "first discontinuity at source frame", "{:.0f}"),
)
"""Figures printed without a bound: what cleaning did."""


def out_of_bounds(report: Mapping[str, float]) -> list[Bound]:
    """The `BOUNDS` whose figure is in `report` and outside its range."""
    return [b for b in BOUNDS if b.key in report and not b.holds(report[b.key])]


def format_report(name: str, report: Mapping[str, float]) -> str:
    """Lines: the clip, then each bounded figure with its bound ('OUT' where it does not hold),
    then what cleaning did."""
    if not any(b.key in report for b in BOUNDS):
        return f"{name}: no retargeting report (clips of the body itself are not retargeted)"
    lines = [f"{name}:"]
    for b in BOUNDS:
        if b.key in report:
            mark = "" if b.holds(report[b.key]) else "  OUT"
            value = f"{report[b.key]:.0f}" if b.unit in COUNTS else f"{report[b.key]:.2f}"
            lines.append(f"  {b.label:<34}{value:>8} {b.unit:<16}{b.text:>9}{mark}")
    for key, label, fmt in NOTES:
        if report.get(key):
            lines.append(f"  {label:<34}{fmt.format(report[key]):>8}")
    return "\n".join(lines)


def bounds_summary(report: Mapping[str, float]) -> str:
    """One line naming the figures out of bounds, e.g. 'joint speed, fastest 61.37 rad/s (<= 50)'."""
    return "; ".join(
        f"{b.label} {report[b.key]:.2f} {b.unit} ({b.text})" for b in out_of_bounds(report)
    )
