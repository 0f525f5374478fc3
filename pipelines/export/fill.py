"""Finite per-frame values for the exports: what a frame holds where pdx stores NaN (an object not tracked).

pdx marks a frame invalid when an object's pose is unknown and stores its object points, its
proximity and its pose as NaN; the exports' readers (DP3's normaliser and encoder, LeRobot's
normaliser and its parquet aggregation) need finite values. Each NaN entry takes the value of the
last frame of its episode in which it was seen (the first one after it, for a loss at the start):
the "freeze" model of ``pdx eval --occlusion-mode freeze``. ``valid`` stays the mask.
"""

from __future__ import annotations

import numpy as np


def hold_last_valid(values: np.ndarray) -> np.ndarray:
    """(L, ...) per-frame values of one episode with NaN entries replaced along time: by the last finite
    value before them, or the first one after them when none came before; entries NaN in every frame stay NaN.
    An entry is the first axis after time (a point, a region); it is NaN when any of its components is."""
    L = values.shape[0]
    finite = np.isfinite(values.reshape(L, values.shape[1], -1)).all(-1)  # (L, N)
    frame = np.where(finite, np.arange(L)[:, None], -1)
    last = np.maximum.accumulate(frame, axis=0)
    first = np.where(finite.any(0), finite.argmax(0), 0)
    source = np.where(last < 0, first[None], last)
    return values[source, np.arange(values.shape[1])[None]]
