"""Trained models read back from their artifacts: the weight arrays, the checks that a model fits a
dataset, ``load_stage1`` and ``load_policy``. Inference (policy runner, controller, evaluation) imports
this module, never the training loops."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipelines.artifacts import POLICY, STAGE1_MODEL, Artifact, open_artifact
from pipelines.errors import PdxError
from pipelines.learning.config import override
from pipelines.learning.normalizer import Normalizer
from pipelines.learning.stage1 import Stage1Config, Stage1Model
from pipelines.learning.stage2 import Stage2Config, Stage2Policy


def dataset_names(art) -> dict[str, list[str]]:
    """The names a model must agree on with a dataset: regions, state joints, actions."""
    meta = art.root["meta"].attrs
    return {k: list(meta[k]) for k in ("region_names", "joint_names", "action_names") if k in meta}


def load_weights(model: torch.nn.Module, weights: dict[str, Any], source: Path | str) -> None:
    """``load_state_dict`` whose size mismatches become one line naming ``source``."""
    try:
        model.load_state_dict(weights)
    except RuntimeError as exc:
        detail = next((ln.strip() for ln in str(exc).splitlines() if "size mismatch" in ln), str(exc)[:200])
        raise PdxError(f"{source} does not fit this dataset's dimensions ({detail})") from None


def read_weights(art, group: str = "weights") -> dict[str, torch.Tensor]:
    """The tensors stored by :func:`write_weights_and_metrics` under ``group``."""
    return {n: torch.as_tensor(v) for n, v in art.read_group(group).items()}


def check_stage1_fits(stage1: Artifact, dataset: Artifact, what: str = "stage-1 model") -> None:
    """A model (``what``) must have been trained on data of this dataset's dimensions, regions and names."""
    meta = dataset.root["meta"].attrs
    ours = {
        "state_dim": dataset.array("data/state").shape[1],
        "action_dim": dataset.array("data/action").shape[1],
        "regions": dataset.array("data/prox").shape[1],
    }
    for key, value in ours.items():
        if int(stage1.attrs[key]) != int(value):
            raise PdxError(
                f"{stage1.path}: {what} was trained with {key} {stage1.attrs[key]}, {dataset.path} has {value}"
            )
    theirs_part = stage1.array("meta/point_part")[...]
    ours_part = dataset.array("meta/point_part")[...]
    if theirs_part.shape != ours_part.shape or not np.array_equal(theirs_part, ours_part):
        raise PdxError(
            f"{stage1.path}: {what} was trained on clouds of {len(theirs_part)} points with "
            f"another hand/object layout than {dataset.path} ({len(ours_part)} points)"
        )
    s1_meta = stage1.root["meta"].attrs
    for key in ("region_names", "joint_names", "action_names"):
        if key in s1_meta and key in meta and list(s1_meta[key]) != list(meta[key]):
            diff = (
                next(f"{a!r} vs {b!r}" for a, b in zip(s1_meta[key], meta[key], strict=False) if a != b)
                if len(s1_meta[key]) == len(meta[key])
                else f"{len(s1_meta[key])} vs {len(meta[key])}"
            )
            raise PdxError(f"{stage1.path}: {what} {key} differ from {dataset.path}'s ({diff})")


def load_stage1(path: Path | str, device: str = "cpu") -> Stage1Model:
    """Rebuild a trained stage-1 model from its artifact (kind and version checked); eval mode."""
    art = open_artifact(path, STAGE1_MODEL)
    cfg = override(Stage1Config(), dict(art.attrs["config"]), source=str(path))
    weights = read_weights(art)
    norm = Normalizer.from_weights(dict(art.root["meta"].attrs["normalizer_modes"]), weights, "normalizer.")
    point_part = torch.as_tensor(art.array("meta/point_part")[...].astype(np.int64))
    model = Stage1Model(
        cfg, point_part, int(art.attrs["state_dim"]), int(art.attrs["action_dim"]), int(art.attrs["regions"]), norm
    )
    state: dict[str, Any] = dict(weights)
    state["normalizer._extra_state"] = norm.modes
    load_weights(model, state, path)
    return model.to(device).eval()


def load_policy(path: Path | str, device: str = "cpu", use_ema: bool = True) -> Stage2Policy:
    """Rebuild a trained policy from its artifact (kind and version checked), EMA weights by default; eval mode."""
    art = open_artifact(path, POLICY)
    cfg = override(Stage2Config(), dict(art.attrs["config"]), source=str(path))
    weights = read_weights(art, "ema" if use_ema else "weights")
    modes = dict(art.root["meta"].attrs["normalizer_modes"])
    norm = Normalizer.from_weights(modes, weights, "normalizer.")
    point_part = torch.as_tensor(art.array("meta/point_part")[...].astype(np.int64))
    state_dim, action_dim = int(art.attrs["state_dim"]), int(art.attrs["action_dim"])
    stage1 = None
    if art.attrs.get("stage1_config") is not None:
        s1_cfg = override(Stage1Config(), dict(art.attrs["stage1_config"]), source=str(path))
        s1_modes = dict(art.root["meta"].attrs["stage1_normalizer_modes"])
        s1_norm = Normalizer.from_weights(s1_modes, weights, "stage1.normalizer.")
        stage1 = Stage1Model(s1_cfg, point_part, state_dim, action_dim, int(art.attrs["regions"]), s1_norm)
    policy = Stage2Policy(cfg, action_dim, norm, stage1, point_part, state_dim)
    state: dict[str, Any] = dict(weights)
    state["normalizer._extra_state"] = modes
    if stage1 is not None:
        state["stage1.normalizer._extra_state"] = s1_modes
    load_weights(policy, state, path)
    return policy.to(device).eval()
