"""Does each stage-1 part do its job on the path inference takes? Figures beside their baselines.

- ``fdm_copy_ratio``: the FDM's latent error against "nothing changes" (z_{t+k} predicted as z_t),
  one step and rolled forward over a Dream horizon with the recorded actions; < 1 means the FDM
  predicts dynamics better than no model.
- ``idm_inference_mse`` / ``idm_dream_mse``: the proximity latent that the controller computes,
  IDM(z_t, z_t - z_{t-1}) from real encoder latents (Normal mode) or from an FDM prediction
  (Dream mode), against the VAE latent of the measured proximity (squared L2, per frame).
- ``latent_probe_rms_m``: a ridge probe from z^obs to the first object's centroid relative to the
  palm's, fitted on training frames, scored on validation frames (RMS of the 3-D error, metres) —
  beside the spread of that offset (the probe's "predict the mean" baseline).

Latents are the frozen stage-1 model's, computed with :func:`pipelines.learning.latents.frame_latents`.
"""

from __future__ import annotations

import numpy as np
import torch

from pipelines.learning.stage1 import Stage1Model

RIDGE = 1e-3  # ridge strength, relative to the mean eigenvalue of the latents' Gram matrix


def successor_pairs(frames: np.ndarray, bounds: list[tuple[int, int]], valid: np.ndarray, k: int) -> np.ndarray:
    """Frames t of ``frames`` with t + 1 .. t + k in the same episode and every frame t .. t + k valid."""
    out = []
    for s, e in bounds:
        for t in frames[(frames >= s) & (frames < e - k)]:
            if valid[t : t + k + 1].all():
                out.append(t)
    return np.asarray(out, dtype=np.int64)


def _one_step(stage1: Stage1Model, z: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """FDM(z, a): one-step predictions (B, D) from latents (B, D) and normalised actions (B, A)."""
    fdm = stage1.fdm
    a = torch.zeros(len(z), fdm.horizon, actions.shape[-1])
    a[:, 0] = actions
    return fdm.predict(z, a, torch.ones(len(z), dtype=torch.long))


@torch.no_grad()
def fdm_copy_ratio(
    stage1: Stage1Model, z: torch.Tensor, actions: np.ndarray, starts: np.ndarray, k: int
) -> tuple[float, float]:
    """(mean ||z_{t+k} - FDM^k(z_t, a_t..a_{t+k-1})||², mean ||z_{t+k} - z_t||²) over ``starts``: the FDM
    rolled forward k one-step predictions (the Dream chain) and "nothing changes"."""
    if len(starts) == 0:
        return float("nan"), float("nan")
    a_all = stage1.normalizer.normalize("action", torch.as_tensor(actions, dtype=torch.float32))
    idx = torch.as_tensor(starts)
    pred = z[idx]
    for j in range(k):
        pred = _one_step(stage1, pred, a_all[idx + j])
    target = z[idx + k]
    return float(((pred - target) ** 2).sum(-1).mean()), float(((z[idx] - target) ** 2).sum(-1).mean())


@torch.no_grad()
def idm_dream_latents(stage1: Stage1Model, z: torch.Tensor, actions: np.ndarray, starts: np.ndarray) -> torch.Tensor:
    """IDM(ẑ_{t+1}, z_t) with ẑ_{t+1} = FDM(z_t, a_t): the proximity latent of frame t + 1 in Dream mode."""
    idx = torch.as_tensor(starts)
    a = stage1.normalizer.normalize("action", torch.as_tensor(actions[starts], dtype=torch.float32))
    return stage1.idm(_one_step(stage1, z[idx], a), z[idx])


def palm_offsets(
    clouds: np.ndarray, point_part: np.ndarray, hand_region: np.ndarray, palm_regions: np.ndarray
) -> np.ndarray:
    """The first object's centroid minus the palm points' centroid, (F, 3) metres, base frame."""
    hand = np.flatnonzero(point_part >= 0)
    palm = hand[np.isin(hand_region, palm_regions)]
    return clouds[:, point_part == -1].mean(1) - clouds[:, palm].mean(1)


def ridge_probe_rms(
    x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray
) -> tuple[float, float]:
    """(RMS error of a ridge regression x -> y fitted on train, scored on test; RMS of test around the train
    mean, the baseline). Rows with a non-finite value are left out."""
    ok_tr = np.isfinite(x_train).all(1) & np.isfinite(y_train).all(1)
    ok_te = np.isfinite(x_test).all(1) & np.isfinite(y_test).all(1)
    if ok_tr.sum() < 2 or ok_te.sum() < 1:
        return float("nan"), float("nan")
    xtr, ytr, xte, yte = x_train[ok_tr], y_train[ok_tr], x_test[ok_te], y_test[ok_te]
    mx, my = xtr.mean(0), ytr.mean(0)
    a = xtr - mx
    gram = a.T @ a
    lam = RIDGE * np.trace(gram) / max(1, gram.shape[0])
    w = np.linalg.solve(gram + lam * np.eye(gram.shape[0]), a.T @ (ytr - my))
    pred = (xte - mx) @ w + my
    rms = float(np.sqrt(((pred - yte) ** 2).sum(1).mean()))
    base = float(np.sqrt(((yte - my) ** 2).sum(1).mean()))
    return rms, base
