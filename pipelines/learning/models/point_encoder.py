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


# A chunk of frames whose widest per-point activation holds about this many values (2 MB of float32) stays in a
# CPU core's cache between the MLP's layers; the whole batch at once (64 frames x 512 points x 256 channels,
# 32 MB) streams each layer through memory, about 1.5x as slow on one core (docs/training.md).
CHUNK_VALUES = 1 << 19


def frames_per_chunk(frames: int, points: int, width: int, device: torch.device) -> int:
    """How many frames of ``points`` points the per-point MLP (widest layer ``width``) runs on at once: all of
    them on an accelerator, a cache-sized chunk (``CHUNK_VALUES``) on the CPU."""
    if device.type != "cpu":
        return max(1, frames)
    return max(1, min(frames, CHUNK_VALUES // max(1, points * width)))


def pool_winners(h: torch.Tensor) -> torch.Tensor:
    """Which points (B, N) hold some channel's maximum over the points of per-point features h (B, N, H),
    overwriting h (no gradient): h minus each channel's maximum is 0 exactly where that point holds it, so a
    point's own maximum over its channels is 0 for a winner and negative otherwise (about 6x as fast on the CPU
    as an argmax over the points, a strided reduction). A frame with no point present (every value -inf) has
    none."""
    return h.sub_(h.amax(dim=1, keepdim=True)).amax(dim=2) >= 0


def winning_points(winners: torch.Tensor) -> torch.Tensor:
    """Indices (B, K) of the points flagged in ``winners`` (B, N), each row's in order, padded with its first
    index (a repeated point changes no maximum); K is the largest count over the rows, at least 1."""
    count = winners.sum(dim=1, keepdim=True)
    k = max(1, int(count.max()))
    order = torch.sort((~winners).to(torch.uint8), dim=1, stable=True).indices[:, :k]
    return torch.where(torch.arange(k, device=winners.device) < count, order, order[:, :1])


class PointEncoder(nn.Module):
    """(B, N, 3) cloud -> (B, feature): per-point MLP, masked max-pool, projection.

    The first layer acts on [xyz, part code]; its part-code half is the same for every frame, so it
    is computed as a per-point bias instead of concatenating codes.

    With a gradient to carry, only the points that win some channel of the max-pool reach the pooled
    feature, and every layer before the pool acts on each point alone, so the other points' gradients
    are zero: the per-point MLP runs once on every point without a graph to find the winners
    (:func:`winning_points`), then again with one on the winners alone. The feature and the gradients are
    the full cloud's (up to float rounding); the backward pass, twice the forward's cost, runs on the
    winners (on Door: a seventh to a quarter of DP3's 512 scene points, a twelfth of the 1,536-point
    interaction cloud at initialisation) instead of every point."""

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

    def _per_point(self, x: torch.Tensor, present: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        """Per-point features (B, N, H) of points x (B, N, 3) with part codes (N or (B, N), C); points not
        ``present`` (B, N) are -inf."""
        first = self.xyz(x) if self.code is None else self.xyz(x) + self.code(codes)
        h = self.final(self.point_mlp(first))
        return h if bool(present.all()) else h.masked_fill(~present[..., None], float("-inf"))

    def _chunked(self, x: torch.Tensor, present: torch.Tensor, codes: torch.Tensor, reduce) -> torch.Tensor:
        """``reduce`` (max values or winners over dim 1) of the per-point features, computed a
        cache-sized chunk of frames at a time (:func:`frames_per_chunk`); codes (N, C) are every frame's."""
        step = frames_per_chunk(x.shape[0], x.shape[1], self.final[0].normalized_shape[0], x.device)
        return torch.cat(
            [reduce(self._per_point(x[s : s + step], present[s : s + step], codes)) for s in range(0, len(x), step)]
        )

    def forward(self, cloud: torch.Tensor) -> torch.Tensor:
        present = torch.isfinite(cloud).all(dim=-1)  # (B, N)
        x = cloud if bool(present.all()) else torch.where(present[..., None], cloud, torch.zeros_like(cloud))
        if torch.is_grad_enabled() and self.xyz.weight.requires_grad:
            with torch.no_grad():
                keep = winning_points(self._chunked(x, present, self.codes, pool_winners))  # (B, K)
            x, present = x.gather(1, keep[..., None].expand(-1, -1, 3)), present.gather(1, keep)
            codes = self.codes[keep] if self.code is not None else self.codes
            # max with indices: its backward scatters one value per channel (amax's compares every point)
            h = self._per_point(x, present, codes).max(dim=1).values
        else:
            h = self._chunked(x, present, self.codes, lambda h: h.amax(dim=1))
        h = torch.where(torch.isfinite(h), h, torch.zeros_like(h))  # a frame with no point at all
        # max over points of ReLU(h) is ReLU of the max (ReLU is monotone): the ReLU runs on (B, H), not on
        # (B, N, H)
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
