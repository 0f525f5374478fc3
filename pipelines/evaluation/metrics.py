"""Pure metric functions of the offline evaluation (arrays in, numbers out)."""

from __future__ import annotations

import numpy as np

FINGER_WORDS = ("thumb", "index", "middle", "ring", "pinky", "little", "finger", "hand", "palm")


def arm_joint_count(action_names: list[str]) -> int:
    """Leading action features that command the arm: those before the first name with a finger word
    (thumb, index, middle, ring, pinky, little, finger, hand, palm). Override where names differ."""
    for i, name in enumerate(action_names):
        if any(w in name.lower() for w in FINGER_WORDS):
            return i
    return len(action_names)


def split_mse(pred: np.ndarray, expert: np.ndarray, arm: int) -> dict[str, float]:
    """Mean squared error (robot units²) over everything, the first ``arm`` features and the rest."""
    err = (np.asarray(pred, np.float64) - np.asarray(expert, np.float64)) ** 2
    out = {"all": float(err.mean()) if err.size else float("nan")}
    out["arm"] = float(err[..., :arm].mean()) if arm > 0 and err.size else float("nan")
    out["hand"] = float(err[..., arm:].mean()) if arm < err.shape[-1] and err.size else float("nan")
    return out


def binary_scores(pred: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Accuracy, precision, recall and F1 of boolean predictions against boolean labels."""
    p, t = np.asarray(pred, bool), np.asarray(truth, bool)
    tp, fp, fn = int((p & t).sum()), int((p & ~t).sum()), int((~p & t).sum())
    precision = tp / (tp + fp) if tp + fp else float("nan")
    recall = tp / (tp + fn) if tp + fn else float("nan")
    f1 = 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else float("nan")
    return {
        "accuracy": float((p == t).mean()) if len(p) else float("nan"),
        "precision": precision,
        "recall": recall,
        "f1": f1,
    }


def onset(flags: np.ndarray) -> int | None:
    """Index of the first True, or None."""
    idx = np.flatnonzero(np.asarray(flags, bool))
    return int(idx[0]) if len(idx) else None


def first_exceed(values: np.ndarray, threshold: float) -> int | None:
    """Index of the first value above ``threshold`` (NaN never exceeds), or None."""
    v = np.asarray(values, np.float64)
    return onset(np.nan_to_num(v, nan=-np.inf) > threshold)


def finite_mean(values: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    """The mean of the finite values (along ``axis``); NaN where there are none — a figure that does not
    apply — without numpy's empty-slice warning."""
    v = np.asarray(values, np.float64)
    ok = np.isfinite(v)
    n = ok.sum(axis=axis)
    total = np.where(ok, v, 0.0).sum(axis=axis)
    mean = np.where(n > 0, total / np.maximum(n, 1), np.nan)
    return float(mean) if axis is None else mean


def percentiles(values: np.ndarray, qs: tuple[float, ...] = (50, 90, 99)) -> dict[str, float]:
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    return {f"p{q:g}": float(np.percentile(v, q)) if len(v) else float("nan") for q in qs} | {
        "max": float(v.max()) if len(v) else float("nan")
    }
