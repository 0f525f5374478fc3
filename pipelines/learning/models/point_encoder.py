"""Observation encoders: E_theta (interaction cloud + robot state -> z^obs) and DP3's scene-cloud encoder.

E_theta: each point's input is its xyz (normalised) and a one-hot part code — hand, or object k — built
from the dataset's ``meta/point_part`` and kept as a registered buffer, so the encoder can tell
hand from object points without relying on their positions. Per-point MLP with LayerNorm and
ReLU (as DP3), max-pool over the points that are present (object points of an invalid frame are NaN and are
left out of the pool), projection to the point feature, fused with a state MLP.

:class:`SceneEncoder` is DP3's (its ``DP3Encoder`` with ``PointNetEncoderXYZ``): the same point MLP on xyz
alone (a scene cloud has no parts), and a state MLP, concatenated with no fusion layer.
"""

from __future__ import annotations

import torch
from torch import nn

from pipelines.learning.models.vae import mlp


def part_codes(point_part: torch.Tensor) -> torch.Tensor:
    """One-hot part code (N, 1 + O): column 0 hand (part >= 0), column 1 + k object k (part = -1 - k)."""
    objects = int((-point_part[point_part < 0] - 1).max().item()) + 1 if (point_part < 0).any() else 0
    codes = torch.zeros(len(point_part), 1 + objects)
    codes[point_part >= 0, 0] = 1.0
    obj = point_part < 0
    codes[obj, 1 + (-point_part[obj] - 1)] = 1.0
    return codes


def _max_over_points(h: torch.Tensor) -> torch.Tensor:
    """Max over dim 1 of (B, N, H). With a gradient to carry, ``max`` with indices (its backward scatters one
    value per channel; ``amax``'s compares every point with the maximum); without, ``amax`` (5x faster)."""
    return h.max(dim=1).values if h.requires_grad else h.amax(dim=1)


class PointEncoder(nn.Module):
    """(B, N, 3) cloud -> (B, feature): per-point MLP, masked max-pool, projection.

    The first layer acts on [xyz, part code]; its part-code half is the same for every frame, so it
    is computed once per call as a per-point bias (N, hidden[0]) instead of concatenating codes."""

    def __init__(
        self, point_part: torch.Tensor | None, feature: int = 128, hidden: tuple[int, ...] = (64, 128, 256)
    ) -> None:
        """``point_part`` None: xyz alone (no part code), DP3's PointNetEncoderXYZ layer for layer."""
        super().__init__()
        self.register_buffer("codes", part_codes(point_part) if point_part is not None else torch.zeros(0, 0))
        self.xyz = nn.Linear(3, hidden[0])
        self.code = nn.Linear(self.codes.shape[1], hidden[0], bias=False) if point_part is not None else None
        self.point_mlp = nn.Sequential(
            nn.LayerNorm(hidden[0]), nn.ReLU(), *mlp(list(hidden), activation=nn.ReLU)
        )  # DP3's per-point MLP
        self.final = nn.Sequential(nn.LayerNorm(hidden[-1]))  # its ReLU acts after the pool (see forward)
        self.project = nn.Sequential(nn.Linear(hidden[-1], feature), nn.LayerNorm(feature))

    def forward(self, cloud: torch.Tensor) -> torch.Tensor:
        present = torch.isfinite(cloud).all(dim=-1)  # (B, N)
        complete = bool(present.all())
        x = cloud if complete else torch.where(present[..., None], cloud, torch.zeros_like(cloud))
        first = self.xyz(x) if self.code is None else self.xyz(x) + self.code(self.codes)
        h = self.final(self.point_mlp(first))  # (B, N, H)
        # max over points of ReLU(h) is ReLU of the max (ReLU is monotone): the ReLU runs on (B, H), not on
        # (B, N, H)
        if not complete:
            h = h.masked_fill(~present[..., None], float("-inf"))
        h = _max_over_points(h)
        h = torch.where(torch.isfinite(h), h, torch.zeros_like(h))  # a frame with no point at all
        return self.project(torch.relu(h))


class ObservationEncoder(nn.Module):
    """z^obs = fuse(point feature, state MLP); ``latent`` = output size; ``point_part`` None: a cloud without
    parts (a scene cloud), xyz alone."""

    def __init__(
        self,
        point_part: torch.Tensor | None,
        state_dim: int,
        feature: int = 128,
        state_hidden: int = 64,
        latent: int = 128,
        hidden: tuple[int, ...] = (64, 128, 256),
    ) -> None:
        super().__init__()
        self.points = PointEncoder(point_part, feature, hidden)
        self.state = mlp([state_dim, state_hidden, state_hidden])
        self.fuse = mlp([feature + state_hidden, latent, latent])
        self.latent = latent

    def forward(self, cloud: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.fuse(torch.cat([self.points(cloud), self.state(state)], dim=-1))


class SceneEncoder(nn.Module):
    """DP3's observation feature: [point feature, state feature] of a scene cloud (B, N, 3) and state (B, S),
    both normalised; ``latent`` = ``feature + state_hidden`` (DP3: 64 + 64)."""

    def __init__(
        self, state_dim: int, feature: int = 64, state_hidden: int = 64, hidden: tuple[int, ...] = (64, 128, 256)
    ) -> None:
        super().__init__()
        self.points = PointEncoder(None, feature, hidden)
        self.state = mlp([state_dim, state_hidden, state_hidden], layer_norm=False, activation=nn.ReLU)
        self.latent = feature + state_hidden

    def forward(self, cloud: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.points(cloud), self.state(state)], dim=-1)
