"""Episode starts where the policy fails (`TrackingConfig.start_priority`).

The valid start frames of each clip are cut into segments of `SEGMENT_FRAMES` frames (1 s at
30 Hz). Each training step records, per segment, how many environments were in it and how many
of those terminated there (lost track), both counts decaying by `DECAY` per step. A prioritised
start picks a segment with probability proportional to its failure rate times its length (the
terminations it would see if starts were uniform), then a frame uniformly within it, so starts
gather where the episodes end. This is the hard-case sampling of PHC and ProtoMotions, by segment
rather than by whole clip.
"""

from __future__ import annotations

import numpy as np

SEGMENT_FRAMES = 30
DECAY = 0.999
"""Per task step (B environments): a half-life of about 700 steps, 44k env steps at B = 64."""


class FailureStarts:
    """Decayed visits and terminations by segment of the clips' start frames."""

    def __init__(self, counts: np.ndarray, segment: int = SEGMENT_FRAMES, decay: float = DECAY):
        """`counts` [C]: valid start frames per clip (frames 0 .. counts[c] - 1)."""
        counts = np.asarray(counts, np.int64)
        per_clip = -(-counts // segment)  # ceil
        self.counts, self.segment, self.decay = counts, segment, decay
        self.seg_offset = np.cumsum(per_clip) - per_clip
        """[C] first segment of each clip."""
        self.clip = np.repeat(np.arange(counts.size), per_clip)
        """[S] clip of each segment."""
        self.first = (np.arange(self.clip.size) - self.seg_offset[self.clip]) * segment
        """[S] first frame of each segment."""
        self.size = np.minimum(segment, counts[self.clip] - self.first)
        """[S] frames in each segment."""
        self.visits = np.zeros(self.clip.size)
        self.failures = np.zeros(self.clip.size)

    def segment_of(self, clip: np.ndarray, frame: np.ndarray) -> np.ndarray:
        """Segments of frames (past the last start frame: the clip's last segment)."""
        frame = np.minimum(frame, self.counts[clip] - 1)
        return self.seg_offset[clip] + frame // self.segment

    def record(self, clip: np.ndarray, frame: np.ndarray, failed: np.ndarray) -> None:
        """One step of B environments at frames `frame` of clips `clip`; `failed` [B] lost track.
        Clips with no start frame are ignored."""
        keep = self.counts[clip] > 0
        seg = self.segment_of(clip[keep], frame[keep])
        self.visits *= self.decay
        self.failures *= self.decay
        np.add.at(self.visits, seg, 1.0)
        np.add.at(self.failures, seg[failed[keep]], 1.0)

    def weights(self) -> np.ndarray:
        """[S] probability of each segment for a prioritised start (zeros before any failure)."""
        rate = self.failures / np.maximum(self.visits, 1.0)
        w = rate * self.size
        total = w.sum()
        return w / total if total > 0 else w

    def sample(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """`n` prioritised starts (clip [n], frame [n]); call only once `weights` sum to 1."""
        seg = rng.choice(self.clip.size, size=n, p=self.weights())
        return self.clip[seg], self.first[seg] + rng.integers(0, self.size[seg])
